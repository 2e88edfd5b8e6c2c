"""Period success, and the real-time closed loop with the default policy end to end."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from spikeloop import config
from spikeloop.anytime import plan_age_stats
from spikeloop.network import generate
from spikeloop.tools.recording import open_recording
from spikeloop.objective import fire_counts, period_success

from .conftest import REPO

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions


def test_period_success_counts_each_period_by_table_one():
    cfg = config.load("paper-n15", ["task.t_e=60"])  # three periods of 20 steps
    net = generate(cfg, 0)
    v = np.full((cfg.n_steps + 1, net.n), -65.0)
    fire = lambda k, mod: v.__setitem__((k, mod[0]), 30.0)  # noqa: E731
    # period 0: V1 in I1, V2 in I2 -> success
    fire(3, net.v1)
    fire(15, net.v2)
    # period 1: V1 in I1 but V1 as often as V2 in I2 -> failure
    fire(22, net.v1)
    fire(35, net.v2)
    fire(36, net.v1)
    # period 2: its I2 is closed by v[n_steps] -> success only through that last potential
    fire(45, net.v1)
    fire(60, net.v2)
    assert period_success(v, cfg, net.v1, net.v2) == {"n": 3, "success": 2, "rate": 2 / 3}
    one = config.load("paper-n15")
    v1 = v[: one.n_steps + 1]
    assert period_success(v1, one, net.v1, net.v2)["success"] == int(fire_counts(v1, one, net.v1, net.v2).success)


def test_plan_age_stats_from_counters():
    s = plan_age_stats({"plan_age.3": 98, "plan_age.40": 2, "unplanned": 7, "plans_installed": 5})
    assert s["n"] == 100 and s["unplanned"] == 7 and s["p50"] == 3 and s["max"] == 40 and s["p99"] > 3


def test_realtime_run_with_the_default_policy_plans_and_measures(tmp_path):
    out = tmp_path / "rt.mcap"
    # open_loop: on a loaded machine the watchdog must not turn this into a test of the machine
    p = subprocess.run(
        [sys.executable, "-m", "spikeloop", "run", "paper-n15", "--clock", "realtime", "--t-end", "3000",
         "--seed", "1", "--out", str(out), "--progress", "0", "--set", "faults.on_controller_lost=open_loop"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    assert "with anytime" in p.stdout + p.stderr and "planner process ready" in p.stdout + p.stderr
    assert "answer latency over" in p.stdout and "period success:" in p.stdout
    r = open_recording(out)
    end = r.end_summary()
    assert end["latency_ms"]["n"] > 0 and end["latency_ms"]["p50"] > 0
    assert end["periods"]["n"] == 150
    ctl = r.counters()["controller"]
    assert ctl.get("plans_installed", 0) >= 1
    age = plan_age_stats(ctl)
    assert age["n"] > 0 and age["p50"] >= 1  # real time: every plan is made ahead of the steps it answers
    rep = subprocess.run([sys.executable, "-m", "spikeloop", "report", str(out)], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert rep.returncode == 0 and "plan age [steps]" in rep.stdout and "period success:" in rep.stdout
    info = subprocess.run([sys.executable, "-m", "spikeloop", "info", str(out)], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert info.returncode == 0 and "answer latency [ms]" in info.stdout and "plan_age.1" not in info.stdout


def test_lockstep_anytime_over_the_bus_is_the_in_process_run(tmp_path):
    from spikeloop import episode

    out = tmp_path / "ls.mcap"
    p = subprocess.run(
        [sys.executable, "-m", "spikeloop", "run", "paper-n15", "--controller", "anytime", "--t-end", "100",
         "--seed", "1", "--out", str(out), "--progress", "0"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    r = open_recording(out)
    meta = r.run()
    traj = r.trajectory(meta)
    ep = episode.run(config.load("paper-n15", ["task.t_e=100", "controller.name=anytime"]), 1, "anytime")
    np.testing.assert_array_equal(traj.applied, ep.i_ctrl)
    np.testing.assert_array_equal(traj.v, ep.v)
    assert r.fires(meta, traj) == ep.fires and ep.i_ctrl.any()
