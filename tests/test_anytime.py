"""The anytime controller: answers from the held plan, delay compensation, plan swaps, planner failure."""

from __future__ import annotations

import dataclasses
import os
import queue
import signal
import threading

import numpy as np
import pytest

from spikeloop import anytime, config, episode
from spikeloop.anytime import AnytimeController, Plan, PlanSearch, ProcessPlanner
from spikeloop.network import generate


def setup(preset="paper-n15", t_e=200.0, seed=1, **ctl):
    cfg = config.load(preset, [f"task.t_e={t_e}"])
    if ctl:
        cfg = cfg.replace(controller=dataclasses.replace(cfg.controller, **ctl))
    return cfg, generate(cfg, seed)


class ThreadPlanner:
    """A planner that runs the real search in a thread, each plan only once `gate` lets it go."""

    sync = False

    def __init__(self, search: PlanSearch):
        self.search, self.gate = search, threading.Semaphore(0)
        self.requests, self.done = [], queue.SimpleQueue()
        self.threads = []

    def submit(self, req):
        self.requests.append(req)
        t = threading.Thread(target=self._run, args=(req,), daemon=True)
        t.start()
        self.threads.append(t)

    def _run(self, req):
        self.gate.acquire()
        self.done.put(self.search.solve(req))

    def poll(self):
        out = []
        while not self.done.empty():
            out.append(self.done.get())
        return out

    def release(self, timeout=60.0):
        """Let the oldest waiting plan through and wait until it is delivered."""
        self.gate.release()
        assert self.threads[-1].join(timeout) is None and not self.threads[-1].is_alive()

    def close(self):
        for _ in self.threads:
            self.gate.release()


def loop_steps(cfg, net, seed, ctl, n, plant=None, obs=None, on_step=None):
    """The closed loop of episode.run, n control steps, through answer/after (what the node calls)."""
    if plant is None:
        plant, obs = episode.initialise(cfg, net, seed)
    k0 = cfg.init.steps
    start = getattr(plant, "_k", 0)
    out = []
    for k in range(start, start + n):
        v = plant.state.v.copy()
        u = obs.observe(k0 + k, v)
        cur = ctl.answer(k, v, u)
        ctl.after(k)
        out.append(cur)
        if on_step is not None:
            on_step(k, cur)
        plant.apply_control(np.clip(cur, cfg.controller.u_min, cfg.controller.u_max))
    plant._k = start + n
    return plant, obs, out


def test_executor_answers_from_its_plan_while_the_planner_is_slow():
    cfg, net = setup()
    slow = ThreadPlanner(PlanSearch(cfg, net, 1))
    ctl = AnytimeController(cfg, net, 1, planner=slow, step_s=1e-3)
    ctl.first_delay = 5
    plant, obs, _ = loop_steps(cfg, net, 1, ctl, 1)  # asks for the first plan, held back by the gate
    slow.release()
    answers, held = {}, {}

    def on_step(k, cur):
        if not held and ctl.installed:
            held.update(ctl.schedule)
        answers[k] = cur

    # In a thread: an executor that waited for its planner would never return,
    # since the planner now sits on its next plan until the end of the test.
    t = threading.Thread(target=loop_steps, args=(cfg, net, 1, ctl, 35, plant, obs, on_step), daemon=True)
    t.start()
    t.join(60.0)
    assert not t.is_alive(), "the executor waited for its planner"
    pending = len(slow.requests)
    assert pending == 2 and ctl.installed == 1
    covered = [k for k in answers if k in held]
    assert len(covered) >= 10
    for k in covered:
        np.testing.assert_array_equal(answers[k], held[k][0])
        assert ctl.counts.get(f"plan_age.{k - held[k][1]}", 0) >= 1
    for k in set(answers) - set(held):
        np.testing.assert_array_equal(answers[k], 0.0)  # past the plan: nothing, not a stale entry
    slow.close()


class FirstPlanStimulates(ThreadPlanner):
    """The real search, except that the first plan is a steady 8 pA into V_ctrl (so inputs are committed)."""

    def _run(self, req):
        self.gate.acquire()
        if req.rid == 1:
            pv, pu = self.search.start_state(req)
            v0, u0 = (pv[-1], pu[-1]) if pv.shape[0] else (req.v, req.u)
            cur = np.full((req.horizon, req.committed.shape[1]), 8.0)
            tv, tu = self.search.model.trajectory(v0, u0, cur)
            self.done.put(Plan(req.rid, req.k_obs, req.s0, cur, np.concatenate([pv, tv]), np.concatenate([pu, tu]),
                               False, 0, 0.0))
        else:
            self.done.put(self.search.solve(req))


def test_delay_compensated_start_state_is_the_plants_state_at_s0():
    cfg, net = setup("paper-n30", seed=2)
    slow = FirstPlanStimulates(PlanSearch(cfg, net, 2))
    ctl = AnytimeController(cfg, net, 2, planner=slow, step_s=1e-3)
    ctl.first_delay = 4
    states, answers = {}, {}
    plant, obs = episode.initialise(cfg, net, 2)
    plant._k = 0

    def on_step(k, cur):
        states[k] = (plant.state.v.copy(), plant.state.u.copy())  # the state the answer for k meets
        answers[k] = cur

    plant, obs, _ = loop_steps(cfg, net, 2, ctl, 1, plant, obs, on_step)
    slow.release()
    plant, obs, _ = loop_steps(cfg, net, 2, ctl, 2, plant, obs, on_step)
    assert ctl.installed == 1 and len(slow.requests) == 2
    req = slow.requests[-1]  # made from an observation well before its first step, and held back
    assert req.s0 - req.k_obs >= 3 and req.committed.any()
    plant, obs, _ = loop_steps(cfg, net, 2, ctl, req.s0 + 1 - plant._k, plant, obs, on_step)
    pv, pu = slow.search.start_state(req)
    assert pv.shape[0] == req.s0 - req.k_obs
    for j, k in enumerate(range(req.k_obs + 1, req.s0 + 1)):
        np.testing.assert_array_equal(answers[k - 1], req.committed[j])  # what it assumed was applied
        np.testing.assert_allclose(pv[j], states[k][0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(pu[j], states[k][1], rtol=0, atol=1e-9)
        assert ((pv[j] >= 30) == (states[k][0] >= 30)).all()
    assert (pv >= 30).any(), "the stimulated network fires on the way to s0"
    slow.close()


class ScriptedPlanner:
    """Hands back whatever plans the test gives it, when the test says."""

    sync = False

    def __init__(self):
        self.requests, self.out = [], []

    def submit(self, req):
        self.requests.append(req)

    def poll(self):
        out, self.out = self.out, []
        return out

    def close(self):
        pass


def marked_plan(req, s0=None, hz=None):
    """A plan whose entry for step s carries s itself, so any shift shows."""
    s0 = req.s0 if s0 is None else s0
    hz = req.horizon if hz is None else hz
    n = req.v.size
    cur = np.repeat((np.arange(s0, s0 + hz, dtype=float) % 40)[:, None], req.committed.shape[1] or 1, 1)
    rows = s0 + hz - req.k_obs
    return Plan(req.rid, req.k_obs, s0, cur, np.zeros((rows, n)), np.zeros((rows, n)), True, 0, 0.0)


def test_a_plan_swap_only_ever_applies_a_plan_to_its_own_steps():
    # the state checks are not what this test is about: every observation passes them
    cfg, net = setup(event_tolerance=1e300)
    sp = ScriptedPlanner()
    ctl = AnytimeController(cfg, net, 1, planner=sp, step_s=1e-3)
    ctl.first_delay = 6
    v, u = np.full(net.n, -65.0), np.full(net.n, -13.0)
    applied = {}

    def step(k):
        applied[k] = ctl.answer(k, v, u)
        ctl.after(k)

    step(0)
    req = sp.requests[-1]
    assert req.s0 == 6
    sp.out.append(marked_plan(req))
    for k in range(1, 12):
        step(k)
    for k in range(1, 6):
        np.testing.assert_array_equal(applied[k], 0.0)  # no plan was made for them
    for k in range(6, 12):
        np.testing.assert_array_equal(applied[k], k % 40)
    # the next plan arrives only after its first step was answered: it is dropped, not shifted
    late = sp.requests[-1]
    while True:
        step(max(applied) + 1)
        if max(applied) >= late.s0:
            break
    sp.out.append(marked_plan(late))
    k = max(applied) + 1
    before = ctl.counts.get("plans_late", 0)
    step(k)
    assert ctl.counts["plans_late"] == before + 1
    assert ctl.end <= late.s0
    for s in range(late.s0, k + 1):
        assert s not in ctl.schedule or ctl.schedule[s][1] != late.k_obs
    # a plan that arrives in time takes over exactly at its s0; the steps before keep the old plan
    nxt = sp.requests[-1]
    assert nxt.rid > late.rid and nxt.s0 > k
    old = {s: e[0].copy() for s, e in ctl.schedule.items()}
    p = marked_plan(nxt)
    p.currents = p.currents + 0.5  # tell the two plans apart
    sp.out.append(p)
    for s in range(k + 1, nxt.s0 + nxt.horizon):
        step(s)
        if s < nxt.s0:
            np.testing.assert_array_equal(applied[s], old.get(s, 0.0))
        else:
            np.testing.assert_array_equal(applied[s], s % 40 + 0.5)


@pytest.mark.slow  # starts a process
def test_a_planner_crash_means_zero_current_and_is_reported():
    cfg, net = setup()
    planner = ProcessPlanner(cfg, net, 1)
    try:
        ctl = AnytimeController(cfg, net, 1, planner=planner, step_s=1e-3)
        assert ctl.calibrate() > 0 and ctl.first_delay > 0
        ctl.first_delay = 3  # this loop has no clock: it waits for each plan below
        plant, obs = episode.initialise(cfg, net, 1)
        k, plant._k = 0, 0
        # until a plan is held (the planner process really plans; no clock here, so wait for it)
        while ctl.installed == 0:
            plant, obs, _ = loop_steps(cfg, net, 1, ctl, 1, plant, obs)
            if ctl.outstanding is not None:
                planner.conn.poll(30.0)
            assert plant._k < cfg.n_steps - 40
        k = plant._k
        assert any(np.any(e[0] != 0) for s, e in ctl.schedule.items() if s >= k), "a plan that stimulates"
        os.kill(planner.proc.pid, signal.SIGKILL)
        planner.proc.join(30.0)
        plant, obs, out = loop_steps(cfg, net, 1, ctl, 20, plant, obs)
        assert ctl.failed is not None and "exited" in ctl.failed
        assert ctl.counts["planner_failed"] == 1
        for cur in out:
            np.testing.assert_array_equal(cur, 0.0)
    finally:
        planner.close()


def test_lockstep_anytime_is_deterministic_and_plans_every_period():
    cfg, net = setup(t_e=100.0)
    a = episode.run(cfg, 1, "anytime")
    b = episode.run(cfg, 1, "anytime")
    np.testing.assert_array_equal(a.i_ctrl, b.i_ctrl)
    np.testing.assert_array_equal(a.v, b.v)
    assert a.i_ctrl.any()


@pytest.mark.slow  # starts a process
def test_planner_error_in_the_worker_is_reported(monkeypatch):
    cfg, net = setup()
    planner = ProcessPlanner(cfg, net, 1)
    try:
        bad = anytime.Request(1, 0, np.zeros(3), np.zeros(3), np.empty((0, net.ctrl.size)), np.zeros(4), 0, 5, [], 8, 1)
        planner.submit(bad)  # v of the wrong size: the search raises in the worker
        with pytest.raises(anytime.PlannerFailed, match="raised"):
            for _ in range(600):
                if planner.poll():
                    break
                planner.conn.poll(0.1)
    finally:
        planner.close()
