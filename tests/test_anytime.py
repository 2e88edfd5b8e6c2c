"""The anytime controller: answers from the held plan, delay compensation, plan swaps, planner failure."""

from __future__ import annotations

import dataclasses
import json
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
        # no clock: a step outlasts any plan, so the delays (and so the plans) do not depend on timing
        ctl = AnytimeController(cfg, net, 1, planner=planner, step_s=1.0)
        assert ctl.calibrate() > 0 and ctl.first_delay > 0
        ctl.first_delay = 3  # this loop has no clock: it waits for each plan below
        plant, obs = episode.initialise(cfg, net, 1)
        k, plant._k = 0, 0
        def stimulating():
            return any(np.any(e[0] != 0) for s, e in ctl.schedule.items() if s >= plant._k)

        # until a plan that stimulates is held (the planner process really
        # plans, and a search may find nothing better than zero current; no
        # clock here, so wait for each plan)
        while not stimulating():
            plant, obs, _ = loop_steps(cfg, net, 1, ctl, 1, plant, obs)
            if ctl.outstanding is not None:
                planner.conn.poll(30.0)
            assert plant._k < cfg.n_steps - 40, "no plan that stimulates"
        k = plant._k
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


# -- the executor next to the plant (clock.executor = "plant") -----------------

from spikeloop import safety  # noqa: E402
from spikeloop.executor import PlanExecutor  # noqa: E402
from spikeloop.messages import Plan as PlanMsg  # noqa: E402


def rows_marked(first, steps, nc=5, plus=0.0):
    """Rows whose entries carry their own step, so a shifted row shows."""
    return np.repeat((np.arange(first, first + steps, dtype=float) % 40 + plus)[:, None], nc, 1)


def test_the_plant_executor_applies_a_plan_only_to_the_steps_it_was_made_for():
    ex = PlanExecutor()
    assert ex.entry(3) is None
    held = ex.install(10, rows_marked(10, 5), made_at=4, awaited=6, solve_ms=2.5, plan_id=1)
    assert held.lead == 4 and held.first == 10 and held.end == 15
    for s in range(6, 20):
        got = ex.entry(s)
        if 10 <= s < 15:
            np.testing.assert_array_equal(got[1], s % 40)
            assert got[0] is held
        else:
            assert got is None  # before it nothing, after it nothing: no stale entry


def test_a_newer_plan_replaces_the_older_from_its_first_step_on():
    ex = PlanExecutor()
    ex.install(10, rows_marked(10, 20), made_at=0, awaited=1)
    ex.entry(10)
    ex.install(14, rows_marked(14, 3, plus=0.5), made_at=9, awaited=11)
    for s in range(10, 32):
        got = ex.entry(s)
        if s < 14:
            np.testing.assert_array_equal(got[1], s % 40)  # the old plan keeps the steps before
        elif s < 17:
            np.testing.assert_array_equal(got[1], s % 40 + 0.5)
        else:
            assert got is None  # the old plan's tail past the new one is gone too (the controller's swap rule)
    assert ex.plans == []


def test_a_withdrawal_means_zero_from_its_first_step_or_at_once():
    ex = PlanExecutor()
    ex.install(10, rows_marked(10, 30), made_at=0, awaited=1)
    assert ex.install(20, np.zeros((0, 5)), made_at=12, awaited=15) is None
    assert ex.entry(19) is not None and ex.entry(20) is None
    ex.install(30, rows_marked(30, 30), made_at=20, awaited=21)
    assert ex.entry(32) is not None
    ex.install(5, np.zeros((0, 5)), made_at=5, awaited=33)  # its first step is past: takes effect at once
    assert all(ex.entry(s) is None for s in range(33, 70)) and ex.withdrawn == 2


def test_the_plant_executor_allocates_nothing_per_step():
    import tracemalloc

    ex = PlanExecutor()
    for p in range(3):
        ex.install(100 * p, rows_marked(100 * p, 100), made_at=0, awaited=0)
    ex.entry(0)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for s in range(1, 300):
        ex.entry(s)
    grown = sum(d.size_diff for d in tracemalloc.take_snapshot().compare_to(before, "filename") if d.size_diff > 0)
    tracemalloc.stop()
    assert grown < 4096, grown


SPEC15 = safety.InputSpec(n=15, ctrl=np.arange(5), u_min=0.0, u_max=40.0)


def plan_msg(first=20, steps=3, made_at=10, neurons=(0, 1, 2, 3, 4), amp=None):
    neurons = np.asarray(neurons)
    amp = np.full(steps * neurons.size, 5.0) if amp is None else np.asarray(amp, dtype=float)
    return PlanMsg(made_at, first, steps, neurons, amp, 1.0, 1)


@pytest.mark.parametrize(
    "msg, reason",
    [
        (plan_msg(first=11), "past_step"),  # the plant is about to take step 12: a late plan
        (plan_msg(first=10**6), "future_step"),
        (plan_msg(made_at=13), "future_observation"),  # an observation not yet published
        (plan_msg(first=12, made_at=12, steps=safety.MAX_PLAN_STEPS + 1, neurons=()), "too_long"),
        (plan_msg(amp=np.ones(14)), "length_mismatch"),
        (plan_msg(neurons=(0, 1, 2, 3, 15)), "neuron_out_of_range"),
        (plan_msg(neurons=(0, 1, 2, 3, 5)), "neuron_not_ctrl"),
        (plan_msg(neurons=(0, 1, 2, 3, 3)), "neuron_repeated"),
        (plan_msg(amp=[1.0] * 14 + [np.nan]), "non_finite"),
        (plan_msg(amp=[1.0] * 14 + [40.5]), "out_of_bounds"),
        (plan_msg(amp=[1.0] * 14 + [-1e-9]), "out_of_bounds"),
    ],
)
def test_every_plan_rejection_reason(msg, reason):
    assert safety.validate_plan(msg, SPEC15, awaited=12, last_step=1000) == reason
    assert reason in safety.PLAN_REASONS


def test_a_valid_plan_maps_onto_ctrl_order_and_a_withdrawal_is_valid_late():
    out = safety.validate_plan(plan_msg(steps=2, neurons=(4, 0), amp=[1, 2, 3, 4]), SPEC15, 12, 1000)
    np.testing.assert_array_equal(out, [[2, 0, 0, 0, 1], [4, 0, 0, 0, 3]])
    assert safety.validate_plan(plan_msg(first=3, made_at=3, steps=0, neurons=()), SPEC15, 12, 1000).shape == (0, 5)
    assert all(r.isidentifier() for r in safety.PLAN_REASONS)


def test_config_executor_is_validated_and_resolved_by_policy():
    # auto (the default): the plant executes for the policies that plan ahead, the controller answers for the rest
    cfg = config.load("paper-n15", ["clock.mode=realtime"])
    assert cfg.clock.executor == "auto" and config.executor_of(cfg) == "plant" and config.plant_executes(cfg)
    for reactive in ("random", "constant", "none", "search", "paper"):
        assert config.executor_of(cfg, reactive) == "controller" and not config.plant_executes(cfg, reactive)
        named = config.load("paper-n15", ["clock.mode=realtime", f"controller.name={reactive}"])
        assert not config.plant_executes(named), reactive
    # an explicit executor holds whatever the policy
    explicit = config.load("paper-n15", ["clock.mode=realtime", "clock.executor=plant"])
    assert config.plant_executes(explicit, "random")
    assert config.from_json(json.dumps(cfg.to_dict())).clock.executor == "auto"
    assert not config.plant_executes(config.load("paper-n15", ["clock.mode=realtime", "clock.executor=controller"]))
    assert config.plant_executes(config.load("paper-n15", ["clock.mode=realtime", "clock.executor=plant",
                                                           "controller.name=random"]))
    assert not config.plant_executes(config.load("paper-n15", ["clock.executor=plant"]))  # lock-step waits anyway
    with pytest.raises(config.ConfigError, match="clock.executor must be one of"):
        config.load("paper-n15", ["clock.executor=both"])


def plant_side(ctl, cfg, plans, awaited):
    """What the plant's executor does with the plans the controller publishes (arriving at `awaited`)."""
    ex = plant_side.ex
    for p in plans:
        ex.install(p.s0, np.clip(p.currents, cfg.controller.u_min, cfg.controller.u_max), p.k_obs, awaited)


def test_published_plans_are_what_the_controller_holds_as_committed():
    """observe_ahead's schedule is what the plant's executor applies, step by step, under the same swap rule."""
    cfg, net = setup(event_tolerance=1e300)
    sp = ScriptedPlanner()
    ctl = AnytimeController(cfg, net, 1, planner=sp, step_s=1e-3)
    ctl.transit, ctl.first_delay = anytime.PLAN_TRANSIT, 6
    ex = plant_side.ex = PlanExecutor()
    v, u = np.full(net.n, -65.0), np.full(net.n, -13.0)
    published, covered = [], 0
    for k in range(0, 120):
        if sp.requests and not sp.out and ctl.outstanding is not None and k > sp.requests[-1].k_obs + 1:
            req = sp.requests[-1]  # the planner takes two steps
            sp.out.append(marked_plan(req, hz=min(req.horizon, 30)))
        plans = ctl.observe_ahead(k, v, u)
        published += plans
        plant_side(ctl, cfg, plans, k + 1)  # they reach the plant one step later
        e, got = ctl.schedule.get(k), ex.entry(k)
        assert (e is None) == (got is None), k
        if e is not None:
            covered += 1
            np.testing.assert_array_equal(e[0], got[1])
            np.testing.assert_array_equal(got[1], k % 40)  # and never a shifted entry
    assert covered >= 80 and len(published) >= 3 and all(p.s0 > p.k_obs + anytime.PLAN_TRANSIT for p in published)
    assert ctl.delay() >= anytime.DELAY_MARGIN + anytime.PLAN_TRANSIT


def test_with_start_on_plan_the_first_plan_is_for_the_step_the_plant_waits_at():
    """clock.start_on_plan: the plant holds the first control step until a plan for it is in."""
    cfg, net = setup(event_tolerance=1e300)
    sp = ScriptedPlanner()
    ctl = AnytimeController(cfg, net, 1, planner=sp, step_s=1e-3)
    ctl.transit, ctl.first_delay, ctl.start_on_plan = anytime.PLAN_TRANSIT, 300, True
    v, u = np.full(net.n, -65.0), np.full(net.n, -13.0)
    assert ctl.observe_ahead(0, v, u) == [] and sp.requests[-1].s0 == 0  # no delay: the plant waits
    sp.out.append(marked_plan(sp.requests[-1]))
    (plan,) = ctl.collect()  # polled while no potentials come: not late although its first step is 0
    assert plan.s0 == 0 and ctl.schedule[0][1] == 0
    ex = PlanExecutor()
    ex.install(plan.s0, plan.currents, plan.k_obs, 0)
    assert ex.entry(0) is not None
    for k in range(1, 40):
        ctl.observe_ahead(k, v, u)
    assert all(r.s0 > r.k_obs + anytime.PLAN_TRANSIT for r in sp.requests[1:])  # then the usual lead


class CrashingPlanner(ScriptedPlanner):
    """Hands back the scripted plans, then dies."""

    def __init__(self):
        super().__init__()
        self.dead = False

    def poll(self):
        if self.dead:
            raise anytime.PlannerFailed("the planner process exited (status -9)")
        return super().poll()


class FakeNode:
    """Just enough of runtime.Node for the controller's loops: what they publish is kept."""

    def __init__(self):
        from spikeloop.messages import Keys

        self.keys, self.sent, self.counts, self.lines = Keys("t"), [], {}, []
        self.step, self.time_ms = 0, 0.0

    def publisher(self, key, cls, express=False):
        node = self

        class Out:
            def put(self, msg):
                node.sent.append((key, msg))

        return Out()

    def count(self, name, notify=True):
        self.counts[name] = self.counts.get(name, 0) + 1

    def log(self, line):
        self.lines.append(line)


def test_a_planner_crash_withdraws_the_plants_plan_so_it_applies_zero_not_stale_stimulation():
    from spikeloop.nodes.controller import PlanLoop

    cfg, net = setup(event_tolerance=1e300)
    cfg = cfg.replace(clock=dataclasses.replace(cfg.clock, mode="realtime", executor="plant"))
    sp = CrashingPlanner()
    ctl = AnytimeController(cfg, net, 1, planner=sp, step_s=1e-3)
    ctl.transit, ctl.first_delay = anytime.PLAN_TRANSIT, 6
    node = FakeNode()
    loop = PlanLoop(node, cfg, net, ctl)
    init = cfg.init.steps
    ex, spec = PlanExecutor(), safety.InputSpec.of(cfg, net)
    v, u = np.full(net.n, -65.0), np.full(net.n, -13.0)
    applied = {}
    for k in range(60):
        s = init + k
        if k == 1:
            req = sp.requests[-1]
            p = marked_plan(req, hz=req.horizon)
            p.currents = p.currents * 0 + 8.0  # a plan that stimulates
            sp.out.append(p)
        if k == 20:
            sp.dead = True
        loop.answer(s, v, u)
        for key, msg in node.sent:  # the bus: each plan reaches the plant before it takes step s + 1
            if key == node.keys.events:
                assert msg.kind == "planner_failed" and "exited" in msg.detail
                continue
            assert key == node.keys.plans
            rows = safety.validate_plan(msg, spec, s + 1, init + cfg.n_steps - 1)
            assert not isinstance(rows, str), rows
            ex.install(int(msg.first_step), rows, int(msg.made_at), s + 1)
        node.sent.clear()
        got = ex.entry(s + 1)
        applied[k + 1] = np.zeros(net.ctrl.size) if got is None else got[1]
    assert any(applied[k].any() for k in range(10, 21)), "the plan stimulated before the crash"
    assert ctl.failed is not None and loop.planner_failed and node.counts["plans_withdrawn"] == 1
    for k in range(22, 61):
        np.testing.assert_array_equal(applied[k], 0.0)  # withdrawn at once: zero, not the stale plan
    assert any("planner failed" in line for line in node.lines)


def test_the_budget_is_the_real_time_of_the_steps_a_plan_commits():
    cfg, net = setup(anytime_budget=0.5, anytime_rounds=8)
    ctl = AnytimeController(cfg, net, 1, planner=ScriptedPlanner(), step_s=1e-3)
    assert ctl.budget_for(60) == pytest.approx(0.030)  # 0.5 x 60 steps of 1 ms
    off, _ = setup(anytime_budget=0.0)
    ctl = AnytimeController(off, net, 1, planner=ScriptedPlanner(), step_s=1e-3)
    assert ctl.budget_for(60) == 0.0  # 0: the budget is off


def rest_request(cfg, net, s0, horizon, commit, budget_s=0.0, rounds=8):
    from spikeloop import izhikevich as izh

    p = izh.params_from(cfg)
    nc = net.ctrl.size
    return anytime.Request(1, 0, np.full(net.n, p.c), np.full(net.n, p.b * p.c), np.zeros((s0, nc)), np.zeros(4), s0,
                           horizon, [], 128, rounds, commit, budget_s)


def test_a_plan_of_several_periods_is_searched_period_by_period_within_its_budget():
    cfg, net = setup(anytime_rounds=8)
    per = 2 * cfg.switch_step
    # three committed periods and a lookahead period
    whole = PlanSearch(cfg, net, 1).solve(rest_request(cfg, net, per, 4 * per, 3 * per))
    # the first period's inputs are those of a plan made for that period alone (same search, same draws)
    alone = PlanSearch(cfg, net, 1).solve(rest_request(cfg, net, per, 2 * per, per))
    np.testing.assert_array_equal(whole.currents[:per], alone.currents[:per])
    assert whole.currents.shape == (4 * per, net.ctrl.size) and not whole.cut
    # the prediction is the model's trajectory through the whole plan
    search = PlanSearch(cfg, net, 1)
    pv, pu = search.start_state(rest_request(cfg, net, per, 4 * per, 3 * per))
    tv, tu = search.model.trajectory(pv[-1], pu[-1], whole.currents)
    np.testing.assert_array_equal(whole.pred_v, np.concatenate([pv, tv]))
    np.testing.assert_array_equal(whole.pred_u, np.concatenate([pu, tu]))
    # a time budget stops the rounds: the periods share it, and a cut plan says so
    slow = PlanSearch(cfg, net, 1)
    slow.round_step_s = 1.0  # as measured on a machine where a round takes 40 s: none fits
    cut = slow.solve(rest_request(cfg, net, per, 4 * per, 3 * per, budget_s=0.05))
    assert cut.rounds == 0 and cut.solve_s < 5.0 and cut.cut == (not cut.meets)
    fast = PlanSearch(cfg, net, 1)
    roomy = fast.solve(rest_request(cfg, net, per, 4 * per, 3 * per, budget_s=60.0))
    assert roomy.rounds > 0 and fast.round_step_s > 0 and not roomy.cut


def test_the_executors_prediction_stands_in_for_the_start_rollout():
    cfg, net = setup(anytime_rounds=2)
    per = 2 * cfg.switch_step
    rng = np.random.default_rng(5)
    req = rest_request(cfg, net, per + 3, 2 * per, per - 3)
    req.committed = np.where(rng.random(req.committed.shape) < 0.3, cfg.controller.u_max, 0.0)
    pv, pu = PlanSearch(cfg, net, 1).start_state(req)
    given = dataclasses.replace(req, ahead=(pv, pu))
    a, b = PlanSearch(cfg, net, 1).solve(req), PlanSearch(cfg, net, 1).solve(given)
    np.testing.assert_array_equal(a.currents, b.currents)
    np.testing.assert_array_equal(a.pred_v, b.pred_v)


def test_anytime_budget_must_not_be_negative():
    with pytest.raises(config.ConfigError, match="anytime_budget"):
        config.load("paper-n15", ["controller.anytime_budget=-1"])


def test_one_starved_plan_does_not_push_the_next_plans_seconds_ahead():
    cfg, net = setup()
    ctl = AnytimeController(cfg, net, 1, planner=ThreadPlanner(PlanSearch(cfg, net, 1)), step_s=1e-3)
    ctl.installed = 1
    ctl.plan_times.extend([0.05, 0.06, 0.04, 2.0])  # one plan of 2 s, as a busy machine gives the niced planner
    assert ctl.delay() == int(np.ceil(1.5 * 0.06 / 1e-3)) + 2
    ctl.plan_times.append(1.8)  # a second one is no outlier: the delay follows it
    assert ctl.delay() == int(np.ceil(1.5 * 2.0 / 1e-3)) + 2
    ctl.plan_times.clear()
    ctl.plan_times.extend([0.05, 0.06, 0.04, 0.15])  # ordinary spread: the worst is kept
    assert ctl.delay() == int(np.ceil(1.5 * 0.15 / 1e-3)) + 2
    ctl.plan_times.clear()
    ctl.plan_times.extend([0.05, 2.0])  # too few to tell an outlier
    assert ctl.delay() == int(np.ceil(1.5 * 2.0 / 1e-3)) + 2


def test_the_planner_process_ignores_ctrl_c_its_node_stops_it():
    # Ctrl-C reaches the whole process group: the planner must not die of it (its node decides)
    cfg, net = setup()
    planner = anytime.ProcessPlanner(cfg, net, 1, nice=0)
    try:
        os.kill(planner.proc.pid, signal.SIGINT)
        planner.proc.join(1.0)
        assert planner.proc.is_alive()
        req = anytime.Request(1, 0, np.full(net.n, -65.0), np.full(net.n, -13.0), np.empty((0, net.ctrl.size)),
                              np.zeros(4), 0, 5, [], 8, 1)
        planner.submit(req)
        for _ in range(600):
            if planner.poll():
                break
            planner.conn.poll(0.1)
        else:
            raise AssertionError("no plan from the planner after SIGINT")
    finally:
        planner.close()
    assert not planner.proc.is_alive()
