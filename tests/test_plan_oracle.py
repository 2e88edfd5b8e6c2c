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
