"""The offline plan search that tells whether a network is winnable (benchmarks/plan_oracle.py)."""

from __future__ import annotations

import numpy as np
import pytest

from spikeloop import config, episode, network
from spikeloop.benchmarks import plan_oracle
from spikeloop.objective import fire_counts

ACTIVE = config.load("paper-n15", ["init.amplitude=20"])


def replayed(cfg, seed, plan):
    """The plant's fires under `plan`, applied open loop to V_ctrl from t = 0, and the fires at t = 0."""
    net = network.generate(cfg, seed)
    plant, _ = episode.initialise(cfg, net, seed)
    vs = [plant.state.v.copy()]
    for row in plan:
        cur = np.zeros(net.n)
        cur[net.ctrl] = row
        plant.advance(cur)
        vs.append(plant.state.v.copy())
    return fire_counts(np.array(vs), cfg, net.v1, net.v2), int((vs[0] >= cfg.neuron.v_peak).sum())


def test_a_win_is_a_plan_the_plant_confirms():
    r = plan_oracle.search(ACTIVE, 0, generations=50)
    assert r["success"] and 0 < r["generations"] < 50, r
    f, at_start = replayed(ACTIVE, 0, r["plan"])
    assert at_start > 0  # the fires already seen at t = 0 count in I1, as the run counts them
    assert f.success and f.as_dict() == r["fires"], (f, r["fires"])
    assert not episode.run(ACTIVE, 0, "none").success  # without the plan it fails


def test_a_loss_stops_at_the_generations_asked():
    r = plan_oracle.search(ACTIVE, 9, generations=3)
    assert not r["success"] and r["generations"] == 3 and r["reachable"], r
    assert replayed(ACTIVE, 9, r["plan"])[0].as_dict() == r["fires"]


def test_the_command_prints_a_line_per_seed_and_refuses_a_plant_unlike_its_model(capsys):
    assert plan_oracle.main(["paper-n15", "--seeds", "1:2", "--set", "init.amplitude=20", "--generations", "5"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("seed 1: won after 2 generations") and out.endswith("won 1 of 1\n"), out
    for bad, why in [(["--set", "neuron.jitter=0.1"], "not this plant"), (["--set", "init.amplitude=x"], "init.amplitude"),
                     (["--generations", "-1"], "must be 0 or more")]:
        with pytest.raises(SystemExit) as e:
            plan_oracle.main(["paper-n15", *bad])
        assert e.value.code == 2 and why in capsys.readouterr().err
    with pytest.raises(ValueError, match="noise.current_std=1"):
        plan_oracle.search(config.load("paper-n15", ["noise.current_std=1.0"]), 0, 1)


def test_the_pulse_scan_tallies_every_pulse_and_its_heads_replay_on_the_plant(capsys):
    cfg = config.load("paper-n30")
    r = plan_oracle.pulse_scan(cfg, 24, 7)
    assert sum(r["i1_fires"].values()) == r["pulses"] == (cfg.switch_step - 2) * 4 * plan_oracle.PULSE_LEVELS
    met = r["i1_met"]
    assert met and len(met) < r["pulses"]  # some pulses meet I1, most do not: a test that can fail
    net = network.generate(cfg, 24)
    col = int(np.flatnonzero(net.ctrl == 7)[0])
    for head in met[:: max(1, len(met) // 5)]:
        k, w, a = head["pulse"]
        plan = np.full((cfg.n_steps, net.ctrl.size), cfg.controller.u_min)
        plan[k:k + w, col] = a  # the amplitude as printed, rounded: a replay that can differ near a threshold
        f, _ = replayed(cfg, 24, plan)
        assert f.v1_i1 > 0 and f.v1_i1 >= 2 * f.v2_i1 and [f.v1_i2, f.v2_i2] == head["i2"], (head, f)
    assert plan_oracle.main(["paper-n30", "--seeds", "24:25", "--pulses", "7"]) == 0
    assert f"the {len(met)} that meet I1" in capsys.readouterr().out
    assert plan_oracle.main(["paper-n30", "--seeds", "24:25", "--pulses", "12"]) == 2
    assert "--pulses 12: not a V_ctrl neuron" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        plan_oracle.main(["paper-n30", "--seeds", "24:25", "--pulses", "7", "--restart", "1"])
    assert e.value.code == 2 and "--restart is the search's" in capsys.readouterr().err


def test_the_pulse_scan_counts_the_fires_at_t0_in_i1_as_the_run_does():
    r = plan_oracle.pulse_scan(ACTIVE, 0, 0)
    silent = np.full((ACTIVE.n_steps, 5), ACTIVE.controller.u_min)  # a pulse at u_min is no pulse
    f, at_start = replayed(ACTIVE, 0, silent)
    assert at_start > 0  # the active start fires at t = 0: a test that can fail
    assert r["i1_fires"].get(f"{f.v1_i1}/{f.v2_i1}", 0) >= 4 * 8  # one u_min pulse per start and width


def test_the_grid_scan_tries_every_plan_and_its_best_replays_on_the_plant(capsys):
    cfg = config.load("paper-n15")
    r = plan_oracle.grid_scan(cfg, 2, [0, 1])
    k = cfg.switch_step - 2
    assert r["plans"] == 2 ** (2 * k) == sum(r["i1_fires"].values()) and r["steps"] == k
    assert 0 < r["i1_met"] < r["plans"] and 0 < r["any"] <= sum(r["successes"].values()), r["successes"]
    best = r["best"]
    assert (best["plan"][k:] != cfg.controller.u_min).any() == bool(r["continuations"][best["continuation"]])
    assert set(np.unique(best["plan"][:k])) <= {cfg.controller.u_min, cfg.controller.u_max}
    f, _ = replayed(cfg, 2, best["plan"])
    assert f.success and f.as_dict() == best["fires"] and best["i2_margin"] == f.v2_i2 - 2 * f.v1_i2, (f, best)
    none = plan_oracle.grid_scan(cfg, 0, [0, 1])  # a grid where V1 never fires without V2: nothing meets I1
    assert none["i1_met"] == 0 and none["best"] is None and not any(none["successes"].values()) and none["any"] == 0
    assert plan_oracle.main(["paper-n15", "--seeds", "2:3", "--grid", "0,1"]) == 0
    assert f"{r['i1_met']:,} meet I1; successes" in capsys.readouterr().out


@pytest.mark.parametrize("args, code, why", [
    (["--grid", "12"], 2, "distinct V_ctrl neurons"),
    (["--grid", "0,0"], 2, "distinct V_ctrl neurons"),
    (["--grid", "0,x"], 2, "comma-separated"),
    (["--grid", "0,1,2", "--levels", "3"], 2, "over 4,194,304"),
    (["--grid", "0", "--levels", "1"], 2, "at least 2"),
    (["--levels", "3"], 2, "--levels is the grid scan's"),
    (["--grid", "0", "--pulses", "0"], 2, "two scans"),
    (["--grid", "0", "--generations", "5"], 2, "--generations is the search's, not the grid scan's"),
])
def test_the_grid_scan_refuses_what_it_cannot_scan_in_one_line(capsys, args, code, why):
    try:
        got = plan_oracle.main(["paper-n15", "--seeds", "0:1", *args])
    except SystemExit as e:
        got = e.code
    err = capsys.readouterr().err
    assert got == code and why in err and "Traceback" not in err, err


def test_the_grid_into_v1_scans_the_ways_into_v1_on_as_many_levels_as_fit(capsys, monkeypatch):
    cfg = config.load("paper-n15")
    monkeypatch.setattr(plan_oracle, "GRID_MAX", 1 << 16)  # 4^8 or 2^16 plans over the 8 steps of I1
    for seed, ways in ((1, [2]), (2, [0, 1, 4])):  # one way into V1, and three (the first two scanned)
        net = network.generate(cfg, seed)
        assert network.ctrl_into(net, net.v1).tolist() == ways
        r = plan_oracle.grid_scan(cfg, seed, plan_oracle.INTO_V1)
        assert r["neurons"] == ways[:2] and r["plans"] == 1 << 16, r["plans"]
        assert len(r["levels"]) == {1: 4, 2: 2}[len(r["neurons"])], r["levels"]
    net = network.generate(config.load("paper-n30"), 31)
    assert network.ctrl_into(net, net.v1).tolist() == []
    assert plan_oracle.main(["paper-n30", "--seeds", "31:32", "--grid", "into-v1"]) == 0
    assert "seed 31: not scanned: --grid into-v1: no excitatory edge from V_ctrl into V1" in capsys.readouterr().out


@pytest.mark.parametrize("sets, seed, neurons, levels", [
    (["task.t_s=7", "task.t_e=14"], 15, [1, 4], 2),  # 2^10 plans: some meet I1, each drive wins others
    (["task.t_s=6", "task.t_e=12", "init.amplitude=20"], 6, [2], 3),  # V1 fires at t = 0: it counts in I1
])
def test_the_grid_scan_agrees_with_every_plan_replayed_on_the_plant(sets, seed, neurons, levels, monkeypatch):
    # short runs, every plan and each continuation replayed one by one on the plant, in an order of their own
    import itertools

    monkeypatch.setattr(plan_oracle, "GRID_CHUNK", 100)  # several chunks, the last one short
    cfg = config.load("paper-n15", sets)
    r = plan_oracle.grid_scan(cfg, seed, neurons, levels=levels)
    net = network.generate(cfg, seed)
    k, lo, hi = cfg.switch_step - 2, cfg.controller.u_min, cfg.controller.u_max
    assert r["steps"] == k and r["plans"] == levels ** (k * len(neurons)) and r["levels"] == list(np.linspace(lo, hi, levels))
    col = {int(j): i for i, j in enumerate(net.ctrl)}
    tally, met, wins, anyway, best = {}, 0, dict.fromkeys(r["continuations"], 0), 0, None
    for values in itertools.product(r["levels"], repeat=k * len(neurons)):
        plan = np.full((cfg.n_steps, net.ctrl.size), lo)
        plan[:k, [col[j] for j in neurons]] = np.reshape(values, (k, len(neurons)))
        f, at_start = replayed(cfg, seed, plan)
        tally[f"{f.v1_i1}/{f.v2_i1}"] = tally.get(f"{f.v1_i1}/{f.v2_i1}", 0) + 1
        if not (f.v1_i1 > 0 and f.v1_i1 >= 2 * f.v2_i1):
            continue
        met, won = met + 1, False
        for name, driven in r["continuations"].items():
            p2 = plan.copy()
            p2[k:, [col[j] for j in driven]] = hi
            g, _ = replayed(cfg, seed, p2)
            assert (g.v1_i1, g.v2_i1) == (f.v1_i1, f.v2_i1)  # a continuation acts on I2 only
            wins[name] += g.success
            won |= g.success
            if best is None or (g.success, g.v2_i2 - 2 * g.v1_i2) > best:
                best = (g.success, g.v2_i2 - 2 * g.v1_i2)
        anyway += won
    assert r["i1_fires"] == dict(sorted(tally.items())) and r["i1_met"] == met > 0
    assert r["successes"] == wins and r["any"] == anyway and 0 < anyway <= met, (wins, anyway, met)
    assert (r["best"]["success"], r["best"]["i2_margin"]) == best
    if "init.amplitude=20" in sets:
        f0, _ = replayed(cfg, seed, np.full((0, net.ctrl.size), lo))
        assert f0.v1_i1 > 0  # the fires at t = 0, which the scan must count in I1 as the run does
    else:
        assert met < r["plans"] and anyway < met and len(set(wins.values())) > 2, wins  # tests that can fail


def test_the_grid_scan_refuses_a_run_of_more_than_one_i1_and_one_i2():
    cfg = config.load("paper-n15", ["task.t_s=5"])  # t_e = 20: I1, I2, I1, I2
    with pytest.raises(plan_oracle.ScanError, match="t_e must be twice task.t_s"):
        plan_oracle.grid_scan(cfg, 0, [0])


def test_the_grid_into_v1_goes_on_past_a_seed_whose_grid_is_too_large(capsys):
    # levels 4: paper-n15 seed 1 has one way into V1 (4^8 plans), seed 2 two (4^16: not scanned)
    assert plan_oracle.main(["paper-n15", "--seeds", "1:3", "--grid", "into-v1", "--levels", "4"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("seed 1: 65,536 plans of V_ctrl [2]") and len(out) == 2, out
    assert out[1].startswith("seed 2: not scanned: --grid V_ctrl [0, 1] at 4 levels over 8 steps"), out
