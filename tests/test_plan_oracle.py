"""The offline plan search that tells whether a network is winnable at all (benchmarks/plan_oracle.py)."""

from __future__ import annotations

import numpy as np

from spikeloop import config, episode, network
from spikeloop.benchmarks import plan_oracle
from spikeloop.objective import fire_counts

ACTIVE = config.load("paper-n15", ["init.amplitude=20"])


def replayed(cfg, seed, plan):
    """The plant's fires under `plan`, applied open loop to V_ctrl from t = 0."""
    net = network.generate(cfg, seed)
    plant, _ = episode.initialise(cfg, net, seed)
    vs = [plant.state.v.copy()]
    for row in plan:
        cur = np.zeros(net.n)
        cur[net.ctrl] = row
        plant.advance(cur)
        vs.append(plant.state.v.copy())
    return fire_counts(np.array(vs), cfg, net.v1, net.v2)


def test_a_win_is_a_plan_the_plant_confirms():
    r = plan_oracle.search(ACTIVE, 1, generations=50)
    assert r["success"] and r["generations"] < 50, r
    f = replayed(ACTIVE, 1, r["plan"])
    assert f.success and f.as_dict() == r["fires"], (f, r["fires"])
    assert not episode.run(ACTIVE, 1, "none").success  # without the plan it fails


def test_a_loss_stops_at_the_generations_asked():
    r = plan_oracle.search(ACTIVE, 9, generations=3)
    assert not r["success"] and r["generations"] == 3 and r["reachable"], r
    assert replayed(ACTIVE, 9, r["plan"]).as_dict() == r["fires"]
