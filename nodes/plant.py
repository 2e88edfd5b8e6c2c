"""`spikeloop plant`: the simulated network as a Zenoh node.

It publishes the potentials before every step, takes the controller's currents
for that step (after spikeloop.safety has judged them), publishes what it
actually applied, and ends with the fire counts of the run.  The order of
operations is that of spikeloop.episode.run, so a lock-step run over Zenoh is
the in-process run, bit for bit.

The last line the plant prints on stdout is ``SPIKELOOP_SUMMARY <json>``, the
same JSON as the detail of its final "end" Event.
"""

from __future__ import annotations

import argparse
import json
from array import array
import sys
import time

import numpy as np
import zenoh

from spikeloop.messages import SUMMARY_TAG, Currents, DecodeError, Event, EventKind, NodeName, Plan, Potentials, RunInfo, decode, encode
from spikeloop.messages import new_run_id, zenoh_encoding
from spikeloop import __version__
from spikeloop import config as cfgmod
from spikeloop import safety
from spikeloop.executor import PlanExecutor
from spikeloop.network import generate, public
from spikeloop.objective import FireCounter, PeriodCounter
from spikeloop.plant import Plant

from . import options, runinfo, runtime

NODE = NodeName.PLANT
# Realtime clock counters exist from the start, so a recording shows "0 late" rather than nothing.
REALTIME_COUNTERS = ("late", "missing", "held", "zeroed", "overrun", "accepted")


class Failure(Exception):
    """The run cannot go on; the message is the one-line reason."""


class Stopped(Exception):
    """SIGINT / SIGTERM."""


def solve_stats(ms) -> dict[str, float | int]:
    if not len(ms):
        return {"n": 0}
    a = np.asarray(ms)
    return {
        "n": int(a.size), "mean": float(a.mean()), "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)), "max": float(a.max()), "min": float(a.min()),
    }


def is_plant(payload: bytes, encoding: str) -> bool:
    try:
        info = decode(payload, RunInfo, encoding=encoding)
    except DecodeError:
        return False
    return runinfo.runinfo_problem(info, regenerate=False) is None


def latency_stats(ms) -> dict[str, float | int]:
    if not len(ms):
        return {"n": 0}
    a = np.asarray(ms)
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"n": int(a.size), "p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(a.max())}


# How long a lost peer waits for this node's own stop signal before it counts as a fault.
STOP_GRACE_S = 0.3


def run_info(cfg, net, seed: int) -> RunInfo:
    """What the plant tells the bus it runs, under a run id of its own; a private plant (plant.private)
    withholds its network, its neurons' parameters and its seed (see spikeloop.config.PRIVATE_FIELDS)."""
    if not cfg.plant.private:
        shown, cfg_json = net, cfg.to_json()
    else:
        shown, cfg_json, seed = public(net), cfgmod.public_json(cfg), 0
    fingerprint = shown.fingerprint()
    return RunInfo(cfg_json, json.dumps(shown.to_dict(), sort_keys=True), fingerprint, seed, __version__,
                   new_run_id(fingerprint))


class PlantNode:
    """The plant's side of the loop, on a node of the runtime (its counters go out at every change)."""

    def __init__(self, node: runtime.Node, cfg, net):
        self.node, self.cfg, self.net, self.args = node, cfg, net, node.args
        self.log, self.stop, self.keys = node.log, node.stop, node.keys
        self.sim = Plant(cfg, net, seed=int(self.args.seed))
        self.spec = safety.InputSpec.of(cfg, net)
        self.dt = cfg.neuron.dt
        self.init_steps = cfg.init.steps
        self.realtime = cfg.clock.mode == "realtime"
        self.expect = ([] if self.args.open_loop else [NodeName.CONTROLLER]) + ([] if self.args.no_recorder else [NodeName.RECORDER])
        self.alive: set[str] = set()
        self.faults = cfg.faults
        self.running = False  # from the first step on, a node that goes away is a fault
        self.ctl_lost: str | None = None  # why, while the controller counts as lost
        self.ctl_lost_at = 0.0
        self.rec_lost = False
        self.resend = False  # a controller came back while the plant waits: it needs this step's potentials again
        self.current: Potentials | None = None
        self.last_input_at: float | None = None  # realtime watchdog: monotonic time of the last accepted input
        self.accepted = safety.RecentSteps()  # steps taken with currents of their own
        self.pending: dict[int, tuple[np.ndarray, float]] = {}  # step -> (currents, solve_ms)
        self.solve_ms = array("d")  # 8 bytes a step, as the answer latency below
        # Potentials published -> that step's first valid Currents received, ms
        # (late ones too: they are what a late answer costs)
        self.latency_ms = array("d")
        self.published_at: dict[int, float] = {}  # recent steps only
        self.last: tuple[int, np.ndarray, float] | None = None  # the latest accepted input (realtime hold)
        self.step = 0
        self.runinfo = run_info(cfg, net, int(self.args.seed))
        node.run_id = self.runinfo.run_id
        self.runinfo_bytes = encode(self.runinfo)
        self.executor: PlanExecutor | None = None
        self.start_wait_ms: float | None = None  # clock.start_on_plan: the wait for the first plan
        self.ctrl_u32 = self.spec.ctrl.astype(np.uint32)  # once, not per step
        self.idle_s = 0.0  # time spent waiting in the inbox (the rest of a step is work)
        self.busy_ms = array("d")  # per control step: wall time not spent waiting, ms
        if cfgmod.plant_executes(cfg):
            self.start_executor()
        else:
            node.subscribe(self.keys.currents, "currents")
        node.watch(self.keys.alive_all, "alive")
        # The answer never changes, so replying inside Zenoh's callback keeps
        # the queryable working while the loop blocks waiting for a step.
        node.serve(self.keys.runinfo, self._answer)
        self.out_pot = node.publisher(self.keys.potentials, Potentials, express=True)
        self.out_applied = node.publisher(self.keys.applied, Currents)
        self.out_event = node.publisher(self.keys.events, Event)
        self.out_info = node.publisher(self.keys.runinfo, RunInfo)
        node.declare_alive()

    def _answer(self, query: zenoh.Query) -> None:
        query.reply(self.keys.runinfo, self.runinfo_bytes, encoding=zenoh_encoding(RunInfo))

    # -- bookkeeping ---------------------------------------------------------

    @property
    def step(self) -> int:
        return self.node.step

    @step.setter
    def step(self, s: int) -> None:
        self.node.step, self.node.time_ms = s, (s - self.init_steps) * self.dt

    @property
    def time_ms(self) -> float:
        return self.node.time_ms

    def count(self, name: str, notify: bool = True) -> int:
        """Bump a counter; `notify` publishes Diagnostics for the change (not for routine counts)."""
        return self.node.count(name, notify)

    def publish_diagnostics(self) -> None:
        self.node.publish_counters(force=True)

    def event(self, kind: str, detail: str = "") -> None:
        self.out_event.put(Event(self.step, self.time_ms, NODE, kind, detail))

    def reject(self, key: str, reason: str, msg_step: int | None) -> None:
        self.node.reject(key, reason, msg_step)

    # -- faults --------------------------------------------------------------

    def controller_lost(self, why: str) -> None:
        """From now on zero current; then stop, or go on per faults.on_controller_lost."""
        if self.ctl_lost is not None:
            return
        policy = self.faults.on_controller_lost
        # Ctrl-C reaches every node of a terminal's process group at once: a
        # controller that went away because of it, a moment before this node's
        # own signal arrived, is no fault.
        if policy == "stop" and self.stop.wait(STOP_GRACE_S):
            raise Stopped
        self.ctl_lost, self.ctl_lost_at = why, time.monotonic()
        # Nothing the lost controller sent may be applied later, not even by the realtime hold.
        self.pending.clear()
        self.last = None
        if self.executor is not None:
            self.executor.clear()
        self.count("controller_lost")
        self.log(f"controller lost at step {self.step}: {why}; applying zero current (faults.on_controller_lost={policy})")
        self.event(EventKind.CONTROLLER_LOST, json.dumps({"why": why, "policy": policy}))
        if policy == "stop":
            raise Failure(f"controller lost at step {self.step}: {why} (faults.on_controller_lost=stop)")

    def controller_back(self, why: str, resend: bool = False) -> None:
        if self.ctl_lost is None:
            return
        self.ctl_lost = None
        self.resend = resend
        self.count("controller_back")
        self.log(f"controller back at step {self.step}: {why}")
        self.event(EventKind.CONTROLLER_BACK, why)

    def recorder_lost(self) -> None:
        policy = self.faults.on_recorder_lost
        if policy == "stop" and self.stop.wait(STOP_GRACE_S):
            raise Stopped  # as for the controller: the whole group was interrupted
        self.rec_lost = True
        self.count("recorder_lost")
        self.log(f"recorder lost at step {self.step} (faults.on_recorder_lost={policy})")
        self.event(EventKind.RECORDER_LOST, json.dumps({"policy": policy}))
        if policy == "stop":
            raise Failure(f"recorder lost at step {self.step} (faults.on_recorder_lost=stop)")

    # -- the inbox -----------------------------------------------------------

    def handle(self, m: runtime.Received) -> None:
        if m.tag == "alive":
            node, run = self.keys.parse_alive(m.key) or ("", "")
            if node in (NodeName.CONTROLLER, NodeName.RECORDER) and run != self.node.run_id:
                if m.kind == zenoh.SampleKind.PUT:
                    self.node.foreign(m.key, run, f"a {node}")  # bound to another plant's run: not ours
                return
            if m.kind == zenoh.SampleKind.PUT:
                self.alive.add(node)
                if node == NodeName.CONTROLLER:
                    self.controller_back("its liveliness token is back", resend=True)
                elif node == NodeName.RECORDER and self.rec_lost:
                    self.rec_lost = False
                    self.log(f"recorder back at step {self.step}")
                    self.event(EventKind.RECORDER_BACK)
            elif node in self.alive:
                self.alive.discard(node)
                if node in self.expect and self.running:
                    if node == NodeName.CONTROLLER:
                        self.controller_lost("its liveliness token went away")
                    elif node == NodeName.RECORDER:
                        self.recorder_lost()
                    else:
                        self.log(f"{node} went away at step {self.step}")
            return
        if m.tag == "plans":
            self.handle_plan(m)
            return
        try:
            msg = decode(m.payload, Currents, encoding=m.encoding)
        except DecodeError as exc:
            self.reject(m.key, f"decode_{exc.reason}", None)
            return
        if self.node.foreign(m.key, msg.run_id, "currents"):
            return
        verdict = safety.validate(msg, self.spec, self.step, self.accepted)
        if not isinstance(verdict, str) or verdict == "past_step":
            sent = self.published_at.pop(int(msg.step), None)
            if sent is not None:
                self.latency_ms.append((time.monotonic() - sent) * 1e3)
        if isinstance(verdict, str):
            if verdict == "past_step" and self.realtime:
                self.count("late")  # the clock did not wait for it: expected, not an attack
            else:
                self.reject(m.key, verdict, int(msg.step))
            return
        # Realtime: a newer valid message for the awaited step replaces an older one.
        self.pending[self.step] = (verdict, float(msg.solve_ms))

    def pump(self, until: float, done=None) -> None:
        """Handle inbox messages until the monotonic time `until`, or until done() holds."""
        while not (done and done()):
            t = time.monotonic()
            m = self.node.get(max(0.0, until - t))
            self.idle_s += time.monotonic() - t
            if self.stop.is_set() or (m is not None and m.tag == runtime.STOP):
                raise Stopped
            if m is not None:
                self.handle(m)
                self.node.publish_counters()
            if m is None or time.monotonic() >= until:
                return

    # -- phases --------------------------------------------------------------

    def wait_for_peers(self) -> None:
        deadline = time.monotonic() + self.args.wait_timeout
        need_match = bool(self.expect)

        def ready() -> bool:
            if not set(self.expect) <= self.alive:
                return False
            if not need_match:
                return True
            # The controller and the recorder both listen to potentials; only
            # the recorder listens to applied.
            return self.out_pot.matched and (self.args.no_recorder or self.out_applied.matched)

        if self.expect:
            self.log(f"waiting for {', '.join(self.expect)} (up to {self.args.wait_timeout:g} s)")
        hint = self.node.hint(f"still waiting for {', '.join(self.expect)}")
        while not ready():
            if time.monotonic() >= deadline:
                missing = [n for n in self.expect if n not in self.alive]
                if NodeName.CONTROLLER in missing and NodeName.RECORDER in missing and self.out_applied.matched:
                    missing.remove(NodeName.RECORDER)  # subscribed, it waits for the controller to declare itself
                elsewhere = runtime.prefix_hint(self.node.session, self.keys) if missing else ""
                raise Failure(f"gave up after {self.args.wait_timeout:g} s waiting for "
                              f"{', '.join(missing) or 'a matching subscriber'}{elsewhere}")
            hint()
            self.pump(min(deadline, time.monotonic() + 0.05))

    def control_input(self, s: int, take_at: float | None) -> tuple[np.ndarray, float]:
        """The currents for step s: waited for (lockstep) or what arrived by `take_at` (realtime)."""
        if self.args.open_loop and not self.realtime:
            return np.zeros(self.spec.ctrl.size), 0.0
        if take_at is not None:
            self.pump(take_at)
            return self.executor_input(s) if self.executor is not None else self.realtime_input(s)
        timeout = self.cfg.clock.step_timeout_s
        deadline = time.monotonic() + timeout
        while s not in self.pending:
            now = time.monotonic()
            if self.ctl_lost is not None:
                if self.faults.on_controller_lost == "open_loop":
                    self.pump(now)  # a controller that recovered may already have answered
                    if s in self.pending:
                        break
                    self.count("open_loop", notify=False)
                    return np.zeros(self.spec.ctrl.size), 0.0
                give_up = self.ctl_lost_at + self.faults.wait_timeout_s
                if now >= give_up:
                    raise Failure(
                        f"no controller came back within faults.wait_timeout_s={self.faults.wait_timeout_s:g} s "
                        f"(lost at step {self.step}: {self.ctl_lost})"
                    )
                self.pump(min(give_up, now + 0.1), lambda: self.ctl_lost is None)
                deadline = time.monotonic() + timeout
                continue
            if self.resend:
                self.resend = False
                self.out_pot.put(self.current)
            if now >= deadline:
                self.controller_lost(
                    f"no valid currents for step {s} (k={s - self.init_steps}) within "
                    f"clock.step_timeout_s={timeout:g} s"
                )
                continue
            self.pump(deadline, lambda: s in self.pending or self.ctl_lost is not None or self.resend)
        cur, ms = self.pending.pop(s)
        self.controller_back("valid currents again")
        self.accepted.add(s)
        self.count("accepted", notify=False)
        self.solve_ms.append(ms)
        return cur, ms

    def realtime_input(self, s: int) -> tuple[np.ndarray, float]:
        now = time.monotonic()
        if s in self.pending:
            cur, ms = self.pending.pop(s)
            self.last_input_at = now
            self.controller_back("valid currents again")
            self.accepted.add(s)
            self.count("accepted", notify=False)
            self.solve_ms.append(ms)
            self.last = (s, cur, ms)
            return cur, ms
        return self.without_input(s, now)

    def without_input(self, s: int, now: float) -> tuple[np.ndarray, float]:
        """Realtime, a step with no input of its own: counted missing, then lost / held / zeroed."""
        self.count("missing")
        if self.ctl_lost is None and now - self.last_input_at > self.faults.controller_timeout_s:
            self.controller_lost(f"no valid {'plans' if self.executor is not None else 'currents'} for {now - self.last_input_at:.1f} s "
                                 f"(faults.controller_timeout_s={self.faults.controller_timeout_s:g})")
        if self.ctl_lost is not None:
            if self.faults.on_controller_lost == "wait" and now >= self.ctl_lost_at + self.faults.wait_timeout_s:
                raise Failure(
                    f"no controller came back within faults.wait_timeout_s={self.faults.wait_timeout_s:g} s "
                    f"(lost: {self.ctl_lost})"
                )
            self.count("zeroed")
            return np.zeros(self.spec.ctrl.size), 0.0
        last = self.last
        if self.cfg.clock.hold and last is not None and (s - last[0]) * self.dt <= self.cfg.clock.staleness_ms:
            self.count("held")
            return last[1], last[2]
        self.count("zeroed")
        return np.zeros(self.spec.ctrl.size), 0.0

    # -- the executor next to the plant (clock.executor = "plant") ------------

    def start_executor(self) -> None:
        """Take Plans instead of Currents: inputs for steps ahead, applied here step by step."""
        self.executor = PlanExecutor()
        self.last_step = self.init_steps + self.cfg.n_steps - 1
        # per applied control step: how many steps before its first step the
        # plan in use arrived (plan lead), and how old its observation was (plan age)
        self.plan_lead = array("l")
        self.plan_age = array("l")
        for name in ("plans_installed", "plans_withdrawn"):
            self.node.counters.counts.setdefault(name, 0)
        self.node.subscribe(self.keys.plans, "plans")

    def handle_plan(self, m: runtime.Received) -> None:
        """Judge one Plan by spikeloop.safety and hand a valid one to the executor."""
        try:
            msg = decode(m.payload, Plan, encoding=m.encoding)
        except DecodeError as exc:
            self.reject(m.key, f"decode_{exc.reason}", None)
            return
        if self.node.foreign(m.key, msg.run_id, "plans"):
            return
        verdict = safety.validate_plan(msg, self.spec, self.step, self.last_step)
        if isinstance(verdict, str):
            if verdict == "past_step":
                self.count("late")  # arrived after its first step was taken: discarded, never shifted
            else:
                self.reject(m.key, f"plan_{verdict}", int(msg.first_step))
            return
        self.last_input_at = time.monotonic()  # the watchdog: a controller that sends valid plans is there
        held = self.executor.install(int(msg.first_step), verdict, int(msg.made_at), self.step,
                                     float(msg.solve_ms), int(msg.plan_id))
        if held is None:
            self.count("plans_withdrawn")
        else:
            self.count("plans_installed", notify=False)
            self.controller_back("valid plans again")

    def executor_input(self, s: int) -> tuple[np.ndarray, float]:
        """Step s's row of the newest valid plan covering it, else as a step without input."""
        got = self.executor.entry(s)
        if got is None:
            if self.last is not None and self.executor.withdrawn_since(self.last[0], s):
                self.last = None  # the hold must not bring a withdrawn plan back
            return self.without_input(s, time.monotonic())
        held, row = got
        self.last_input_at = time.monotonic()
        self.count("accepted", notify=False)
        self.solve_ms.append(held.solve_ms)
        self.plan_lead.append(held.lead)
        self.plan_age.append(s - held.made_at)
        self.last = (s, row, held.solve_ms)
        return row, held.solve_ms

    def wait_first_plan(self, s: int, take_at: float) -> float:
        """clock.start_on_plan: wait (at most clock.step_timeout_s) for a plan covering step s, then
        restart the real-time clock from now; returns step s's new deadline."""
        t = time.monotonic()
        self.pump(t + self.cfg.clock.step_timeout_s,
                  lambda: self.executor.entry(s) is not None or self.ctl_lost is not None)
        waited = time.monotonic() - t
        self.start_wait_ms = waited * 1e3
        self.t0 += waited
        return take_at + waited

    def executor_summary(self) -> dict:
        return {
            # how long the control phase's clock waited for the first plan (clock.start_on_plan)
            "start_wait_ms": self.start_wait_ms,
            "plan_lead_steps": latency_stats(self.plan_lead),
            "plan_age_steps": latency_stats(self.plan_age),
        }

    def begin(self) -> None:
        """Wait for the peers, refuse a second plant, and announce the run."""
        cfg = self.cfg
        self.wait_for_peers()
        # A plant started beside this one, or one that was not reachable when
        # this one started, answers here too (this one answers itself).  A
        # stranger's junk must not stop the run, so a reply counts only when it
        # holds a config and a network with its fingerprint; the network is not
        # drawn again from the config (seconds at N = 10,000).
        replies = runinfo.runinfo_replies(self.node.session, self.keys)
        plants = sum(1 for _, payload, enc in replies if is_plant(payload, enc))
        if plants > 1:
            raise Failure(f"{plants - 1} other plant(s) answer on {self.keys.runinfo}; refusing to step: one plant per --prefix")
        self.running = True
        self.out_info.put(self.runinfo)
        self.event(EventKind.START, json.dumps({"clock": cfg.clock.mode, "n_steps": cfg.n_steps, "init_steps": self.init_steps}))
        self.log(
            f"stepping: {self.init_steps} init + {cfg.n_steps} control steps, clock {cfg.clock.mode}, "
            f"network {self.net.fingerprint()} (seed {self.args.seed}), run {self.node.run_id}"
        )

    def take_step(self, s: int, take_at: float | None, init_cur, counters) -> None:
        """Publish step s's potentials, get its input (init current or the controller's), apply it."""
        self.step = s
        v = self.sim.state.v.copy()  # the truth, for the task's fire counts
        self.current = Potentials(s, self.time_ms, self.sim.measured_v())
        self.out_pot.put(self.current)
        self.resend = False
        if s < self.init_steps:
            self.pump(take_at if take_at is not None else time.monotonic())
            self.out_applied.put(Currents(s, self.all_n, init_cur[s], 0.0))
            self.sim.advance(init_cur[s])
            return
        self.published_at[s] = time.monotonic()
        self.published_at.pop(s - 64, None)  # an answer that much later is not waited for
        for c in counters:
            c.add(s - self.init_steps, v)
        if s == self.init_steps:
            if self.executor is not None and self.cfg.clock.start_on_plan:
                take_at = self.wait_first_plan(s, take_at)
            self.last_input_at = time.monotonic()
        cur, ms = self.control_input(s, take_at)
        self.out_applied.put(Currents(s, self.ctrl_u32, cur, ms))
        self.sim.apply_control(cur)

    def run(self) -> dict:
        cfg = self.cfg
        self.begin()
        period = self.dt / cfg.clock.speed / 1e3 if self.realtime else None
        self.t0 = t0 = time.monotonic()
        self.all_n = np.arange(self.net.n, dtype=np.uint32)
        every = self.args.progress if self.args.progress is not None else max(1, cfg.n_steps // 5)
        fires = FireCounter(cfg, self.net.v1, self.net.v2)
        periods = PeriodCounter(cfg, self.net.v1, self.net.v2)
        total = self.init_steps + cfg.n_steps
        init_cur = self.sim.init_currents(self.args.seed)
        for s in range(total):
            take_at = None
            if period is not None:
                take_at = self.t0 + (s + 1) * period
                if time.monotonic() > take_at:
                    self.count("overrun")  # the plant itself fell behind its clock
            t_step, idle = time.monotonic(), self.idle_s
            self.take_step(s, take_at, init_cur, (fires, periods))
            if s >= self.init_steps:
                self.busy_ms.append((time.monotonic() - t_step - (self.idle_s - idle)) * 1e3)
            k = s - self.init_steps + 1
            if s >= self.init_steps and every and (k % every == 0 or k == cfg.n_steps):
                self.log(f"progress {k}/{cfg.n_steps} steps (t = {k * self.dt:g} ms)")
        self.step = total
        self.running = False
        v = self.sim.state.v.copy()
        fires.add(cfg.n_steps, v)
        periods.add(cfg.n_steps, v)
        self.out_pot.put(Potentials(total, self.time_ms, self.sim.measured_v()))
        summary = self.summary(fires.fires, periods, time.monotonic() - t0)
        self.publish_diagnostics()
        self.event(EventKind.END, json.dumps(summary, sort_keys=True))
        return summary

    def summary(self, fires, periods, wall_s: float) -> dict:
        cfg = self.cfg
        return {
            "fires": fires.as_dict(),
            "objective": fires.objective,
            "success": fires.success,
            "solve_ms": solve_stats(self.solve_ms),
            "latency_ms": latency_stats(self.latency_ms),
            "step_busy_ms": latency_stats(self.busy_ms),
            # who applied the inputs on the real-time clock (lock-step: the plant waits for Currents)
            "executor": ("plant" if self.executor is not None else "controller") if self.realtime else None,
            **(self.executor_summary() if self.executor is not None else {}),
            "periods": periods.summary(),
            "counters": dict(sorted(self.node.counters.counts.items())),
            "clock": cfg.clock.mode,
            "n_steps": cfg.n_steps,
            "init_steps": self.init_steps,
            "t_s": cfg.task.t_s,
            "t_e": cfg.task.t_e,
            "seed": int(self.runinfo.seed),  # a private plant's are withheld here too
            "fingerprint": self.runinfo.fingerprint,
            "wall_s": wall_s,
        }

    def linger(self, timeout_s: float) -> None:
        """Give the others time to see the end: wait until their tokens are gone."""
        deadline = time.monotonic() + timeout_s
        while self.alive & set(self.expect) and time.monotonic() < deadline and not self.stop.is_set():
            m = self.node.get(min(0.1, max(0.0, deadline - time.monotonic())))
            if m is not None and m.tag == "alive":
                self.handle(m)


def add_arguments(p: argparse.ArgumentParser) -> None:
    options.add_common_args(p)
    options.add_wait_timeout(p)
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=None, help="overrides clock.mode")
    p.add_argument("--no-recorder", action="store_true", help="do not wait for a recorder")
    p.add_argument("--open-loop", action="store_true", help="no controller: lockstep applies zero input")
    p.add_argument("--progress", type=options.count_arg, default=None, metavar="N", help="log progress every N control steps (0: never)")
    p.add_argument("--private", action="store_true",
                   help="publish no network, neuron parameters or seed (plant.private); controllers need --model")


def step_through(plant: PlantNode) -> int:
    """Run the plant to its end, a signal or a failure; returns the exit status."""
    log = plant.log
    try:
        summary = plant.run()
    except Stopped:
        log(f"stopped by signal at step {plant.step}")
        plant.publish_diagnostics()
        plant.event(EventKind.STOPPED, f"signal at step {plant.step}")
        plant.linger(2.0)
        return 0
    except Failure as exc:
        log(f"error: {exc}")
        plant.publish_diagnostics()
        plant.event(EventKind.ERROR, str(exc))
        return 1
    f = summary["fires"]
    log(
        f"done: V1 {f['v1_i1']}/{f['v1_i2']} V2 {f['v2_i1']}/{f['v2_i2']} fires (I1/I2), objective "
        f"{summary['objective']}, success {summary['success']}, counters {summary['counters']}"
    )
    print(f"{SUMMARY_TAG} {json.dumps(summary, sort_keys=True)}", flush=True)
    runtime.mark_finished()
    plant.linger(5.0)
    return 0


def main(args: argparse.Namespace) -> int:
    try:
        sets = options.overrides(args) + ([f"clock.mode={args.clock}"] if args.clock else [])
        sets += ["plant.private=true"] if args.private else []
        cfg = cfgmod.load(args.config, sets)
    except cfgmod.ConfigError as exc:
        runtime.Log(NODE)(f"error: {exc}")
        return 2
    start = REALTIME_COUNTERS if cfg.clock.mode == "realtime" else ()
    # A put to a link that takes nothing (the controller's host dropped off the network) holds the
    # loop until Zenoh closes that link (5 s by default): on the real-time clock no longer than a
    # lost controller may take to be noticed.
    block_s = cfg.faults.controller_timeout_s if cfg.clock.mode == "realtime" else None
    with runtime.Node(NODE, args, counters_every_s=0.0, counters_start=start, block_close_s=block_s) as node:
        other = runinfo.other_plant(node.session, node.keys)
        if other:
            node.log(f"error: a plant is already running on prefix {args.prefix} (its liveliness token {other} is there); "
                     "refusing to start a second one")
            return 1
        return step_through(PlantNode(node, cfg, generate(cfg, args.seed)))


if __name__ == "__main__":
    sys.exit(options.script(__name__, "plant"))
