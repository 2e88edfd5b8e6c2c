"""Noise, heterogeneous neurons and a plant that differs from the controller's model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spikeloop import config, controllers, episode, izhikevich as izh, network, observer, plant as pl

N15 = config.load("paper-n15")
NOISY = ["noise.current_std=1.0", "noise.v_std=0.5"]


def drive(p: pl.Plant, steps: int, seed: int = 1):
    """Random currents into V_ctrl; the true v, u and the measured v of every step."""
    rng = np.random.default_rng(seed)
    v, u, vm = [], [], []
    for _ in range(steps):
        v.append(p.state.v.copy())
        u.append(p.state.u.copy())
        vm.append(p.measured_v())
        p.apply_control(rng.uniform(0, 40, p.net.ctrl.size))
    return np.array(v), np.array(u), np.array(vm)


# -- off by default: bit-identical to the plant without noise ---------------------


def test_noise_and_jitter_off_change_nothing():
    net = network.generate(N15, 0)
    a, b = pl.Plant(N15, net), pl.Plant(N15, net, seed=5)
    va, _, ma = drive(a, 200)
    vb, _, mb = drive(b, 200)
    assert np.array_equal(va, vb) and np.array_equal(ma, va) and np.array_equal(mb, vb)
    assert pl.jittered_params(N15, net.n, 5) == izh.params_from(N15)


def test_a_plant_with_noise_needs_its_seed():
    cfg = config.load("paper-n15", NOISY)
    with pytest.raises(ValueError, match="seed"):
        pl.Plant(cfg, network.generate(cfg, 0))


# -- seeded ------------------------------------------------------------------------


def test_noise_is_seeded_reruns_are_identical():
    cfg = config.load("paper-n15", NOISY + ["neuron.jitter=0.1"])
    net = network.generate(cfg, 0)
    runs = [drive(pl.Plant(cfg, net, seed=s), 300) for s in (4, 4, 5)]
    for x, y in zip(runs[0], runs[1]):
        assert np.array_equal(x, y)
    assert not np.array_equal(runs[0][0], runs[2][0])
    # a reset plant runs the same again
    p = pl.Plant(cfg, net, seed=4)
    drive(p, 50)
    p.reset()
    assert np.array_equal(drive(p, 300)[0], runs[0][0])
    # episodes too
    e1 = episode.run(N15, 2, "random", plant_cfg=cfg)
    e2 = episode.run(N15, 2, "random", plant_cfg=cfg)
    assert np.array_equal(e1.v, e2.v) and np.array_equal(e1.v_measured, e2.v_measured)


def test_process_noise_moves_the_state_measurement_noise_only_what_is_published():
    net = network.generate(N15, 0)
    clean, _, _ = drive(pl.Plant(N15, net), 100)
    v, _, vm = drive(pl.Plant(config.load("paper-n15", ["noise.v_std=0.5"]), net, seed=0), 100)
    assert np.array_equal(v, clean)  # measurement noise leaves the plant alone
    assert 0.4 < np.std(vm - v) < 0.6
    v2, _, vm2 = drive(pl.Plant(config.load("paper-n15", ["noise.current_std=1.0"]), net, seed=0), 100)
    assert not np.array_equal(v2, clean) and np.array_equal(vm2, v2)


def test_measured_v_is_the_same_however_often_it_is_asked_for():
    p = pl.Plant(config.load("paper-n15", NOISY), network.generate(N15, 0), seed=0)
    first = p.measured_v()
    assert np.array_equal(first, p.measured_v())
    p.advance(np.zeros(15))
    assert not np.array_equal(first, p.measured_v())


# -- jitter ---------------------------------------------------------------------------


def test_jitter_draws_per_neuron_within_its_spread_from_the_network_seed():
    cfg = config.load("paper-n15", ["neuron.jitter=0.1"])
    nom = izh.params_from(cfg)
    p = pl.jittered_params(cfg, 15, 0)
    for k in ("a", "b", "c", "d"):
        x, x0 = getattr(p, k), getattr(nom, k)
        assert x.shape == (15,) and np.unique(x).size == 15
        assert np.all(np.abs(x / x0 - 1) <= 0.1)
    assert (p.v_peak, p.dt) == (nom.v_peak, nom.dt)
    assert np.array_equal(p.a, pl.jittered_params(cfg, 15, 0).a)
    assert not np.array_equal(p.a, pl.jittered_params(cfg, 15, 1).a)
    plant = pl.Plant(cfg, network.generate(cfg, 0), seed=0)
    assert np.array_equal(plant.p.c, p.c) and np.array_equal(plant.state.v, p.c)  # each neuron starts at its c


def test_step_takes_per_neuron_parameters_numpy_and_torch():
    cfg = config.load("paper-n15", ["neuron.jitter=0.2"])
    p = pl.jittered_params(cfg, 15, 3)
    rng = np.random.default_rng(0)
    v, u, cur = rng.uniform(-70, 40, 15), rng.uniform(-15, 5, 15), rng.uniform(0, 20, 15)
    vn, un = izh.step(v, u, cur, p)
    for i in range(15):  # neuron by neuron with scalar parameters
        pi = p._replace(a=p.a[i], b=p.b[i], c=p.c[i], d=p.d[i])
        vi, ui = izh.step(v[i], u[i], cur[i], pi)
        assert (vi, ui) == (vn[i], un[i])
    tv, tu = izh.step(torch.tensor(v)[None], torch.tensor(u)[None], torch.tensor(cur)[None], p)
    assert tv.dtype == torch.float64
    np.testing.assert_array_equal(tv[0].numpy(), vn)
    np.testing.assert_array_equal(tu[0].numpy(), un)
    np.testing.assert_array_equal(izh.step_u(torch.tensor(v), torch.tensor(u), p).numpy(), izh.step_u(v, u, p))


# -- the observer under noise ----------------------------------------------------------


@pytest.mark.parametrize("v_std", [0.5, 2.0])
def test_the_observer_under_noise_stays_bounded(v_std):
    cfg = config.load("paper-n15", [f"noise.v_std={v_std}", "noise.current_std=1.0"])
    p = pl.Plant(cfg, network.generate(cfg, 0), seed=0)
    robust, naive = observer.UObserver(15, p.p, v_std=v_std), observer.UObserver(15, p.p)
    rng = np.random.default_rng(1)
    err, err_naive = [], []
    for k in range(2000):
        v = p.measured_v()
        err.append(np.abs(robust.observe(k, v) - p.state.u).max())
        err_naive.append(np.abs(naive.observe(k, v) - p.state.u).max())
        p.apply_control(rng.uniform(0, 40, 5))
    err = np.array(err)
    # the filtered noise (a b v_std / sqrt(2 a) ~ 0.045 v_std) and no drift over 2 s
    assert err.max() < 0.25 * v_std
    assert err[1000:].max() <= 1.5 * err[:1000].max()
    # deciding fires from the noisy v alone is what goes wrong
    assert max(err_naive) > 5 * err.max()


def test_the_observer_without_noise_is_unchanged():
    p = pl.Plant(N15, network.generate(N15, 0))
    a, b = observer.UObserver(15, p.p), observer.UObserver(15, p.p, v_std=0.0)
    v, u, _ = drive(p, 200)
    for k in range(200):
        assert np.array_equal(a.observe(k, v[k]), u[k]) and np.array_equal(b.observe(k, v[k]), u[k])


# -- plant_cfg and model: the plant changes, the controller's model does not ------------------


class Probe(controllers.NoControl):
    """Records what it was built with."""

    name = "probe"
    seen: list = []

    def __init__(self, cfg, net, seed):
        super().__init__(cfg, net, seed)
        Probe.seen.append((cfg, net))

    def act(self, k, v, u):
        Probe.seen.append(("v", np.array(v)))
        return np.full(self.nc, 20.0)


@pytest.fixture(autouse=True)
def probe_registered():
    controllers.register("probe", Probe)
    yield
    controllers.REGISTRY.pop("probe", None)


@pytest.mark.parametrize("override", ["synapse.model=hard", "neuron.jitter=0.1", "network.i_ex=20", "neuron.a=0.12"])
def test_plant_cfg_changes_the_plant_and_not_the_controllers_model(override):
    pc = config.load("paper-n15", [override])
    Probe.seen.clear()
    nominal = episode.run(N15, 1, "probe")
    ctl_cfg, ctl_net = Probe.seen[0]
    Probe.seen.clear()
    changed = episode.run(N15, 1, "probe", plant_cfg=pc)
    cfg2, net2 = Probe.seen[0]
    assert cfg2 is N15 and cfg2 == ctl_cfg
    assert net2.fingerprint() == ctl_net.fingerprint() == network.generate(N15, 1).fingerprint()
    assert not np.array_equal(nominal.v, changed.v)  # the plant is another one
    assert changed.plant_cfg is pc and changed.cfg is N15
    if override.startswith("network"):
        assert changed.net.i_ex == 20.0 and net2.i_ex == 15.0


def test_the_controller_sees_the_measured_v():
    pc = config.load("paper-n15", ["noise.v_std=0.5"])
    Probe.seen.clear()
    ep = episode.run(N15, 1, "probe", plant_cfg=pc)
    seen = np.array([x[1] for x in Probe.seen[1:]])
    k0 = N15.init.steps
    assert np.array_equal(seen, ep.v_measured[k0:k0 + N15.n_steps])
    assert not np.array_equal(seen, ep.v[:-1])


def test_episode_records_what_a_recording_holds():
    ep = episode.run(N15, 0, "random")
    k0, n = N15.init.steps, N15.n_steps
    assert ep.v_measured.shape == (k0 + n + 1, 15) and ep.i_ext.shape == (k0 + n, 15)
    assert np.array_equal(ep.v_measured[k0:], ep.v)
    assert np.array_equal(ep.i_ext[k0:, ep.net.ctrl], ep.i_ctrl)
    assert not ep.i_ext[k0:, ep.net.v1].any()
    assert np.array_equal(ep.i_ext[:k0], pl.Plant(N15, ep.net).init_currents(0))


# -- the clairvoyant bound (benchmarks/noise_bound.py) -----------------------------


def test_the_exact_model_told_the_plants_process_noise_predicts_the_noisy_plant_bit_for_bit():
    from spikeloop import mpc
    from spikeloop.benchmarks.noise_bound import future_noise

    cfg = config.load("paper-n15", ["noise.current_std=1.0", "task.t_e=80"])
    net = network.generate(cfg, 3)
    p = pl.Plant(cfg, net, seed=3)
    noise = future_noise(cfg, net.n, 3)
    rng = np.random.default_rng(0)
    plan = rng.choice([0.0, 40.0], size=(60, net.ctrl.size), p=[0.7, 0.3])
    for cur in p.init_currents(3):
        p.advance(cur)
    k0 = cfg.init.steps
    v0, u0 = p.state.v.copy(), p.state.u.copy()
    vs = []
    for row in plan:
        p.apply_control(row)
        vs.append(p.state.v.copy())
    m = mpc.Model(cfg, net)
    _, told, _ = m.rollout_exact(v0, u0, plan[None], keep=True, noise=noise[k0:k0 + len(plan)])
    _, blind, _ = m.rollout_exact(v0, u0, plan[None], keep=True)
    assert np.array_equal(told[0], np.array(vs))
    assert not np.array_equal(blind[0], np.array(vs))  # the noise matters: a test that can fail


def test_noise_bound_runs_the_four_cases_and_leaves_the_registry_as_it_was():
    from spikeloop.benchmarks import noise_bound

    before = set(controllers.REGISTRY)
    r = noise_bound.bench(["paper-n15"], range(1, 2), sets=["controller.noise_paths=2"])
    assert set(controllers.REGISTRY) == before
    (row,) = r["rows"]
    assert {"nominal", "noisy", "robust", "clairvoyant"} <= set(row)
    assert row["robust"]["fires"] != row["noisy"]["fires"]  # it plans otherwise on the same plant
    # the nominal case is the plain evaluate run of the seed
    ep = episode.run(config.load("paper-n15"), 1)
    assert row["nominal"]["objective"] == ep.objective and row["nominal"]["success"] == ep.success
    assert row["noisy"]["fires"] != row["nominal"]["fires"]
    # rating its plans on held-out paths leaves the robust controller's run as it is
    robust = config.load("paper-n15", ["controller.noise_paths=2", "controller.noise_std=1.0"])
    plain = episode.run(robust, 1, plant_cfg=config.load("paper-n15", ["noise.current_std=1.0"]))
    assert row["robust"]["fires"] == plain.fires.as_dict() and row["robust"]["objective"] == plain.objective
    chance = row["robust"]["chance"]
    assert len(chance) == N15.n_steps and all(0.0 <= c <= 1.0 for c in chance)
    assert len(set(chance)) > 1  # rated afresh at every step
    text = "\n".join(noise_bound.format_rows(r))
    assert "paper-n15: nominal" in text and "robust" in text and "clairvoyant" in text
    assert row["robust"]["switch_step"] == N15.switch_step
    assert f"{chance[0]:.2f} / {chance[N15.switch_step]:.2f}" in text


def test_noise_bound_refuses_bad_input_in_one_line(capsys):
    from spikeloop.benchmarks import noise_bound

    for argv, what in ((["--std", "0"], "--std must be a positive number"), (["--presets", "nope"], "unknown preset"),
                       (["--set", "controller.noise_paths=0"], "controller.noise_paths"),
                       (["--set", "controller.noise_std=0.5"], "--set controller.noise_std: the columns set it")):
        with pytest.raises(SystemExit) as e:
            noise_bound.main(argv)
        assert e.value.code == 2 and what in capsys.readouterr().err


def test_noise_draws_keep_the_network_and_neurons_and_redraw_only_the_noise():
    from spikeloop.benchmarks.identification import NOISY as BENCH_NOISY, noise_draws

    draws = noise_draws("paper-n15", 3)
    assert noise_draws("paper-n15", 1) == draws[:1]  # one draw is the plant's default noise: earlier figures stand
    assert config.load("paper-n15", draws[0]) == N15
    cfgs = [config.load("paper-n15", BENCH_NOISY + d) for d in draws]
    net = network.generate(cfgs[0], 3)
    assert all(np.array_equal(network.generate(c, 3).weights, net.weights) for c in cfgs)
    p0 = pl.jittered_params(cfgs[0], net.n, 3)
    assert all(np.array_equal(a, b) for c in cfgs for a, b in zip(pl.jittered_params(c, net.n, 3), p0))
    runs = [drive(pl.Plant(c, net, seed=3), 30)[0] for c in cfgs]
    assert not np.array_equal(runs[0], runs[1]) and not np.array_equal(runs[1], runs[2])


def test_the_draws_summary_names_the_draw_of_every_failed_run(capsys):
    from types import SimpleNamespace

    from spikeloop.benchmarks.identification import noise_draws, summary_rows

    cfgs = [config.load("paper-n15", d) for d in noise_draws("paper-n15", 2)]
    run = lambda seed, c, ok: SimpleNamespace(seed=seed, plant_cfg=c, success=ok, objective=1)  # noqa: E731
    one = summary_rows("paper-n15", {"k": [run(0, cfgs[0], False), run(1, cfgs[0], True)]})[0]
    assert one["failed_seeds"] == [0] and "failed_seeds_are" not in one  # one draw: seeds, as before
    two = summary_rows("paper-n15", {"k": [run(0, cfgs[0], False), run(0, cfgs[1], True), run(1, cfgs[1], False)]})[0]
    offsets = [c.noise.seed_offset for c in cfgs]
    assert two["failed_seeds"] == [[0, offsets[0]], [1, offsets[1]]] and two["success"] == 1 and two["of"] == 3


# -- the feedback rule in I1 (benchmarks/noise_gate.py) ------------------------------


def _gated(seed):
    from spikeloop.benchmarks.noise_gate import Gated

    cfg = config.load("paper-n15", ["controller.noise_std=1.0", "controller.noise_paths=2"])
    net = network.generate(cfg, seed)
    ctl = Gated(cfg, net, seed)
    ctl.reset()
    p = pl.Plant(cfg, net, seed=seed)
    for cur in p.init_currents(seed):
        p.advance(cur)
    return cfg, ctl, p.state.v.copy(), p.state.u.copy()


def test_the_gated_rollout_is_the_plans_own_with_the_inputs_held_from_the_step_i1_is_met():
    from spikeloop.objective import phase_met

    cfg, ctl, v, u = _gated(3)
    rng = np.random.default_rng(4)
    plans = rng.choice([ctl.lo, ctl.hi], size=(64, cfg.n_steps, ctl.net.ctrl.size), p=[0.5, 0.5])
    noise = rng.normal(0.0, 1.0, (cfg.n_steps, ctl.net.n))
    got = ctl.gated_fires(0, v, u, plans, noise)
    gate = ctl.gated_steps(0, cfg.n_steps)
    in_i1 = np.arange(cfg.n_steps) < cfg.switch_step - 1  # the fires at steps 1..T_s - 1
    held = 0
    for plan, fires in zip(plans, got):
        # replay open loop, step by step: a gated input is held where the plan's fires before it meet I1
        replay = plan.copy()
        for h in np.flatnonzero(gate):
            f = ctl.model.rollout_exact(v, u, replay[None], keep=False, noise=noise)[0][0]
            if phase_met(*f[:h][in_i1[:h]].sum(0)):
                replay[h] = ctl.lo
        held += not np.array_equal(replay, plan)
        assert np.array_equal(fires, ctl.model.rollout_exact(v, u, replay[None], keep=False, noise=noise)[0][0])
    assert 0 < held < len(plans)  # both kinds of plan: a test that can fail


def test_the_gated_controller_holds_its_inputs_in_i1_once_its_criterion_is_met():
    from spikeloop.benchmarks.noise_gate import Gated

    cfg, ctl, v, u = _gated(1)
    ts = cfg.switch_step
    assert ctl.gated_steps(0, cfg.n_steps).tolist() == [True] * (ts - 2) + [False] * (cfg.n_steps - ts + 2)
    assert ctl.gated_steps(ts - 3, 2).tolist() == [True, False]
    with pytest.raises(ValueError, match="needs controller.noise_std"):
        Gated(N15, ctl.net, 1)
    ctl.seen[:2] = (1, 0)  # V1 fired once and V2 not: I1 is met
    assert (ctl.act(1, v, u) == ctl.lo).all()
    late = _gated(1)[1]
    late.seen[:2] = (1, 0)
    assert not ctl.gated_steps(cfg.switch_step - 2, 1)[0]  # an input that reaches I2 is not held
    assert (late.act(cfg.switch_step - 2, v, u) > late.lo).any()


def test_noise_gate_refuses_bad_input_in_one_line(capsys):
    from spikeloop.benchmarks import noise_gate

    before = set(controllers.REGISTRY)
    for argv, what in ((["--std", "0"], "--std must be a positive number"), (["--presets", "nope"], "unknown preset"),
                       (["--seeds", "3:1"], "--seeds")):
        with pytest.raises(SystemExit) as e:
            noise_gate.main(argv)
        assert e.value.code == 2 and what in capsys.readouterr().err
    assert set(controllers.REGISTRY) == before


def test_the_v1_variant_of_the_rule_holds_only_the_v_ctrl_neurons_with_an_edge_into_v1():
    from spikeloop.benchmarks.noise_gate import GatedIntoV1

    cfg, full, v, u = _gated(1)
    ctl = GatedIntoV1(cfg, full.net, 1)
    ctl.reset()
    net = ctl.net
    want = [any(d in net.v1 and not net.inhibitory[j] for d in net.dst[net.src == j]) for j in net.ctrl]
    assert ctl.held.tolist() == want and 0 < sum(want) < len(want)  # some held, some not: a test that can fail
    assert full.held.all()
    ctl.seen[:2] = (1, 0)
    out = ctl.act(1, v, u)
    assert (out[ctl.held] == ctl.lo).all()
