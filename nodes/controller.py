"""`spikeloop controller`: a control policy as a Zenoh node.

The controller asks the plant what it runs (RunInfo: config and network) and
builds its model from that answer, so it cannot control a network other than
the plant's; --config / --seed, when given, are only checked against it.  It
observes the potentials of every step, initialisation included (u is
reconstructed from v), and answers each control step with Currents.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import zenoh

from messages import Currents, DecodeError, Event, Keys, Potentials, decode
from spikeloop import config as cfgmod
from spikeloop import controllers
from spikeloop.network import Network
from spikeloop.observer import UObserver
from spikeloop.plant import neuron_params

from . import common

NODE = "controller"


def parse(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="spikeloop controller", description=__doc__.split("\n\n")[0])
    common.add_common_args(p, explicit=True)
    common.add_wait_timeout(p)
    p.add_argument("--controller", default=None, metavar="NAME", help="policy (default: the config's controller.name)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    log, stop = common.Log(NODE), common.stop_on_signals()
    k = Keys(args.prefix)
    session = common.open_session(args)
    try:
        log(f"asking the plant on {k.runinfo} (up to {args.wait_timeout:g} s)")
        info = common.fetch_runinfo(session, k, args.wait_timeout, stop)
        if info is None:
            if stop.is_set():
                log("stopped by signal before the plant answered")
                return 0
            log(f"error: no plant answered on {k.runinfo} within {args.wait_timeout:g} s")
            return 1
        try:
            problem = common.check_runinfo(args, info)
            cfg = cfgmod.from_json(info.config_json)
            net = Network.from_dict(json.loads(info.network_json))
            ctl = controllers.make(cfg, net, int(info.seed), args.controller)
        except (cfgmod.ConfigError, KeyError) as exc:
            log(f"error: {exc.args[0] if isinstance(exc, KeyError) else exc}")  # KeyError's str() adds quotes
            return 1
        if problem:
            log(f"error: {problem}")
            return 1
        ctl.reset()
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
        # Only now: the plant starts stepping when it sees this token, and the
        # subscriber above must already exist so that no potentials are missed.
        token = session.liveliness().declare_token(k.alive(NODE))  # noqa: F841  (alive while held)
        log(f"controlling network {info.fingerprint} (seed {info.seed}) with {getattr(ctl, 'name', args.controller)}")

        acted = 0
        while not stop.is_set():
            m = inbox.get(0.2)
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
                    except DecodeError:
                        continue
                    if ev.node == "plant" and ev.kind in ("end", "stopped", "error"):
                        log(f"plant {ev.kind} at step {ev.step}; answered {acted} control steps")
                        return 1 if ev.kind == "error" else 0
                else:
                    try:
                        pot = decode(m.payload, Potentials, encoding=m.encoding)
                    except DecodeError as exc:
                        log(f"ignored undecodable potentials on {m.key}: {exc.reason}")
                        continue
                    if pot.v.shape != (net.n,):
                        log(f"ignored potentials of {pot.v.size} neurons at step {pot.step} (network has {net.n})")
                        continue
                    u_hat = obs.observe(int(pot.step), pot.v)
                    if 0 <= int(pot.step) - init_steps < n_steps:
                        latest = (int(pot.step), pot.v, u_hat)
            if latest is None:
                continue
            step, v, u_hat = latest
            t0 = time.perf_counter()
            i_ctrl = np.asarray(ctl.act(step - init_steps, v, u_hat), dtype=np.float64)
            solve_ms = (time.perf_counter() - t0) * 1e3
            # Clipped exactly as spikeloop.episode.run does, so lock-step runs agree.
            out.put(Currents(step, ctrl, np.clip(i_ctrl, lo, hi), solve_ms))
            acted += 1
        log(f"stopped by signal after {acted} control steps")
        return 0
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
