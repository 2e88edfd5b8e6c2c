"""`spikeloop controller`: a control policy as a Zenoh node.

The controller asks the plant what it runs (RunInfo: config and network) and
builds its model from that answer, so it cannot control a network other than
the plant's; --config / --seed, when given, are only checked against it.  It
observes the potentials of every step, initialisation included (u is
reconstructed from v), and answers each control step with Currents.

On a real-time plant the ``default`` (and ``anytime``) policy is served by
spikeloop.anytime: this process answers every step from the plan it holds, a
spawned planner process (started before the plant steps) plans ahead, and
plan ages and plan swaps are counted in the node's diagnostics.  A planner
that fails means zero current from then on, an Event ``planner_failed`` and
exit status 1 at the end.

Input it cannot use (undecodable samples, potentials of the wrong size, not
finite, for a step already seen or outside the run, invalid RunInfo replies)
is dropped with a rate-limited log line and counted per reason; the counters
go out as Diagnostics on ``<prefix>/controller/diagnostics``.  Exit status: 0
when the plant ends or stops the run, 1 on an error, including a plant that
goes away (liveliness) before its end event.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import threading
import time

import numpy as np
import zenoh

from spikeloop.messages import RUN_OVER, Currents, DecodeError, Event, EventKind, NodeName, Plan, Potentials, decode
from spikeloop import config as cfgmod
from spikeloop import controllers, model
from spikeloop.anytime import PLAN_TRANSIT, AnytimeController, PlannerFailed, ProcessPlanner, plan_age_stats, render_plan_age
from spikeloop.network import Network
from spikeloop.observer import UObserver
from spikeloop.izhikevich import params_from

from . import options, runinfo, runtime

NODE = NodeName.CONTROLLER
# Config sections this node applies itself (--set controller.name=random):
# the policy is the controller's business, everything else the plant's.
OWN = ("controller",)


def add_arguments(p: argparse.ArgumentParser) -> None:
    options.add_common_args(p, explicit=True)
    options.add_wait_timeout(p)
    p.add_argument("--controller", default=None, metavar="NAME", help="policy (default: the config's controller.name)")
    p.add_argument("--device", default=None, metavar="DEV", help="cpu or cuda (falls back to cpu); a local choice, not part of the run")
    p.add_argument("--model", type=options.existing_file, default=None, metavar="MODEL.json",
                   help="plan with this network model (spikeloop identify writes one) instead of the plant's network; "
                   "needed for a private plant")


# Policies that use no model of the network: they run against a private plant as they are.
MODEL_FREE = frozenset({"none", "constant", "random"})


def planning_network(args: argparse.Namespace, cfg, plant_net: Network) -> Network:
    """The network the controller plans with: the plant's, or the model it was given (checked against the plant)."""
    if args.model is None:
        if cfg.plant.private and (args.controller or cfg.controller.name) not in MODEL_FREE:
            raise cfgmod.ConfigError("the plant is private (it publishes no network): give --model MODEL.json "
                                     "(`spikeloop identify REC.mcap --out MODEL.json` makes one)")
        return plant_net
    try:
        m = model.load(args.model)
    except ValueError as exc:
        raise cfgmod.ConfigError(f"--model {args.model}: {exc}") from None
    why = model.mismatch(m, plant_net)
    if why:
        raise cfgmod.ConfigError(f"--model {args.model}: {why}")
    return m


def make_policy(node: runtime.Node, cfg, net: Network, seed: int, closers: list):
    """The policy the run asks for; on a real-time plant the default search runs in a planner process."""
    name = policy_name(node.args, cfg)
    if cfg.clock.mode == "realtime" and name in cfgmod.ANYTIME_POLICIES:
        # A plant that does not wait: the anytime executor answers every step.
        ctl = AnytimeController(cfg, net, seed, planner=ProcessPlanner(cfg, net, seed, nice=cfg.controller.anytime_nice))
        closers.append(ctl.close)
        took = ctl.calibrate()
        node.log(f"planner process ready; a first plan takes {took * 1e3:.0f} ms here, so it is made for "
                 f"{ctl.first_delay} steps ahead")
        ctl.on_count = node.count  # plan ages and plan swaps go out with the node's diagnostics
        if cfgmod.plant_executes(cfg, name):
            ctl.transit = PLAN_TRANSIT  # its plans go to the plant's executor, over the bus
            ctl.start_on_plan = cfg.clock.start_on_plan
        return ctl
    ctl = controllers.make(cfg, net, seed, name)
    if hasattr(ctl, "cancelled"):  # a long first solve gives way to Ctrl-C / SIGTERM
        ctl.cancelled = node.stop.is_set
    return ctl


class Loop:
    """Observe every step's potentials, answer each control step with Currents."""

    # whether this loop answers steps itself (its plan ages are the run's; with the
    # executor next to the plant the plant measures them where plans are applied)
    answers = True

    def __init__(self, node: runtime.Node, cfg, net: Network, ctl):
        self.node, self.cfg, self.net, self.ctl = node, cfg, net, ctl
        self.anytime = hasattr(ctl, "answer")
        params = getattr(net, "params", None) or params_from(cfg)  # a model's own, per neuron
        self.obs = UObserver(net.n, params, v_std=cfg.noise.v_std)
        self.init_steps, self.n_steps = cfg.init.steps, cfg.n_steps
        self.ctrl = np.asarray(net.ctrl, dtype=np.uint32)
        self.out = node.publisher(node.keys.currents, Currents, express=True)
        self.events = node.publisher(node.keys.events, Event)
        self.last_step = -1  # the newest potentials observed
        self.acted = 0
        self.planner_failed = False

    def potentials(self, m: runtime.Received, latest):
        """Observe one Potentials sample; returns the newest control step waiting to be answered."""
        try:
            pot = decode(m.payload, Potentials, encoding=m.encoding)
        except DecodeError as exc:
            self.node.reject(m.key, f"decode_{exc.reason}")
            return latest
        if self.node.foreign(m.key, pot.run_id, "potentials"):
            return latest
        step = int(pot.step)
        why = (
            "wrong_size" if pot.v.shape != (self.net.n,) else
            "non_finite" if not np.isfinite(pot.v).all() else
            "duplicate_step" if step == self.last_step else
            "past_step" if step < self.last_step else
            # The observer bridges a gap step by step: a huge step would stall it.
            "future_step" if step > self.init_steps + self.n_steps else None
        )
        if why:
            self.node.reject(m.key, why, step)
            return latest
        self.last_step = self.node.step = step
        self.node.time_ms = (step - self.init_steps) * self.cfg.neuron.dt
        u_hat = self.obs.observe(step, pot.v)
        if not 0 <= step - self.init_steps < self.n_steps:
            return latest
        if self.anytime and latest is not None:
            self.ctl.observe(latest[0] - self.init_steps, latest[1], latest[2])
        return step, pot.v, u_hat

    def answer(self, step: int, v, u_hat) -> None:
        kc = step - self.init_steps
        t0 = time.perf_counter()
        i_ctrl = np.asarray((self.ctl.answer if self.anytime else self.ctl.act)(kc, v, u_hat), dtype=np.float64)
        solve_ms = (time.perf_counter() - t0) * 1e3
        lo, hi = self.cfg.controller.u_min, self.cfg.controller.u_max
        # Clipped exactly as spikeloop.episode.run does, so lock-step runs agree.
        self.out.put(Currents(step, self.ctrl, np.clip(i_ctrl, lo, hi), solve_ms))
        self.acted += 1
        if self.acted == 1 and getattr(self.ctl, "rescue_note", None):
            self.node.log(f"first solve took {solve_ms / 1e3:.1f} s: {self.ctl.rescue_note}")
        if not self.anytime:
            return
        self.ctl.after(kc)  # the next plan is asked for only once this step's answer is out
        if self.ctl.failed is not None and not self.planner_failed:
            self.planner_failed = True
            self.node.log(f"error: planner failed at step {step}: {self.ctl.failed}; answering zero current from now on")
            self.events.put(Event(step, kc * self.cfg.neuron.dt, NODE, EventKind.PLANNER_FAILED, self.ctl.failed))

    def plant_over(self, m: runtime.Received) -> int | None:
        """The exit status if this event ends the run, else None."""
        try:
            ev = decode(m.payload, Event, encoding=m.encoding)
        except DecodeError as exc:
            self.node.reject(m.key, f"decode_{exc.reason}")
            return None
        if ev.node != NodeName.PLANT or ev.kind not in RUN_OVER:
            return None
        if self.node.foreign(m.key, ev.run_id, "events"):  # another run's end is not this one's
            return None
        self.node.log(f"plant {ev.kind} at step {ev.step}; answered {self.acted} control steps")
        runtime.mark_finished()
        if self.anytime and self.answers:
            self.node.log(render_plan_age(plan_age_stats(self.ctl.counts)))
        self.node.step, self.node.time_ms = int(ev.step), float(ev.time_ms)
        self.node.publish_counters(force=True)
        return 1 if ev.kind == EventKind.ERROR or self.planner_failed else 0

    def plant_token(self, m: runtime.Received) -> int | None:
        """The exit status if this plant token's going ends the run (the run's plant went away), else None."""
        _, run = self.node.keys.parse_alive(m.key) or ("", "")
        if run != self.node.run_id:
            if m.kind == zenoh.SampleKind.PUT:
                self.node.foreign(m.key, run, "a plant")
            return None
        if m.kind != zenoh.SampleKind.DELETE:
            return None
        self.node.log(f"error: the plant went away after {self.acted} control steps, before its end event")
        return 1

    # seconds between idle() calls while no message arrives (None: never)
    tick_s: float | None = None

    def idle(self) -> None:
        """No message for tick_s."""

    def run(self) -> int:
        node = self.node
        for m in node.events(self.tick_s):
            if m is None:
                self.idle()
                continue
            # Observe every step that is waiting but answer only the newest: a
            # controller slower than a real-time plant must not fall further
            # behind by answering steps that are already gone.
            latest = None
            for m in [m, *node.drain()]:
                if m.tag == runtime.STOP:
                    node.log(f"stopped by signal after {self.acted} control steps")
                    node.publish_counters(force=True)
                    return 1 if self.planner_failed else 0
                if m.tag == "plant" and (status := self.plant_token(m)) is not None:
                    return status
                if m.tag == "events" and (status := self.plant_over(m)) is not None:
                    return status
                if m.tag == "potentials":
                    latest = self.potentials(m, latest)
            if latest is not None:
                self.answer(*latest)
        return 0


# After a planner failure, the withdrawal is sent again this often (s): the
# plant's watchdog sees a controller that is there and applies zero current.
WITHDRAW_EVERY_S = 1.0


class PlanLoop(Loop):
    """With the executor next to the plant (clock.executor = "plant"): publish Plans, answer nothing.

    The anytime controller observes every Potentials and publishes each plan
    it installs; the plant applies them under the same swap rule.  Any other
    policy answers a step with a one-step plan for that step (the same
    deadline as Currents).  A failed planner is answered with a withdrawal (a
    plan of zero steps), so the plant applies zero current rather than the
    stale plan.
    """

    answers = False

    def __init__(self, node: runtime.Node, cfg, net: Network, ctl):
        super().__init__(node, cfg, net, ctl)
        self.plans = node.publisher(node.keys.plans, Plan, express=True)
        self.plan_id = 0
        self.withdrawn_at: float | None = None
        self.nc = self.ctrl.size

    @property
    def tick_s(self) -> float | None:
        # a plant waiting for its first plan sends no potentials meanwhile: the planner is polled anyway
        return 0.002 if self.anytime and self.ctl.start_on_plan else None

    def idle(self) -> None:
        if self.anytime:
            self.publish_plans(self.ctl.collect())

    def publish_plans(self, plans) -> None:
        for plan in plans:
            self.publish(plan.k_obs + self.init_steps, plan.s0 + self.init_steps, plan.currents, plan.solve_s * 1e3)

    def publish(self, made_at: int, first_step: int, rows: np.ndarray, solve_ms: float) -> None:
        lo, hi = self.cfg.controller.u_min, self.cfg.controller.u_max
        self.plan_id += 1
        rows = np.clip(np.asarray(rows, dtype=np.float64).reshape(-1, self.nc), lo, hi)
        self.plans.put(Plan(made_at, first_step, rows.shape[0], self.ctrl, rows.ravel(), solve_ms, self.plan_id))
        self.node.count("plans_published", notify=False)

    def answer(self, step: int, v, u_hat) -> None:
        kc = step - self.init_steps
        self.acted += 1
        if not self.anytime:
            t0 = time.perf_counter()
            cur = np.asarray(self.ctl.act(kc, v, u_hat), dtype=np.float64)
            self.publish(step, step, cur, (time.perf_counter() - t0) * 1e3)
            return
        self.publish_plans(self.ctl.observe_ahead(kc, v, u_hat))
        if self.ctl.failed is None:
            return
        if not self.planner_failed:
            self.planner_failed = True
            self.node.log(f"error: planner failed at step {step}: {self.ctl.failed}; the plant's plans are withdrawn "
                          "(zero current from now on)")
            self.events.put(Event(step, kc * self.cfg.neuron.dt, NODE, EventKind.PLANNER_FAILED, self.ctl.failed))
        now = time.monotonic()
        if self.withdrawn_at is None or now - self.withdrawn_at >= WITHDRAW_EVERY_S:
            self.withdrawn_at = now
            self.publish(step, step, np.zeros((0, self.nc)), 0.0)
            self.node.count("plans_withdrawn")


def policy_name(args: argparse.Namespace, cfg) -> str:
    """The policy this node runs: --controller, else the config's controller.name."""
    return args.controller or cfg.controller.name


def executor_mismatch(plant_cfg, cfg, policy: str) -> str | None:
    """Why this node's policy cannot serve the plant's executor ("auto" resolved by each side), or None."""
    theirs, mine = cfgmod.plant_executes(plant_cfg), cfgmod.plant_executes(cfg, policy)
    if theirs == mine:
        return None
    how = {True: "applies published plans itself", False: "waits for Currents at every step"}
    return (f"the plant {how[theirs]} (clock.executor {plant_cfg.clock.executor} for its policy "
            f"{plant_cfg.controller.name!r}), but {policy!r} resolves clock.executor {cfg.clock.executor} the other "
            f"way: start the plant with --set controller.name={policy}, or give it an explicit --set clock.executor=...")


def precheck(args: argparse.Namespace) -> None:
    """The node's own options, before it waits for a plant: ConfigError naming the first that is wrong."""
    runinfo.precheck(args)
    if args.controller is not None and args.controller not in controllers.names():
        raise cfgmod.ConfigError(f"--controller {args.controller}: unknown; known: {', '.join(controllers.names())}")
    if args.device is not None:
        try:
            cfgmod.check_override(f"controller.device={json.dumps(args.device)}")
        except cfgmod.ConfigError:
            raise cfgmod.ConfigError(f"--device {args.device}: give cpu, cuda or cuda:N") from None
    if args.model is not None:
        try:
            model.load(args.model)
        except ValueError as exc:
            raise cfgmod.ConfigError(f"--model {args.model}: {exc}") from None


def main(args: argparse.Namespace) -> int:
    try:
        precheck(args)
    except cfgmod.ConfigError as exc:
        runtime.Log(NODE)(f"error: {exc}")
        return 2
    closers: list = []
    with runtime.Node(NODE, args) as node:
        try:
            plants = node.hold(runtime.Tokens(node.session, node.keys, NodeName.PLANT))  # before the plant is asked
            info = runinfo.plant_runinfo(node.session, node.keys, args, node.stop, node.reject, node.log, own=OWN,
                                         hint=node.hint(f"no plant has answered on {node.keys.runinfo}"))
            if isinstance(info, int):
                return info
            node.run_id = info.run_id
            other = runinfo.other_node(node.session, node.keys, NodeName.CONTROLLER)
            if other:  # the plant would apply whichever answered a step first
                node.log(f"error: a controller is already running on prefix {node.keys.prefix} (its liveliness "
                         f"token {other} is there); refusing to start a second one")
                return 1
            try:
                cfg = runinfo.local_config(args, info, OWN)
                policy = policy_name(args, cfg)
                why = executor_mismatch(cfgmod.from_json(info.config_json), cfg, policy)
                if why:
                    node.log(f"error: {why}")
                    return 1
                if args.device:
                    cfg = cfg.replace(controller=dataclasses.replace(cfg.controller, device=args.device))
                net = planning_network(args, cfg, Network.from_dict(json.loads(info.network_json)))
                if args.model is not None:
                    # A model is a soft-synapse network with its own parameters, whatever the plant runs.
                    cfg = cfg.replace(synapse=dataclasses.replace(cfg.synapse, model="soft"))
                    node.log(f"planning with the model {args.model} ({len(net.src)} edges), not the plant's network")
                ctl = make_policy(node, cfg, net, int(info.seed), closers)
            except (cfgmod.ConfigError, KeyError, PlannerFailed) as exc:
                node.log(f"error: {exc.args[0] if isinstance(exc, KeyError) else exc}")  # KeyError's str() adds quotes
                return 1
            ctl.reset()
            loop = (PlanLoop if cfgmod.plant_executes(cfg, policy) else Loop)(node, cfg, net, ctl)
            node.subscribe(node.keys.potentials, "potentials")
            node.subscribe(node.keys.events, "events")
            node.watch(node.keys.alive_any(NodeName.PLANT), "plant")
            if hasattr(ctl, "cancelled"):
                # A long first solve blocks the loop that would read the plant's going in the inbox:
                # it gives way to that as it does to Ctrl-C, and the loop then reports it.
                gone = threading.Event()
                node.hold(node.session.liveliness().declare_subscriber(
                    node.keys.alive(NodeName.PLANT, info.run_id), lambda s: s.kind == zenoh.SampleKind.DELETE and gone.set()))
                ctl.cancelled = lambda: node.stop.is_set() or gone.is_set()
            # The plant answered seconds ago: one that has gone since, and another run started on the
            # prefix, must not be taken for it (its going is only seen from now on, by the watch above).
            if (why := runinfo.plant_of_run_gone(plants, info)) is not None:
                node.log(f"error: {why}")
                return 1
            # Only now: the plant starts stepping when it sees this token, and the
            # subscriber above must already exist so that no potentials are missed.
            node.declare_alive()
            node.log(f"controlling network {info.fingerprint} (seed {info.seed}, run {info.run_id}) with "
                     f"{getattr(ctl, 'name', args.controller)}")
            return loop.run()
        finally:
            for close in closers:
                close()


if __name__ == "__main__":
    sys.exit(options.script(__name__, "controller"))
