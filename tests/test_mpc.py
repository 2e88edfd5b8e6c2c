"""TDU-MPC controllers: gradients, determinism, bounds, fast paths, paper features."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spikeloop import config, controllers, episode, izhikevich as izh, mpc, network
from spikeloop.objective import targets_v1

torch.set_num_threads(1)

# Small search / iteration budgets keep the closed loops fast; the code paths
# are the same as with the defaults.
FAST = [
    "controller.candidates=24",
    "controller.search_rounds=2",
    "controller.refine_iterations=3",
    "controller.iterations=2",
    "controller.horizon=4",
]


def cfg15(extra=()):
    return config.load("paper-n15", FAST + list(extra))


def state_after_init(cfg, seed):
    """(plant, v, u_hat) at control step 0, as episode.run sees them."""
    pl, obs = episode.initialise(cfg, network.generate(cfg, seed), seed)
    v = pl.state.v.copy()
    return pl, v, obs.observe(cfg.init.steps, v)


@pytest.mark.parametrize("name", ["paper", "default"])
def test_gradient_of_horizon_cost_is_finite_and_nonzero_from_initialisation(name):
    cfg = config.load("paper-n15")
    pl, v, u = state_after_init(cfg, 0)
    ctl = controllers.make(cfg, pl.net, 0, name)
    ctl.reset()
    m = ctl.model
    hz = cfg.controller.horizon
    if name == "paper":
        x = ctl._initial(hz)
        surrogate = False
    else:
        # the search starts from an all-u_min plan: the hardest case
        x = torch.full((hz, pl.net.ctrl.size), cfg.controller.u_min, dtype=m.dtype)
        surrogate = True
    x = x.clone().requires_grad_(True)
    cost = m.horizon_cost(m.rollout_soft(m.tensor(v), m.tensor(u), x[None], surrogate=surrogate), 0).sum()
    cost.backward()
    g = x.grad
    assert torch.isfinite(g).all()
    assert g.abs().max() > 1e-6


def test_plain_sigmoid_gradient_vanishes_at_rest_which_is_why_default_uses_a_surrogate():
    cfg = config.load("paper-n15")
    pl, v, u = state_after_init(cfg, 0)
    m = mpc.Model(cfg, pl.net)
    x = torch.zeros((3, pl.net.ctrl.size), dtype=m.dtype, requires_grad=True)
    m.horizon_cost(m.rollout_soft(m.tensor(v), m.tensor(u), x[None]), 0).sum().backward()
    assert x.grad.abs().max() < 1e-6


@pytest.mark.parametrize("name", ["paper", "default"])
def test_same_seed_gives_the_same_episode(name):
    cfg = cfg15()
    a = episode.run(cfg, 3, name)
    b = episode.run(cfg, 3, name)
    np.testing.assert_array_equal(a.i_ctrl, b.i_ctrl)
    np.testing.assert_array_equal(a.v, b.v)


def test_different_seed_offset_changes_the_default_search():
    cfg = cfg15()
    other = cfg15(["controller.seed_offset=7"])
    a = episode.run(cfg, 3, "default")
    b = episode.run(other, 3, "default")
    assert not np.array_equal(a.i_ctrl, b.i_ctrl)


@pytest.mark.parametrize("name", ["paper", "default"])
def test_inputs_stay_in_bounds_and_reach_only_v_ctrl(name):
    cfg = cfg15(["controller.u_max=25.0"])
    pl, v, u = state_after_init(cfg, 1)
    ctl = controllers.make(cfg, pl.net, 1, name)
    ctl.reset()
    for k in range(4):
        i_ctrl = np.asarray(ctl.act(k, v, u))
        assert i_ctrl.shape == (pl.net.ctrl.size,)
        assert (i_ctrl >= cfg.controller.u_min).all() and (i_ctrl <= 25.0).all()
        plan = ctl.model.tensor(np.atleast_2d(i_ctrl))
        ext = (plan @ ctl.model.scatter).numpy()[0]
        outside = np.setdiff1d(np.arange(pl.net.n), pl.net.ctrl)
        assert (ext[outside] == 0.0).all()
        np.testing.assert_array_equal(ext[pl.net.ctrl], i_ctrl)
        pl.apply_control(i_ctrl)
        v = pl.state.v.copy()
        u = pl.state.u.copy()


def _plant_trajectory(cfg, pl, plan):
    vs = [pl.state.v.copy()]
    for row in plan:
        pl.apply_control(row)
        vs.append(pl.state.v.copy())
    return np.array(vs)


@pytest.mark.parametrize("sparse", [False, True])
def test_batched_exact_rollout_matches_the_plant(sparse):
    # sparse: the torch model's layout (large networks); the numpy rollout sums from CSR either way
    cfg = config.load("paper-n30")
    rng = np.random.default_rng(0)
    plans = rng.choice([0.0, 40.0], size=(5, 12, 10)) * rng.random((5, 12, 10))
    for seed in (0, 1):
        pl0, v, u = state_after_init(cfg, seed)
        m = mpc.Model(cfg, pl0.net, sparse=sparse)
        assert m.sparse is sparse
        fires = m.fires_exact(v, u, plans)
        for b in range(plans.shape[0]):
            pl, _, _ = state_after_init(cfg, seed)
            traj = _plant_trajectory(cfg, pl, plans[b])[1:] >= cfg.neuron.v_peak
            np.testing.assert_array_equal(fires[b, :, 0], traj[:, pl.net.v1].sum(1))
            np.testing.assert_array_equal(fires[b, :, 1], traj[:, pl.net.v2].sum(1))
        assert fires.sum() > 0  # the comparison saw fires, not just silence


@pytest.mark.parametrize("preset,sets", [
    ("scale-1k", ["network.module_sizes=[100, 100, 100]"]),  # a sparse torch model
    ("paper-n15", []),  # a dense torch model: the numpy rollout still sums as the plant does
])
def test_the_exact_prediction_is_the_plants_bit_for_bit(preset, sets):
    cfg = config.load(preset, sets)
    pl, v, u = state_after_init(cfg, 1)
    n_ctrl = pl.net.ctrl.size
    # strong bursts for 300 steps: with sums in another order the ulps grew past
    # 1e-6 within 32-61 steps here and into other spike trains by 80
    rng = np.random.default_rng(3)
    plan = np.where(rng.random((300, n_ctrl)) < 0.3, cfg.controller.u_max, 0.0)
    m = mpc.Model(cfg, pl.net)
    assert pl.sparse and m.sparse == network.is_sparse(pl.net)
    pv, pu = m.trajectory(v, u, plan)
    for h, row in enumerate(plan):
        pl.apply_control(row)
        assert np.array_equal(pv[h], pl.state.v) and np.array_equal(pu[h], pl.state.u), h
    assert (pv >= cfg.neuron.v_peak).sum() > 100


def test_predicted_trajectory_matches_the_plant():
    cfg = config.load("paper-n30")
    plan = np.random.default_rng(3).choice([0.0, 40.0], size=(15, 10))
    pl, v, u = state_after_init(cfg, 1)
    m = mpc.Model(cfg, pl.net)
    pv, pu = m.trajectory(v, u, plan)
    fires = m.fires_exact(v, u, plan[None])[0]
    want_v, want_u = [], []
    for row in plan:
        pl.apply_control(row)
        want_v.append(pl.state.v.copy())
        want_u.append(pl.state.u.copy())
    want_v = np.array(want_v)
    # only the summation order of the currents may differ
    np.testing.assert_allclose(pv, want_v, rtol=0, atol=1e-9)
    np.testing.assert_allclose(pu, np.array(want_u), rtol=0, atol=1e-9)
    f = want_v >= cfg.neuron.v_peak
    np.testing.assert_array_equal(fires, np.stack([f[:, pl.net.v1].sum(1), f[:, pl.net.v2].sum(1)], 1))
    assert f.any()


def closed_loop(cfg, seed):
    """The controller after a whole in-process episode on the plant cfg describes."""
    net = network.generate(cfg, seed)
    pl, obs = episode.initialise(cfg, net, seed)
    ctl = controllers.make(cfg, net, seed, "default")
    ctl.reset()
    for k in range(cfg.n_steps):
        v = pl.state.v.copy()
        pl.apply_control(ctl.act(k, v, obs.observe(cfg.init.steps + k, v)))
    return ctl


def test_nominal_plant_follows_the_first_plan_without_searching_again():
    ctl = closed_loop(cfg15(["controller.steady_rounds=0"]), 4)
    assert ctl.searches == 1


def test_model_mismatch_triggers_replanning():
    # the hard synapse plant departs from the soft model's prediction
    ctl = closed_loop(cfg15(["controller.steady_rounds=0", "synapse.model=hard"]), 4)
    assert ctl.searches > 1


def test_negative_event_tolerance_searches_at_every_step():
    cfg = cfg15(["controller.steady_rounds=0", "controller.event_tolerance=-1"])
    assert closed_loop(cfg, 4).searches == cfg.n_steps


@pytest.mark.parametrize("sparse", [False, True])
def test_torch_model_rollout_matches_the_plant(sparse):
    cfg = config.load("paper-n15")
    pl0, v, u = state_after_init(cfg, 2)
    m = mpc.Model(cfg, pl0.net, sparse=sparse)
    plan = np.random.default_rng(1).uniform(0, 40, size=(8, 5))
    vs = m.rollout_soft(m.tensor(v), m.tensor(u), m.tensor(plan)[None])
    got = torch.stack(vs, 1)[0].numpy()
    pl, _, _ = state_after_init(cfg, 2)
    want = _plant_trajectory(cfg, pl, plan)
    # float64 throughout; only the order of the synaptic sums may differ
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


def test_surrogate_drive_is_exact_forward_and_wide_sigmoid_backward():
    syn = izh.SoftSynapse(0.38, 20.0)
    wide = izh.SoftSynapse(0.05, -20.0)
    v = torch.linspace(-90, 60, 41, dtype=torch.float64, requires_grad=True)
    s = mpc.SurrogateDrive.apply(v, syn, wide)
    assert torch.equal(s.detach(), izh.sigmoid_drive(v.detach(), syn))
    s.sum().backward()
    v_ref = v.detach().clone().requires_grad_(True)
    izh.sigmoid_drive(v_ref, wide).sum().backward()
    torch.testing.assert_close(v.grad, v_ref.grad, rtol=1e-12, atol=0.0)


def test_horizon_cost_uses_the_phase_of_the_step_it_reaches():
    cfg = config.load("paper-n15")
    pl, v, u = state_after_init(cfg, 0)
    m = mpc.Model(cfg, pl.net)
    vs = m.rollout_soft(m.tensor(v), m.tensor(u), torch.full((1, 3, 5), 30.0, dtype=m.dtype))
    k = cfg.switch_step - 2  # transitions reach steps T_s-1 (V1 phase), T_s, T_s+1 (V2 phase)
    from spikeloop.objective import stage_cost

    want = sum(
        stage_cost(vs[h], vs[h + 1], bool(targets_v1(k + h + 1, cfg.switch_step, cfg.n_steps)), pl.net.v1, pl.net.v2, 30.0, -65.0)
        for h in range(3)
    )
    assert bool(targets_v1(k + 1, cfg.switch_step)) and not bool(targets_v1(k + 2, cfg.switch_step))
    torch.testing.assert_close(m.horizon_cost(vs, k), want)


def test_paper_uses_incremental_learning_and_warm_start():
    cfg = cfg15()
    pl, v, u = state_after_init(cfg, 0)
    ctl = controllers.make(cfg, pl.net, 0, "paper")
    ctl.reset()
    ctl.act(0, v, u)
    assert ctl.last_stages == [1, 2, 3, 4]
    assert not ctl.warm_started
    first = ctl.plan.clone()
    pl.apply_control(first[0].numpy())
    start = ctl._initial(4)
    torch.testing.assert_close(start[:3], first[1:])
    ctl.act(1, pl.state.v.copy(), pl.state.u.copy())
    assert ctl.warm_started
    ctl.reset()
    assert ctl.plan is None and not ctl.warm_started


def test_paper_horizon_is_cut_at_the_end_of_the_episode():
    cfg = cfg15()
    pl, v, u = state_after_init(cfg, 0)
    ctl = controllers.make(cfg, pl.net, 0, "paper")
    ctl.reset()
    ctl.act(cfg.n_steps - 2, v, u)
    assert ctl.last_stages == [1, 2]


def test_cuda_request_falls_back_to_cpu_with_a_warning():
    if torch.cuda.is_available():
        pytest.skip("CUDA present: nothing to fall back from")
    cfg = cfg15(["controller.device=cuda"])
    net = network.generate(cfg, 0)
    with pytest.warns(RuntimeWarning, match="cuda"):
        ctl = controllers.make(cfg, net, 0, "default")
    assert ctl.model.device.type == "cpu"


def test_both_controllers_are_registered():
    assert {"paper", "default"} <= set(controllers.names())


def first_solve_parts(seed, extra=()):
    cfg = config.load("paper-n15", list(extra))
    ctl = mpc.DefaultMPC(cfg, network.generate(cfg, seed), seed)
    ctl.reset()
    _, v, u = state_after_init(cfg, seed)
    return cfg, ctl, v, u


def predicted_fires(ctl, v, u, plan):
    """Table I's counts (V1, V2 in I1; V1, V2 in I2) the exact model predicts for a whole-run plan from step 0."""
    f = ctl.model.fires_exact(v, u, plan[None])[0]
    in_i1 = targets_v1(1 + np.arange(len(f)), ctl.model.k_switch, ctl.model.k_end)
    return (*f[in_i1].sum(0), *f[~in_i1].sum(0))


# The rescue stages' scenarios below were found with the input bound at 0, before the
# controller held undriven V_ctrl neurons below rest: held, the search alone wins most
# of them, so they would test nothing.  The stages' code does not depend on the bound.
UNHELD = ["controller.u_min=0"]


def test_pulse_plans_find_what_a_random_first_search_misses():
    # paper-n15 seed 32: the first search alone ends with V1 silent in I1; a
    # one- or two-neuron pulse early in I1, then a drive from the end of I1, succeeds.
    cfg, ctl, v, u = first_solve_parts(32, UNHELD)
    plan, _ = ctl._pulses(0, v, u, cfg.n_steps)
    assert plan.shape == (cfg.n_steps, 5) and set(np.unique(plan)) <= {ctl.lo, ctl.hi}
    a1, b1, a2, b2 = predicted_fires(ctl, v, u, plan)
    assert a1 > 0 and a1 >= 2 * b1 and b2 > 0 and b2 >= 2 * a2, (a1, b1, a2, b2)
    without = first_solve_parts(32, UNHELD + ["controller.pulse_keep=0"])[1]
    a1, b1, _, _ = predicted_fires(without, v, u, without._search(0, v, u, np.zeros((cfg.n_steps, 5)), 80)[0])
    assert not (a1 > 0 and a1 >= 2 * b1), "the search alone already finds I1 here: the test shows nothing"
    # the first plan starts from the pulse plan: it scores at least as well
    ctl.act(0, v, u)
    assert ctl.rate(0, v, u, ctl.plan[None])[0] >= ctl.rate(0, v, u, plan[None])[0]


def test_no_pulse_plans_when_switched_off_or_once_i1_is_past():
    cfg, ctl, v, u = first_solve_parts(32)
    assert ctl._pulses(cfg.n_steps // 2, v, u, cfg.n_steps // 2) is None
    cfg, ctl, v, u = first_solve_parts(32, ["controller.pulse_keep=0"])
    assert ctl._pulses(0, v, u, cfg.n_steps) is None


# A small first search (32 plans, 2 rounds, no pulses) fails on most paper-n15
# networks, so the search going on after it shows in a test of seconds.
SMALL_FIRST = UNHELD + ["controller.pulse_keep=0", "controller.candidates=32", "controller.first_search_rounds=2",
               "controller.evolve_rounds=0", "controller.rescue_restarts=0", "controller.head_rounds=0"]


def count_rates(ctl):
    """A one-element list that counts the controller's calls of rate (one per search round, one for the start)."""
    calls = [0]
    rate = ctl.rate

    def counted(*a):
        calls[0] += 1
        return rate(*a)

    ctl.rate = counted
    return calls


def first_solve(seed, rescue):
    """(plan predicted to succeed, rounds scored, plan) of the first solve with rescue_rounds=`rescue`."""
    cfg, ctl, v, u = first_solve_parts(seed, SMALL_FIRST + [f"controller.rescue_rounds={rescue}"])
    calls = count_rates(ctl)
    ctl.act(0, v, u)
    return ctl._succeeds(0, v, u, ctl.plan), calls[0], ctl.plan


def test_first_search_goes_on_until_its_plan_is_predicted_to_succeed():
    ok, calls, _ = first_solve(8, 0)
    assert not ok and calls == 3  # the start, then 2 rounds
    ok, calls, _ = first_solve(8, 400)
    assert ok and 3 < calls < 403, calls  # stopped at the first success, well inside the budget


def test_first_search_goes_on_to_a_plan_the_plant_fires_as_the_task_asks():
    cfg, ctl, v, u = first_solve_parts(8, SMALL_FIRST + ["controller.rescue_rounds=400"])
    ctl.act(0, v, u)
    a1, b1, a2, b2 = predicted_fires(ctl, v, u, ctl.plan)
    assert a1 > 0 and a1 >= 2 * b1 and b2 > 0 and b2 >= 2 * a2, (a1, b1, a2, b2)


@pytest.mark.parametrize("seed", [5, 9])  # 9: the plan succeeds after round 1 of 2; 5: only at round 2
def test_a_first_plan_that_succeeds_is_left_as_it_is(seed):
    a, b = first_solve(seed, 0), first_solve(seed, 400)
    assert a[0] and b[0] and a[1] == b[1] == 3
    np.testing.assert_array_equal(a[2], b[2])


def second_solve_rounds(rescue, on_plan):
    """Plans scored by the solve at step 1, after a first solve that fails (paper-n15 seed 0)."""
    cfg, ctl, v, u = first_solve_parts(0, SMALL_FIRST + [f"controller.rescue_rounds={rescue}"])
    ctl.act(0, v, u)
    assert not ctl._succeeds(0, v, u, ctl.plan)
    v1, u1 = ctl.pred_v[0].copy(), ctl.pred_u[0].copy()
    if not on_plan:
        v1 = v1 + 1.0
    calls = count_rates(ctl)
    ctl.act(1, v1, u1)
    return calls[0]


@pytest.mark.parametrize("on_plan", [True, False])
def test_later_solves_do_not_search_on(on_plan):
    assert second_solve_rounds(0, on_plan) == second_solve_rounds(5, on_plan) == 9  # the start + 8 rounds


def test_no_further_search_where_the_first_solve_does_not_search_or_the_clock_is_realtime():
    assert first_solve(8, 400)[1] > 3  # what the two cases below would do otherwise
    cfg, ctl, v, u = first_solve_parts(8, SMALL_FIRST[:2] + ["controller.first_search_rounds=0", "controller.search_rounds=0", "controller.rescue_rounds=400"])
    calls = count_rates(ctl)
    ctl.act(0, v, u)
    assert calls[0] <= 1
    cfg, ctl, v, u = first_solve_parts(8, SMALL_FIRST + ["controller.rescue_rounds=400", "clock.mode=realtime"])
    calls = count_rates(ctl)
    ctl.act(0, v, u)
    assert calls[0] == 3


def test_no_further_search_on_a_network_the_structural_test_rules_out():
    assert not network.reachable(network.generate(config.load("paper-n15"), 7))
    ok, calls, _ = first_solve(7, 400)
    assert not ok and calls == 3


# The same small first search, going on for 20 rounds, then up to 6 restarts of
# 10 rounds each: at most 1 + 22 + 6 * 11 = 89 rates.
RESTARTS = SMALL_FIRST[:-2] + ["controller.head_rounds=0", "controller.rescue_rounds=20", "controller.restart_rounds=10"]


def restarted(seed, restarts, extra=()):
    """(plan predicted to succeed, rates, plan) of the first solve with `restarts` restarts."""
    cfg, ctl, v, u = first_solve_parts(seed, RESTARTS + [f"controller.rescue_restarts={restarts}", *extra])
    calls = count_rates(ctl)
    ctl.act(0, v, u)
    return ctl._succeeds(0, v, u, ctl.plan), calls[0], ctl.plan


@pytest.mark.parametrize("seed", [16, 17])
def test_restarts_win_where_the_search_going_on_does_not(seed):
    assert restarted(seed, 0)[:2] == (False, 23)
    ok, calls, plan = restarted(seed, 6)
    assert ok and 23 < calls < 89, calls  # it stopped at the restart that succeeded
    cfg, ctl, v, u = first_solve_parts(seed, RESTARTS)
    a1, b1, a2, b2 = predicted_fires(ctl, v, u, plan)
    assert a1 > 0 and a1 >= 2 * b1 and b2 > 0 and b2 >= 2 * a2, (a1, b1, a2, b2)


def test_restarts_that_all_fail_leave_the_searched_plan():
    # paper-n15 seed 0: no plan found succeeds; every restart runs to its end
    a, b = restarted(0, 0), restarted(0, 6)
    assert not a[0] and not b[0] and (a[1], b[1]) == (23, 89)
    np.testing.assert_array_equal(a[2], b[2])


def test_no_restart_where_the_plan_succeeds_or_the_rescue_does_not_apply():
    a, b = restarted(15, 0), restarted(15, 6)  # seed 15 succeeds while the search goes on
    assert a[0] and b[0] and a[1] == b[1] < 23
    np.testing.assert_array_equal(a[2], b[2])
    assert restarted(7, 6)[1] == 3  # unreachable
    assert restarted(16, 6, ["clock.mode=realtime"])[1] == 3
    assert restarted(16, 6, ["controller.first_search_rounds=0", "controller.search_rounds=0"])[1] <= 1


def rescue_note(seed, restarts):
    cfg, ctl, v, u = first_solve_parts(seed, RESTARTS + [f"controller.rescue_restarts={restarts}"])
    ctl.act(0, v, u)
    ctl.act(1, ctl.pred_v[0], ctl.pred_u[0])  # a later solve leaves it as it is
    return ctl.rescue_note


def test_the_first_solve_says_what_it_did_where_its_plan_was_predicted_to_fail():
    assert rescue_note(9, 6) is None  # succeeds inside the first rounds
    assert "went on for 20 more" in rescue_note(0, 6) and "6 restarts" in rescue_note(0, 6)
    assert rescue_note(0, 6).endswith("predicted to fail")
    assert "no restart" in rescue_note(15, 6) and rescue_note(15, 6).endswith("predicted to succeed")
    assert rescue_note(16, 6).endswith("predicted to succeed") and "no restart" not in rescue_note(16, 6)
    assert "I1 alone" not in rescue_note(0, 6)  # the head search is off in RESTARTS


# Two restarts, then 40 rounds of the head search with the 3 best heads.
HEADS = RESTARTS + ["controller.rescue_restarts=2", "controller.pulse_keep=3"]


def headed(seed, rounds):
    cfg, ctl, v, u = first_solve_parts(seed, HEADS + [f"controller.head_rounds={rounds}"])
    calls = count_rates(ctl)
    ctl.act(0, v, u)
    return ctl._succeeds(0, v, u, ctl.plan), calls[0], ctl.plan, ctl.rescue_note


@pytest.mark.parametrize("seed", [17, 20])
def test_the_head_search_wins_where_every_search_fails(seed):
    assert not headed(seed, 0)[0]
    ok, _, plan, note = headed(seed, 40)
    assert ok and "searched I1 alone" in note and note.endswith("predicted to succeed")
    cfg, ctl, v, u = first_solve_parts(seed, HEADS)
    a1, b1, a2, b2 = predicted_fires(ctl, v, u, plan)
    assert a1 > 0 and a1 >= 2 * b1 and b2 > 0 and b2 >= 2 * a2, (a1, b1, a2, b2)


def test_a_head_search_that_finds_nothing_leaves_the_plan_and_one_that_is_not_needed_does_not_run():
    a, b = headed(0, 0), headed(0, 40)
    assert not a[0] and not b[0] and b[3].endswith("predicted to fail")
    np.testing.assert_array_equal(a[2], b[2])
    a, b = headed(15, 0), headed(15, 40)  # succeeds while the search goes on
    assert a[0] and b[0] and a[1] == b[1] and "I1 alone" not in b[3]
    np.testing.assert_array_equal(a[2], b[2])


# The default bound and budgets, but for the search going on, the restarts and the head search.
EVOLVE_ONLY = ["controller.rescue_rounds=0", "controller.rescue_restarts=0", "controller.head_rounds=0"]


def evolved(seed, rounds, extra=EVOLVE_ONLY):
    cfg, ctl, v, u = first_solve_parts(seed, [*extra, f"controller.evolve_rounds={rounds}"])
    ctl.act(0, v, u)
    return cfg, ctl, v, u


def test_the_evolution_wins_where_the_first_search_fails():
    # paper-n15 seed 0: the 80-round first search ends predicted to fail (as do the long search,
    # the restarts and the head search, above)
    cfg, ctl, v, u = evolved(0, 0, EVOLVE_ONLY + ["controller.rescue_rounds=1"])  # the rescue on, the evolution off
    assert not ctl._succeeds(0, v, u, ctl.plan) and "evolved" not in ctl.rescue_note
    assert ctl.rescue_note.endswith("the search went on for 1 more (controller.rescue_rounds), no restart: "
                                    "the plan taken is predicted to fail")
    cfg, ctl, v, u = evolved(0, 400)
    assert ctl._succeeds(0, v, u, ctl.plan), ctl.rescue_note
    g = ctl.evolve_run
    assert ctl.rescue_note == ("the first plan was predicted to fail after 80 search rounds; evolved sparse plans for "
                               f"{g} generations (controller.evolve_rounds): the plan taken is predicted to succeed")
    assert 1 < g < 400  # it stopped at the first plan predicted to succeed, and counts the generations it ran:
    cfg, short, v, u = evolved(0, g - 1)
    assert not short._succeeds(0, v, u, short.plan) and short.evolve_run == g - 1
    assert short.rescue_note.endswith(f"{g - 1} generations (controller.evolve_rounds) in vain: the plan taken is predicted to fail")
    a1, b1, a2, b2 = predicted_fires(ctl, v, u, ctl.plan)
    assert a1 > 0 and a1 >= 2 * b1 and b2 > 0 and b2 >= 2 * a2, (a1, b1, a2, b2)
    assert ctl.plan.min() >= ctl.lo and ctl.plan.max() <= ctl.hi


def test_the_evolution_runs_before_the_long_search_and_spares_it():
    # paper-n15 seed 0 at the default budgets: the 80-round plan fails, the evolution wins, and
    # neither the long search, the restarts nor the head search run (they took ~20 s here)
    cfg, ctl, v, u = first_solve_parts(0)
    calls = count_rates(ctl)
    ctl.act(0, v, u)
    assert ctl._succeeds(0, v, u, ctl.plan)
    assert ctl.rescue_note.startswith("the first plan was predicted to fail after 80 search rounds; evolved sparse plans")
    assert "went on" not in ctl.rescue_note and calls[0] < 100  # 80 rounds, the start, the pulse plans' rates


def test_no_evolution_where_the_first_search_succeeds_or_the_rescue_does_not_apply():
    cfg, ctl, v, u = evolved(9, 400, RESTARTS)  # succeeds inside the first rounds (above)
    assert ctl._succeeds(0, v, u, ctl.plan) and ctl.evolve_run == 0 and ctl.rescue_note is None
    for extra in (["clock.mode=realtime"], ["controller.noise_std=1.0", "controller.candidates=32"]):
        cfg, ctl, v, u = evolved(0, 400, EVOLVE_ONLY + extra)
        assert ctl.evolve_run == 0 and ctl.rescue_note is None
    cfg, ctl, v, u = evolved(7, 400)  # unreachable
    assert ctl.evolve_run == 0 and ctl.rescue_note is None


@pytest.mark.parametrize("candidates", [1, 2])
def test_the_evolution_runs_with_the_smallest_batches(candidates):
    cfg, ctl, v, u = evolved(0, 3, EVOLVE_ONLY + [f"controller.candidates={candidates}"])
    assert ctl.evolve_run == 3 and ctl.plan.min() >= ctl.lo and ctl.plan.max() <= ctl.hi


def test_a_rescue_that_finds_nothing_leaves_the_whole_episode_as_it_was():
    # paper-n15 seed 0: neither the restarts, the head search nor two generations of the
    # evolution succeed; every later solve must draw what it would have drawn without them
    inputs = []
    for extra in (["controller.rescue_restarts=0", "controller.head_rounds=0"],
                  ["controller.rescue_restarts=2", "controller.head_rounds=40", "controller.evolve_rounds=2"]):
        cfg, ctl, v, u = first_solve_parts(0, HEADS + extra)
        seq = [ctl.act(0, v, u)]
        for k in range(1, 6):
            seq.append(ctl.act(k, ctl.pred_v[0] + (0.5 if k == 3 else 0.0), ctl.pred_u[0]))  # k = 3 off the path
        inputs.append(np.array(seq))
    assert "evolved sparse plans for 2 generations (controller.evolve_rounds) in vain, then the search went on" in ctl.rescue_note
    assert "I1 alone" in ctl.rescue_note and ctl.rescue_note.endswith("predicted to fail")
    np.testing.assert_array_equal(inputs[0], inputs[1])


def test_a_cancelled_first_solve_answers_at_once():
    # paper-n15 seed 0 at the default budgets: the first solve would run every stage (~30 s)
    cfg, ctl, v, u = first_solve_parts(0)
    calls = count_rates(ctl)
    ctl.cancelled = lambda: True
    i = ctl.act(0, v, u)
    assert i.shape == (5,) and calls[0] <= 3 and ctl.plan is not None
    assert ctl.rescue_note == "the first solve was cut short (a stop signal, or the plant went away)"


# -- planning against process noise (controller.noise_std) ----------------------------------

ROBUST = ["controller.noise_std=1.0", "controller.noise_paths=8"]


def test_under_noise_std_a_plan_scores_its_chances_of_success_and_of_i1_over_the_sampled_paths():
    from spikeloop.objective import meets_criterion, plan_score

    cfg, ctl, v, u = first_solve_parts(0, ROBUST)
    rng = np.random.default_rng(5)
    plans = rng.choice([ctl.lo, ctl.hi], size=(6, cfg.n_steps, ctl.net.ctrl.size), p=[0.8, 0.2])
    got = ctl.rate(0, v, u, plans)
    assert ctl.paths.shape == (cfg.n_steps, 1, 8, 15) and 0.5 < ctl.paths.std() < 1.5
    for plan, score in zip(plans, got):
        counts = np.array([ctl.counts(0, ctl.model.rollout_exact(v, u, plan[None], keep=False,
                                                                 noise=ctl.paths[:, 0, j])[0])[0] for j in range(8)])
        i1 = (counts[:, 0] > 0) & (counts[:, 0] >= 2 * counts[:, 1])
        want = (mpc.ROBUST_SUCCESS * meets_criterion(counts).mean() + mpc.ROBUST_I1 * i1.mean()
                + mpc.ROBUST_MEAN * plan_score(counts, cfg, cfg.controller.violation_weight).mean())
        assert score == pytest.approx(want, abs=1e-9)
    # a plan the exact model says succeeds has chance 1 under a noise too small to move a fire
    _, nominal, v, u = first_solve_parts(1)
    nominal.act(0, v, u)
    assert nominal._succeeds(0, v, u, nominal.plan)
    tiny = first_solve_parts(1, ["controller.noise_std=1e-9"])[1]
    want = mpc.ROBUST_SUCCESS + mpc.ROBUST_I1 + mpc.ROBUST_MEAN * nominal.rate(0, v, u, nominal.plan[None])[0]
    assert tiny.rate(0, v, u, nominal.plan[None])[0] == pytest.approx(want)


def test_the_plans_of_one_solve_meet_the_same_noise_paths():
    _, ctl, v, u = first_solve_parts(1, ["controller.noise_std=1.0"])  # 16 paths: 128 plans a rollout
    rng = np.random.default_rng(2)
    plans = rng.choice([ctl.lo, ctl.hi], size=(300, 20, 5), p=[0.7, 0.3])
    together = ctl.rate(0, v, u, plans)
    alone = np.array([ctl.rate(0, v, u, p[None])[0] for p in plans[::37]])
    assert np.array_equal(together[::37], alone)
    assert len(set(np.round(together, 6))) > 5  # the plans differ: a test that can fail
    before = ctl.paths.copy()
    ctl.rate(1, v, u, plans[:2, 1:])  # the next solve draws new paths
    assert not np.array_equal(ctl.paths, before[1:])


def test_noise_std_leaves_the_search_draws_as_they_are_and_turns_the_rescue_off():
    plain = first_solve_parts(0)[1]
    _, robust, v, u = first_solve_parts(0, ROBUST)
    assert plain.rescue and not robust.rescue
    assert plain.rng.bit_generator.state == robust.rng.bit_generator.state
    robust.rate(0, v, u, np.zeros((3, 20, 5)))
    assert plain.rng.bit_generator.state == robust.rng.bit_generator.state


def test_control_against_process_noise_is_seeded():
    small = ROBUST + ["controller.pulse_keep=0", "controller.candidates=32", "controller.first_search_rounds=4",
                      "controller.search_rounds=2", "controller.noise_paths=4"]
    cfg = config.load("paper-n15", small)
    noisy = config.load("paper-n15", ["noise.current_std=1.0"])
    a, b = (episode.run(cfg, 3, plant_cfg=noisy) for _ in range(2))
    assert np.array_equal(a.i_ctrl, b.i_ctrl) and np.array_equal(a.v, b.v)
    blind = episode.run(config.load("paper-n15", small[2:]), 3, plant_cfg=noisy)
    assert not np.array_equal(blind.i_ctrl, a.i_ctrl)


@pytest.mark.parametrize("field, value, what", [("noise_std", "-1", "controller.noise_std"),
                                                ("noise_std", "1e308", "controller.noise_std must be a number 0-100"),
                                                ("noise_paths", "0", "controller.noise_paths"),
                                                ("noise_paths", "100000000", "an integer 1-1024")])
def test_bad_noise_planning_settings_are_refused(field, value, what):
    with pytest.raises(config.ConfigError, match=what):
        config.load("paper-n15", [f"controller.{field}={value}"])


class _Replay:
    """Applies a fixed sequence of inputs, one row a step."""

    def __init__(self, rows):
        self.rows = rows

    def reset(self):
        pass

    def act(self, k, v, u):
        return self.rows[k]


def test_the_search_holds_undriven_neurons_below_rest_and_needs_it():
    # paper-n15 seed 104 (a validation seed): lost at u_min = 0, won with the default bound
    cfg = config.load("paper-n15")
    assert cfg.controller.u_min < 0
    ep = episode.run(cfg, 104)
    assert ep.success and ep.i_ctrl.min() == cfg.controller.u_min, ep.fires
    # the same inputs with every held entry at 0 instead: the plant is exact, so the run replays
    # bit for bit but for the holds, and V_ctrl's undriven neurons now fire and spoil it
    held = np.maximum(ep.i_ctrl, 0.0)
    controllers.register("_test_replay", lambda c, n, s: _Replay(held))
    try:
        unheld = episode.run(cfg, 104, "_test_replay")
    finally:
        controllers.REGISTRY.pop("_test_replay")
    ctrl_fires = lambda e: int((e.v[:, e.net.ctrl] >= cfg.neuron.v_peak).sum())
    assert not unheld.success and ctrl_fires(unheld) > ctrl_fires(ep), (unheld.fires, ctrl_fires(unheld), ctrl_fires(ep))


@pytest.mark.parametrize("name", ["paper", "random"])
def test_paper_and_random_inputs_stay_non_negative_under_a_negative_bound(name):
    cfg = config.load("paper-n15", ["controller.iterations=2"])
    assert cfg.controller.u_min < 0
    ep = episode.run(cfg, 1, name)
    assert ep.i_ctrl.min() >= 0.0 and ep.i_ctrl.max() <= cfg.controller.u_max


def test_the_real_time_planner_does_not_hold_below_rest():
    from spikeloop import anytime

    cfg = config.load("paper-n15")
    assert cfg.controller.u_min < 0
    assert anytime.PlanSearch(cfg, network.generate(cfg, 0), 0).lo == 0.0


def test_the_rescue_stages_run_at_the_default_bound():
    # the stage tests above are pinned to u_min = 0; paper-n15 seed 0 fails at any bound, so here
    # every stage runs with V_ctrl held below rest and must keep its plan inside the bounds
    held = [x for x in HEADS if x not in UNHELD] + ["controller.head_rounds=40"]
    cfg, ctl, v, u = first_solve_parts(0, held)
    assert ctl.lo == cfg.controller.u_min < 0
    ctl.act(0, v, u)
    note = ctl.rescue_note
    assert "went on for 20 more" in note and "2 restarts" in note and "I1 alone" in note, note
    assert note.endswith("predicted to fail")
    assert ctl.plan.min() >= ctl.lo and ctl.plan.max() <= ctl.hi and (ctl.plan == ctl.lo).any()
