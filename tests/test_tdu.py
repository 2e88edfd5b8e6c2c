"""Gradient TDU (``tdu``): the surrogate step, the exact forward, the pick, a closed loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spikeloop import config, controllers, episode, izhikevich as izh, network, tdu

torch.set_num_threads(1)

SMALL = ["controller.tdu_plans=16", "controller.tdu_first_iterations=4", "controller.tdu_iterations=1"]


def state_after_init(cfg, seed):
    pl, obs = episode.initialise(cfg, network.generate(cfg, seed), seed)
    v = pl.state.v.copy()
    return pl, v, obs.observe(cfg.init.steps, v)


def _spike(v):
    return tdu.SpikeSurrogate.apply(v, 30.0, 0.1)


def test_surrogate_step_keeps_the_maps_values_and_adds_a_gradient_through_the_spike():
    p = izh.params_for("fast_spiking")
    v = torch.tensor([-65.0, 10.0, 29.9, 30.0, 45.0], dtype=torch.float64, requires_grad=True)
    u = torch.full_like(v, -13.0)
    cur = torch.full_like(v, 5.0)
    plain_v, plain_u = izh.step(v, u, cur, p)
    sur_v, sur_u = izh.step(v, u, cur, p, surrogate=_spike)
    assert torch.equal(plain_v, sur_v) and torch.equal(plain_u, sur_u)
    (g_plain,) = torch.autograd.grad(plain_v.sum(), v)
    (g_sur,) = torch.autograd.grad(sur_v.sum(), v)
    # the map's own derivative ignores the spike decision; the surrogate adds
    # d(fire)/dv * (reset - Euler), which is nonzero on both sides of v_peak
    assert torch.all(g_sur != g_plain)


def test_spike_surrogate_is_the_fire_indicator_forward_and_nonzero_far_below_threshold():
    v = torch.tensor([-80.0, 29.0, 30.0, 60.0], dtype=torch.float64, requires_grad=True)
    s = _spike(v)
    assert s.tolist() == [0.0, 0.0, 1.0, 1.0]
    (g,) = torch.autograd.grad(s.sum(), v)
    np.testing.assert_allclose(g.numpy(), 1.0 / (1.0 + 0.1 * np.abs(v.detach().numpy() - 30.0)) ** 2)
    assert g[0] > 1e-3  # the sigmoid's true slope there is ~1e-14


def tdu_at_step_0(seed, extra=()):
    """A fresh tdu controller, the state it sees at control step 0, and a batch of its starts."""
    cfg = config.load("paper-n15", SMALL + list(extra))
    pl, v, u = state_after_init(cfg, seed)
    ctl = controllers.make(cfg, pl.net, seed, "tdu")
    ctl.reset()
    return cfg, ctl, v, u, ctl._starts(20, pl.net.ctrl.size)


def test_the_unrolled_forward_counts_the_exact_models_fires():
    cfg, ctl, v, u, plans = tdu_at_step_0(2)
    m = ctl.model
    fires = ctl._rollout(m.tensor(v), m.tensor(u), m.tensor(plans)).detach().numpy()
    np.testing.assert_array_equal(fires, m.fires_exact(v, u, plans))
    assert fires.sum() > 0  # the starts do stimulate


def test_optimisation_never_returns_a_plan_worse_than_its_starts():
    cfg, ctl, v, u, starts = tdu_at_step_0(1)
    m = ctl.model
    start_best = ctl.score(0, m.fires_exact(v, u, starts)).max()
    best, score = ctl._optimise(0, v, u, starts, 6)
    assert score >= start_best
    assert ctl.score(0, m.fires_exact(v, u, best[None]))[0] == score
    assert best.min() >= cfg.controller.u_min and best.max() <= cfg.controller.u_max


def test_tdu_is_registered_deterministic_and_in_bounds():
    assert "tdu" in controllers.names()
    cfg = config.load("paper-n15", SMALL)
    a = episode.run(cfg, 3, "tdu")
    b = episode.run(cfg, 3, "tdu")
    np.testing.assert_array_equal(a.i_ctrl, b.i_ctrl)
    # the episode clips what it applies, so the bound is checked on the controller's own plan
    ctl = controllers.make(cfg, a.net, 3, "tdu")
    ctl.reset()
    ctl.act(0, a.v[0], izh.params_from(cfg).b * a.v[0])
    assert ctl.plan.min() >= cfg.controller.u_min and ctl.plan.max() <= cfg.controller.u_max


@pytest.mark.slow
def test_tdu_with_its_defaults_succeeds_where_the_gradient_finds_a_plan():
    # seed 101 (a validation seed): gradient TDU alone, its default budget
    ep = episode.run(config.load("paper-n15"), 101, "tdu")
    assert ep.success, ep.fires


def test_the_combination_puts_the_searchs_plan_in_the_batch():
    _, ctl, v, u, _ = tdu_at_step_0(1, ["controller.tdu_first_search_rounds=2", "controller.candidates=16"])
    seen = []
    orig = ctl._search
    ctl._search = lambda *a: seen.append(a[-1]) or orig(*a)
    ctl.act(0, v, u)
    assert seen == [2]


def test_a_batch_of_one_plan_takes_the_searchs_plan_beside_it():
    cfg = config.load("paper-n15", SMALL + ["controller.tdu_plans=1", "controller.tdu_first_search_rounds=1",
                                            "controller.candidates=8"])
    ep = episode.run(cfg, 0, "tdu")
    assert ep.i_ctrl.shape == (cfg.n_steps, 5)
