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
import time

import numpy as np
import zenoh

from spikeloop.messages import Currents, DecodeError, Diagnostics, Event, Keys, Potentials, decode
from spikeloop import config as cfgmod
from spikeloop import controllers
from spikeloop.anytime import AnytimeController, PlannerFailed, ProcessPlanner, plan_age_stats, render_plan_age
from spikeloop.network import Network
from spikeloop.observer import UObserver
from spikeloop.izhikevich import params_from as neuron_params

from . import common

NODE = "controller"
# Config sections this node applies itself (--set controller.name=random):
# the policy is the controller's business, everything else the plant's.
OWN = ("controller",)


def parse(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="spikeloop controller", description=__doc__.split("\n\n")[0])
    common.add_common_args(p, explicit=True)
    common.add_wait_timeout(p)
    p.add_argument("--controller", default=None, metavar="NAME", help="policy (default: the config's controller.name)")
    p.add_argument("--device", default=None, metavar="DEV", help="cpu or cuda (falls back to cpu); a local choice, not part of the run")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    log, stop = common.Log(NODE), common.stop_on_signals()
    k = Keys(args.prefix)
    session = common.open_session(args, node=NODE)
    closers: list = []
    try:
        counters = common.Counters(NODE, common.Out(session, f"{args.prefix}/{NODE}/diagnostics", Diagnostics))
        rejections = common.RejectLog(log)
        last_step = -1  # the newest potentials observed

        def reject(key: str, reason: str, msg_step: int | None = None) -> None:
            counters.count(f"rejected.{reason}")
            rejections.note(key, reason, None if last_step < 0 else last_step, msg_step)

        info = common.plant_runinfo(session, k, args, stop, reject, log, own=OWN)
        if isinstance(info, int):
            return info
        try:
            cfg = common.local_config(args, info, OWN)
            if args.device:
                cfg = cfg.replace(controller=dataclasses.replace(cfg.controller, device=args.device))
            net = Network.from_dict(json.loads(info.network_json))
            name = args.controller or cfg.controller.name
            if cfg.clock.mode == "realtime" and name in ("default", "anytime"):
                # A plant that does not wait: the default's search runs in a
                # planner process, the anytime executor answers every step.
                ctl = AnytimeController(cfg, net, int(info.seed), planner=ProcessPlanner(cfg, net, int(info.seed)))
                closers.append(ctl.close)
                took = ctl.calibrate()
                log(f"planner process ready; a first plan takes {took * 1e3:.0f} ms here, so it is made for "
                    f"{ctl.first_delay} steps ahead")
            else:
                ctl = controllers.make(cfg, net, int(info.seed), name)
        except (cfgmod.ConfigError, KeyError) as exc:
            log(f"error: {exc.args[0] if isinstance(exc, KeyError) else exc}")  # KeyError's str() adds quotes
            return 1
        except PlannerFailed as exc:
            log(f"error: {exc}")
            return 1
        ctl.reset()
        anytime = hasattr(ctl, "answer")
        if anytime:  # plan ages and plan swaps go out with the node's diagnostics
            ctl.on_count = counters.count
        planner_failed = False
        obs = UObserver(net.n, neuron_params(cfg))
        init_steps, n_steps = cfg.init.steps, cfg.n_steps
        lo, hi = cfg.controller.u_min, cfg.controller.u_max
        ctrl = np.asarray(net.ctrl, dtype=np.uint32)

        inbox = common.Inbox()
        subs = [
            inbox.subscribe(session, k.potentials, "potentials"),
            inbox.subscribe(session, k.events, "events"),
            inbox.watch(session, k.alive("plant"), "plant"),
        ]
        out = common.Out(session, k.currents, Currents, express=True)
        events = common.Out(session, k.events, Event)
        # Only now: the plant starts stepping when it sees this token, and the
        # subscriber above must already exist so that no potentials are missed.
        token = session.liveliness().declare_token(k.alive(NODE))  # noqa: F841  (alive while held)
        log(f"controlling network {info.fingerprint} (seed {info.seed}) with {getattr(ctl, 'name', args.controller)}")

        acted = 0
        final = init_steps + n_steps
        while not stop.is_set():
            m = inbox.get(0.2)
            counters.maybe_publish(max(last_step, 0), (max(last_step, 0) - init_steps) * cfg.neuron.dt)
            if m is None:
                continue
            # Observe every step that is waiting but answer only the newest: a
            # controller slower than a real-time plant must not fall further
            # behind by answering steps that are already gone.
            latest = None
            for m in [m, *inbox.drain()]:
                if m.tag == "plant":
                    if m.kind == zenoh.SampleKind.DELETE:
                        log(f"error: the plant went away after {acted} control steps, before its end event")
                        return 1
                elif m.tag == "events":
                    try:
                        ev = decode(m.payload, Event, encoding=m.encoding)
                    except DecodeError as exc:
                        reject(m.key, f"decode_{exc.reason}")
                        continue
                    if ev.node == "plant" and ev.kind in ("end", "stopped", "error"):
                        log(f"plant {ev.kind} at step {ev.step}; answered {acted} control steps")
                        if anytime:
                            log(render_plan_age(plan_age_stats(ctl.counts)))
                        counters.maybe_publish(int(ev.step), float(ev.time_ms), force=True)
                        return 1 if ev.kind == "error" or planner_failed else 0
                else:
                    try:
                        pot = decode(m.payload, Potentials, encoding=m.encoding)
                    except DecodeError as exc:
                        reject(m.key, f"decode_{exc.reason}")
                        continue
                    step = int(pot.step)
                    why = (
                        "wrong_size" if pot.v.shape != (net.n,) else
                        "non_finite" if not np.isfinite(pot.v).all() else
                        "duplicate_step" if step == last_step else
                        "past_step" if step < last_step else
                        # The observer bridges a gap step by step: a huge step would stall it.
                        "future_step" if step > final else None
                    )
                    if why:
                        reject(m.key, why, step)
                        continue
                    last_step = step
                    u_hat = obs.observe(step, pot.v)
                    if 0 <= step - init_steps < n_steps:
                        if anytime and latest is not None:
                            ctl.observe(latest[0] - init_steps, latest[1], latest[2])
                        latest = (step, pot.v, u_hat)
            if latest is None:
                continue
            step, v, u_hat = latest
            t0 = time.perf_counter()
            kc = step - init_steps
            i_ctrl = np.asarray((ctl.answer if anytime else ctl.act)(kc, v, u_hat), dtype=np.float64)
            solve_ms = (time.perf_counter() - t0) * 1e3
            # Clipped exactly as spikeloop.episode.run does, so lock-step runs agree.
            out.put(Currents(step, ctrl, np.clip(i_ctrl, lo, hi), solve_ms))
            acted += 1
            if anytime:
                # the next plan is asked for only once this step's answer is out
                ctl.after(kc)
                if ctl.failed is not None and not planner_failed:
                    planner_failed = True
                    log(f"error: planner failed at step {step}: {ctl.failed}; answering zero current from now on")
                    events.put(Event(step, kc * cfg.neuron.dt, NODE, "planner_failed", ctl.failed))
        log(f"stopped by signal after {acted} control steps")
        counters.maybe_publish(max(last_step, 0), (max(last_step, 0) - init_steps) * cfg.neuron.dt, force=True)
        return 1 if planner_failed else 0
    finally:
        for close in closers:
            close()
        session.close()


if __name__ == "__main__":
    sys.exit(main())
