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

from .conftest import REPO, plant_run_id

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
    # a run stopped early (Ctrl-C) counts the periods it got through, not those it never ran
    assert period_success(v[:45], cfg, net.v1, net.v2) == {"n": 2, "success": 1, "rate": 0.5}
    assert period_success(v[:40], cfg, net.v1, net.v2)["n"] == 2 and period_success(v[:39], cfg, net.v1, net.v2)["n"] == 1
    one = config.load("paper-n15")
    v1 = v[: one.n_steps + 1]
    assert period_success(v1, one, net.v1, net.v2)["success"] == int(fire_counts(v1, one, net.v1, net.v2).success)


def test_plan_age_stats_from_counters():
    s = plan_age_stats({"plan_age.3": 98, "plan_age.40": 2, "unplanned": 7, "plans_installed": 5})
    assert s["n"] == 100 and s["unplanned"] == 7 and s["p50"] == 3 and s["max"] == 40 and s["p99"] > 3


def test_realtime_run_with_the_default_policy_on_the_controller_executor_plans_and_measures(tmp_path):
    out = tmp_path / "rt.mcap"
    # open_loop, a quarter of the speed and an un-niced planner: on a loaded machine
    # neither the watchdog nor a starved planner may turn this into a test of the machine
    p = subprocess.run(
        [sys.executable, "-m", "spikeloop", "run", "paper-n15", "--clock", "realtime", "--t-end", "1000",
         "--seed", "1", "--out", str(out), "--progress", "0", "--set", "faults.on_controller_lost=open_loop",
         "--set", "clock.executor=controller", "--set", "clock.speed=0.25", "--set", "controller.anytime_nice=0"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    assert "with anytime" in p.stdout + p.stderr and "planner process ready" in p.stdout + p.stderr
    assert "answer latency over" in p.stdout and "period success:" in p.stdout
    r = open_recording(out)
    end = r.end_summary()
    assert end["executor"] == "controller"
    assert end["latency_ms"]["n"] > 0 and end["latency_ms"]["p50"] > 0
    assert end["periods"]["n"] == 50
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


# -- the executor next to the plant (clock.executor = "plant") -----------------


def test_the_plants_executor_applies_plans_to_their_steps_only(spawn, port, prefix):
    """This process plays the controller: plans on time, a newer one, a late one, invalid ones, a withdrawal."""
    import json
    import time

    import zenoh

    from spikeloop.messages import SUMMARY_TAG, Currents, Keys, Plan, Potentials, decode
    from spikeloop.nodes import runtime

    k = Keys(prefix)
    cfg = config.load("paper-n15")
    init, n_steps, ctrl = cfg.init.steps, 30, np.arange(5)
    ses = zenoh.open(runtime.zenoh_config(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        inbox = runtime.Inbox()
        subs = [inbox.subscribe(ses, k.potentials, "pot"), inbox.subscribe(ses, k.applied, "applied")]  # noqa: F841
        plant = spawn.node(
            "plant", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--no-recorder", "--clock", "realtime",
            "--set", f"task.t_e={n_steps}", "--set", "clock.executor=plant", "--set", "clock.speed=0.05",
            "--wait-timeout", "60", "--progress", "0", "--set", "clock.start_on_plan=false",
        )
        run_id = plant_run_id(ses, k)
        out = runtime.Out(ses, k.plans, Plan, run=lambda: run_id)
        token = ses.liveliness().declare_token(k.alive("controller", run_id))  # noqa: F841
        applied = {}
        s0 = init
        a = np.repeat(1.0 + np.arange(10)[:, None], 5, 1)  # plan A: steps s0+5 .. s0+14, row j = 1 + j
        deadline = time.monotonic() + 120
        while plant.popen.poll() is None and time.monotonic() < deadline:
            m = inbox.get(0.2)
            if m is None:
                continue
            if m.tag == "applied":
                c = decode(m.payload, Currents)
                applied[int(c.step)] = c
                continue
            if int(decode(m.payload, Potentials).step) != s0:
                continue
            out.put(Plan(s0, s0 + 5, 10, ctrl, a.ravel(), 3.0, 1))
            out.put(Plan(s0, s0 + 10, 5, ctrl, np.full(25, 30.0), 4.0, 2))  # newer: from s0+10 on
            out.put(Plan(s0, s0 - 1, 3, ctrl, np.full(15, 7.0), 1.0, 3))  # its first step is taken: late
            out.put(Plan(s0, s0 + 2, 1, ctrl, np.array([1.0, np.nan, 1, 1, 1]), 1.0, 4))
            out.put(Plan(s0, s0 + 2, 1, ctrl, np.array([1.0, 1, 1, 1, 40.5]), 1.0, 5))
            out.put(Plan(s0, s0 + 2, 1, np.array([0, 1, 2, 3, 5]), np.ones(5), 1.0, 6))
            out.put(Plan(s0, s0 + 12, 0, ctrl, np.zeros(0), 0.0, 7))  # withdrawn from s0+12 on
        assert plant.wait(30) == 0, plant.err[-3000:]
    finally:
        ses.close()
    line = [ln for ln in plant.out.splitlines() if ln.startswith(SUMMARY_TAG)][-1]
    summary = json.loads(line.split(" ", 1)[1])
    for s in range(init, init + n_steps):
        amp = applied[s].amplitude
        if s0 + 5 <= s < s0 + 10:
            np.testing.assert_array_equal(amp, 1.0 + (s - s0 - 5))  # plan A, each row on its own step
        elif s0 + 10 <= s < s0 + 12:
            np.testing.assert_array_equal(amp, 30.0)  # plan B took over at its first step
        else:
            np.testing.assert_array_equal(amp, 0.0)  # no plan, the late one not shifted, withdrawn: zero
    c = summary["counters"]
    assert c["accepted"] == 7 and c["missing"] == n_steps - 7 and c["zeroed"] == n_steps - 7 and c["held"] == 0
    assert c["late"] == 1 and c["plans_installed"] == 2 and c["plans_withdrawn"] == 1
    for reason in ("non_finite", "out_of_bounds", "neuron_not_ctrl"):
        assert c[f"rejected.plan_{reason}"] == 1, (reason, c)
    assert summary["executor"] == "plant" and summary["latency_ms"] == {"n": 0}
    lead = summary["plan_lead_steps"]
    assert lead["n"] == 7 and lead["p50"] == 5 and lead["max"] == 10
    assert summary["plan_age_steps"]["max"] == 11 and summary["step_busy_ms"]["n"] == n_steps


def test_realtime_run_with_the_plant_executor_covers_or_counts_every_step(tmp_path):
    from spikeloop.messages import Plan

    out = tmp_path / "pe.mcap"
    # no clock.executor: the plain real-time run of the default policy is the plant executor's
    p = subprocess.run(
        [sys.executable, "-m", "spikeloop", "run", "paper-n15", "--clock", "realtime", "--t-end", "3000",
         "--seed", "1", "--out", str(out), "--progress", "0", "--set", "faults.on_controller_lost=open_loop"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    # "plan lead [steps] over N applied steps", or, where this machine was too loaded for a plan to land
    # in 3 s, "plan lead [steps]: no step applied from a plan"
    assert "plan lead [steps]" in p.stdout and "period success:" in p.stdout
    r = open_recording(out)
    end = r.end_summary()
    assert end["executor"] == "plant"
    c = end["counters"]
    assert c["accepted"] + c["missing"] == end["n_steps"] == 3000
    assert c["missing"] == c["held"] + c["zeroed"]
    assert end["plan_lead_steps"]["n"] == c["accepted"] and (c["accepted"] == 0) == (c["plans_installed"] == 0)
    assert end["plan_lead_steps"]["p50"] >= 0 and not any(k.startswith("rejected.") for k in c)
    ctl = r.counters()["controller"]
    assert ctl["plans_published"] >= c["plans_installed"]
    plans = r.decoded(r.keys().plans, Plan)  # recorded like every other key of the contract
    assert len(plans) == ctl["plans_published"] and all(p.first_step > p.made_at for _, p in plans[1:])
    # clock.start_on_plan: the plant waited at the first control step for a plan made for it
    init = r.run().config.init.steps
    assert plans[0][1].first_step == plans[0][1].made_at == init and end["start_wait_ms"] > 0
    rep = subprocess.run([sys.executable, "-m", "spikeloop", "report", str(out)], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert rep.returncode == 0 and "plan lead [steps]" in rep.stdout
    info = subprocess.run([sys.executable, "-m", "spikeloop", "info", str(out)], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert info.returncode == 0 and "plan lead [steps]" in info.stdout
