"""`spikeloop replay REC.mcap`: republish a recording on Zenoh.

Samples go out in log-time order with their recorded spacing scaled by
1/--rate (or back to back with --as-fast-as-possible), with the recorded
bytes and encodings, under the recorded prefix or the one given by --prefix.
Publishing waits until every topic has a matching subscriber (or the nodes
named by --wait-for are alive) so nothing is lost at start, and uses BLOCK
congestion control so a fast replay drops nothing.

``--replace plant`` makes the recording stand in for the plant in front of a
live controller: it serves the recorded RunInfo on the plant's queryable,
feeds the recorded potentials step by step, waits for the controller's
currents for each control step (lock-step), and compares them with the
recorded ones: a regression check for controller changes.

--start / --end select by time since the first recorded sample, in ms of
recording (wall) time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np
import zenoh

from spikeloop import messages
from spikeloop.messages import (BY_SCHEMA_NAME, RUN_METADATA, RUN_OVER, Currents, DecodeError, Event, EventKind, Keys,
                                NodeName, Potentials, RunInfo)
from spikeloop.messages import decode, encode, new_run_id
from spikeloop import config as sl_config

from . import options, runtime
from spikeloop.tools.recording import Record, RecordingError, RecordingReader, open_recording

NODE = NodeName.REPLAY


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="an MCAP file written by spikeloop recorder")
    speed = p.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=options.positive_arg, default=None, metavar="R", help="speed factor (default 1: as recorded)")
    speed.add_argument("--as-fast-as-possible", action="store_true", help="no pauses between samples")
    p.add_argument("--loop", action="store_true", help="start over at the end, until interrupted")
    p.add_argument("--topics", nargs="+", default=None, metavar="KEY",
                   help="only these keys (full, or relative to the recorded prefix, e.g. plant/potentials)")
    p.add_argument("--start", type=options.nonnegative_arg, default=None, metavar="MS",
                   help="skip samples before this time: ms since the first recorded sample, by the recording's "
                        "log time (wall time), not the run's time_ms")
    p.add_argument("--end", type=options.nonnegative_arg, default=None, metavar="MS",
                   help="stop before this time (ms since the first recorded sample, as --start)")
    p.add_argument("--wait-for", action="append", default=[], metavar="NODE",
                   help="wait for this node's liveliness token instead of matching subscribers (repeatable)")
    p.add_argument("--no-wait", action="store_true", help="start at once, subscribers or not")
    p.add_argument("--linger", type=options.nonnegative_arg, default=0.5, metavar="S",
                   help="keep the session open this long after the last sample so queued ones get out (default 0.5)")
    p.add_argument("--replace", choices=("plant",), default=None, help="stand in for a node against live ones")
    p.add_argument("--controller", default=None, metavar="NAME", help="--replace plant: serve controller.name=NAME")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="--replace plant: override a field of the served config (repeatable)")
    p.add_argument("--spawn-controller", action="store_true",
                   help="--replace plant: start `python -m spikeloop.nodes.controller` connected to this replay")
    p.add_argument("--step-timeout", type=options.positive_arg, default=300.0, metavar="S",
                   help="--replace plant: how long to wait for the currents of one step (default 300)")
    p.add_argument("--strict", action="store_true",
                   help="--replace plant: exit 1 when any currents differ or any control step goes uncompared")
    p.add_argument("--json", action="store_true", help="--replace plant: print the comparison as JSON")
    options.add_common_args(p, config=False)
    options.add_wait_timeout(p, default=10.0)
    # None: the recorded prefix
    p.set_defaults(prefix=None)


def check_args(args: argparse.Namespace) -> str | None:
    if args.replace is None and (args.controller or args.overrides or args.spawn_controller or args.strict):
        return "--controller, --set, --spawn-controller and --strict need --replace plant"
    if args.replace is not None:
        # the recording stands in for the plant in lock-step, step by step, from its start
        given = [flag for flag, on in (("--rate", args.rate is not None), ("--as-fast-as-possible", args.as_fast_as_possible),
                                       ("--loop", args.loop), ("--topics", args.topics), ("--start", args.start is not None),
                                       ("--end", args.end is not None), ("--wait-for", args.wait_for),
                                       ("--no-wait", args.no_wait)) if on]
        if given:
            return f"{', '.join(given)}: not with --replace plant, which feeds the whole recording in lock-step"
    if args.start is not None and args.end is not None and args.start >= args.end:
        return f"--start {args.start:g} must be before --end {args.end:g} (ms of recording time)"
    if args.controller is not None:
        from spikeloop import controllers

        if args.controller not in controllers.names():
            return f"--controller {args.controller}: unknown; known: {', '.join(controllers.names())}"
    return None


def rewrite_prefix(topic: str, old: str, new: str) -> str:
    if topic == old or topic.startswith(old + "/"):
        return new + topic[len(old) :]
    return topic


def recorded_fingerprint(rec: RecordingReader) -> str:
    try:
        return rec.run().fingerprint
    except RecordingError:
        return ""


def recorded_prefix(rec: RecordingReader) -> str | None:
    try:
        return rec.run().prefix
    except RecordingError:
        return None


def select(rec: RecordingReader, args: argparse.Namespace) -> list[Record]:
    if not rec.records:
        return []
    base = rec.records[0].log_time
    prefix = recorded_prefix(rec)
    wanted = None
    if args.topics:
        wanted = set(args.topics) | ({Keys(prefix).under(t) for t in args.topics} if prefix else set())
    out = []
    for r in rec.records:
        t_ms = (r.log_time - base) / 1e6
        if wanted is not None and r.topic not in wanted:
            continue
        if args.start is not None and t_ms < args.start:
            continue
        if args.end is not None and t_ms >= args.end:
            continue
        out.append(r)
    return out


_ENCODINGS: dict[tuple[str | None, str], zenoh.Encoding] = {}


def zenoh_encoding_of(r: Record) -> zenoh.Encoding:
    """What the sample carried on Zenoh: CDR tagged with the schema, or the raw encoding string."""
    key = (r.schema_name, r.encoding)
    enc = _ENCODINGS.get(key)
    if enc is None:
        if r.schema_name in BY_SCHEMA_NAME and r.encoding == messages.ENCODING:
            enc = messages.zenoh_encoding(BY_SCHEMA_NAME[r.schema_name])
        elif r.schema_name and r.encoding == messages.ENCODING:
            enc = zenoh.Encoding.APPLICATION_CDR.with_schema(r.schema_name)
        else:
            enc = zenoh.Encoding(r.encoding)
        _ENCODINGS[key] = enc
    return enc


def invalid_keys(keys: list[str]) -> list[str]:
    """The distinct keys Zenoh would refuse to publish on, in order (a ROS topic such as /foo is one)."""
    bad: dict[str, None] = {}
    for key in dict.fromkeys(keys):
        try:
            ke = zenoh.KeyExpr(key)
        except zenoh.ZError:
            bad[key] = None
            continue
        if str(ke) != key or "*" in key:
            bad[key] = None
    return list(bad)


class Publishers:
    def __init__(self, session: zenoh.Session):
        self.session = session
        self.pubs: dict[str, zenoh.Publisher] = {}

    def get(self, key: str) -> zenoh.Publisher:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
            )
        return pub

    def unmatched(self) -> list[str]:
        return [k for k, p in self.pubs.items() if not p.matching_status.matching]


def wait_for_subscribers(node: runtime.Node, pubs: Publishers) -> None:
    args, stop = node.args, node.stop
    if args.no_wait:
        return
    if args.wait_for:
        missing = runtime.wait_for_tokens(node.session, node.keys, args.wait_for, args.wait_timeout, stop)
        if missing:
            node.log(f"warning: no liveliness token of {', '.join(missing)} after {args.wait_timeout:g} s; replaying anyway")
        return
    deadline = time.monotonic() + args.wait_timeout
    while pubs.unmatched() and time.monotonic() < deadline and not stop.is_set():
        stop.wait(0.02)
    missing = pubs.unmatched()
    if missing:
        node.log(f"warning: no subscriber for {', '.join(missing)} after {args.wait_timeout:g} s; replaying anyway")


def restamp(r: Record, run_id: str) -> bytes:
    """The recorded sample as the replay publishes it: a spikeloop message under the replay's own run
    id (so no live node takes it for its run's); anything else byte for byte as recorded."""
    try:
        msg = r.decode()
    except DecodeError:
        return r.data
    if msg is None:
        return r.data
    msg.run_id = run_id
    return encode(msg)


# How long a replay looks for a live plant's token before it publishes on a prefix.
LIVE_WAIT_S = 0.5


def live_run(node: runtime.Node) -> str | None:
    """Why this prefix is taken: a live plant announces a run on it (its token), or None."""
    plants = runtime.Tokens(node.session, node.keys, NodeName.PLANT)
    try:  # pushed tokens and a query: either may be the one that sees the plant first
        found = plants.runs(LIVE_WAIT_S) | {run for _, run in runtime.alive_tokens(node.session, node.keys, NodeName.PLANT)}
    finally:
        plants.sub.undeclare()
    if not found:
        return None
    runs = ", ".join(sorted(run or "no run id" for run in found))
    return (f"a live run is on prefix {node.keys.prefix} (plant of run {runs}): replaying into it would mix a "
            "recording into that run; give another --prefix")


def send(plan: list[Record], payloads: list[bytes], pub_of: list, encodings: list, args: argparse.Namespace,
         stop: threading.Event) -> tuple[int, int]:
    """Publish the plan with its recorded timing (scaled by --rate), once or in a loop; (samples, rounds)."""
    scale = 0.0 if args.as_fast_as_possible else 1.0 / (args.rate or 1.0)
    base = plan[0].log_time
    sent, rounds = 0, 0
    while not stop.is_set():
        t0 = time.monotonic()
        for r, data, pub, enc in zip(plan, payloads, pub_of, encodings):
            if scale:
                delay = t0 + (r.log_time - base) * 1e-9 * scale - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
            elif stop.is_set():
                break
            pub.put(data, encoding=enc)
            sent += 1
        rounds += 1
        if not args.loop:
            break
    return sent, rounds


def replay(rec: RecordingReader, args: argparse.Namespace) -> int:
    log = runtime.Log(NODE)
    if args.topics:
        prefix = recorded_prefix(rec)
        recorded = {ch.topic for ch in rec.channels.values()}
        absent = [t for t in args.topics if t not in recorded and not (prefix and Keys(prefix).under(t) in recorded)]
        if absent:
            log(f"error: --topics {' '.join(absent)}: not in {rec.path} (its topics: {', '.join(sorted(recorded))})")
            return 2
    plan = select(rec, args)
    if not plan:
        if not rec.records:
            log(f"error: nothing to replay: {rec.path} holds no samples")
            return 1
        span = (rec.records[-1].log_time - rec.records[0].log_time) / 1e6
        log(f"error: nothing to replay: no samples selected between --start {args.start or 0:g} and --end "
            f"{'(none)' if args.end is None else f'{args.end:g}'} ms; the recording spans 0-{span:g} ms")
        return 2
    old = recorded_prefix(rec)
    new = args.prefix or old or messages.DEFAULT_PREFIX
    out_keys = [rewrite_prefix(r.topic, old, new) if old else r.topic for r in plan]
    bad = invalid_keys(out_keys)
    if bad:
        log(f"error: {rec.path}: {', '.join(repr(key) for key in bad)} "
            f"{'is not a Zenoh key' if len(bad) == 1 else 'are not Zenoh keys'} (no leading or trailing '/', "
            "no empty chunk, no '*', '$', '?' or '#'); choose others with --topics")
        return 2
    encodings = [zenoh_encoding_of(r) for r in plan]
    with runtime.Node(NODE, args, prefix=new) as node:
        if (why := live_run(node)) is not None:
            log(f"error: {why}")
            return 2
        node.run_id = new_run_id(recorded_fingerprint(rec))
        payloads = [restamp(r, node.run_id) for r in plan]
        pubs = Publishers(node.session)
        pub_of = [pubs.get(key) for key in out_keys]
        node.declare_alive()
        wait_for_subscribers(node, pubs)
        # again: a plant linked to this session only while it waited (gossip) is found now
        if (why := live_run(node)) is not None:
            log(f"error: {why}")
            return 2
        t_begin = time.monotonic()
        sent, rounds = send(plan, payloads, pub_of, encodings, args, node.stop)
        wall = time.monotonic() - t_begin
        log(f"replayed {sent} samples on {len(pubs.pubs)} keys in {wall:.3f} s ({rounds} round(s), prefix {new}, "
            f"as run {node.run_id})")
        if args.linger > 0:
            time.sleep(args.linger)
        return 0


# --- --replace plant ------------------------------------------------------------


def served_runinfo(rec: RecordingReader, args: argparse.Namespace) -> RunInfo:
    """The recorded RunInfo, with --controller / --set applied to its config."""
    meta = rec.run()
    info = None
    for r, msg in rec.decoded(Keys(meta.prefix).runinfo, RunInfo):
        info = msg
        break
    if info is None:
        md = rec.metadata.get(RUN_METADATA, {})
        info = RunInfo(md.get("config_json", meta.config.to_json()), md.get("network_json", ""),
                       meta.fingerprint, meta.seed, meta.version)
    # The replaying plant waits for Currents at every step (it has no executor of its own): a real-time
    # recording whose controller published plans is replayed on the Currents path.
    sets = (["clock.executor=controller"] + list(args.overrides)
            + ([f"controller.name={args.controller}"] if args.controller else []))
    data = json.loads(info.config_json)
    for text in sets:
        (sec, key), value = sl_config.parse_override(text)
        data.setdefault(sec, {})[key] = value
    cfg = sl_config.from_dict(data)
    return RunInfo(cfg.to_json(), info.network_json, info.fingerprint, info.seed, info.version,
                   new_run_id(info.fingerprint))


STOPPED_BY_SIGNAL = "stopped by signal"


def compare(recorded: dict[int, Currents], live: dict[int, Currents], k0: int, steps: list[int],
            n_steps: int) -> dict[str, Any]:
    """The live currents against the recorded ones over `steps` (the plant steps the recording
    has potentials of); a step the live controller did not answer is missing, one whose recorded
    currents were lost (a truncated recording) unrecorded, and a control step of the run's
    n_steps without recorded potentials absent: none counts as differing."""
    identical, max_abs, first, differing, missing, unrecorded = 0, 0.0, None, [], [], []
    for s in steps:
        a, b = recorded.get(s), live.get(s)
        if b is None:
            missing.append(s - k0)
            continue
        if a is None:
            unrecorded.append(s - k0)
            continue
        same_neurons = np.array_equal(a.neurons, b.neurons)
        if same_neurons and np.array_equal(a.amplitude, b.amplitude):
            identical += 1
            continue
        differing.append(s - k0)
        first = s - k0 if first is None else first
        if same_neurons:
            max_abs = max(max_abs, float(np.max(np.abs(a.amplitude - b.amplitude))))
        else:
            max_abs = float("inf")
    rec_ms = [recorded[s].solve_ms for s in steps if s in recorded]
    live_ms = [live[s].solve_ms for s in steps if s in live]
    return {
        "steps_recorded": len(steps),
        "absent_steps": sorted(set(range(n_steps)) - {s - k0 for s in steps}),
        "steps_compared": len(steps) - len(missing) - len(unrecorded),
        "identical": identical,
        "differing": len(differing),
        "differing_steps": differing,
        "missing_steps": missing,
        "unrecorded_steps": unrecorded,
        "max_abs_diff": max_abs,
        "first_differing_step": first,
        "recorded_solve_ms_mean": float(np.mean(rec_ms)) if rec_ms else None,
        "live_solve_ms_mean": float(np.mean(live_ms)) if live_ms else None,
    }


def plant_feed(rec: RecordingReader, recorded_keys: Keys) -> list[tuple[Record, Any]]:
    """Everything the plant sent, in order (its events decoded); the controller's own samples come live."""
    plant_topics = {recorded_keys.potentials, recorded_keys.applied, recorded_keys.diagnostics, recorded_keys.runinfo}
    feed: list[tuple[Record, Any]] = []
    for r in rec.records:
        if r.topic in plant_topics:
            feed.append((r, None))
        elif r.topic == recorded_keys.events and r.schema_name == Event.SCHEMA_NAME:
            try:
                ev = r.decode()
            except DecodeError:
                continue
            if ev.node == NodeName.PLANT:
                feed.append((r, ev))
    return feed


def spawn_controller(node: runtime.Node, listen: list[str]) -> subprocess.Popen:
    args = node.args
    cmd = [sys.executable, "-m", "spikeloop.nodes.controller", "--prefix", node.keys.prefix]
    for ep in listen:
        cmd += ["--connect", ep]
    if args.zenoh_config:
        cmd += ["--zenoh-config", args.zenoh_config]
    node.log(f"starting {' '.join(cmd)}")
    return subprocess.Popen(cmd)


def controller_ready(node: runtime.Node, pot_pub) -> bool:
    """Whether a controller's token and its potentials subscriber showed up within --wait-timeout."""
    args, stop = node.args, node.stop
    missing = runtime.wait_for_tokens(node.session, node.keys, [NodeName.CONTROLLER], args.wait_timeout, stop,
                                      run_id=node.run_id)
    deadline = time.monotonic() + args.wait_timeout
    while not pot_pub.matching_status.matching and time.monotonic() < deadline and not stop.is_set():
        stop.wait(0.02)
    return not missing and pot_pub.matching_status.matching


def recorded_steps(feed, recorded_keys: Keys) -> list[int]:
    """The plant steps whose potentials the recording holds (initialisation included), in order, once each."""
    steps = []
    for r, _ev in feed:
        if r.topic == recorded_keys.potentials and r.schema_name == Potentials.SCHEMA_NAME:
            try:
                steps.append(int(r.decode().step))
            except DecodeError:
                continue
    return list(dict.fromkeys(steps))


def end_without_plant(node: runtime.Node, pubs: Publishers, steps: list[int], k0: int, dt: float) -> None:
    """A recording cut before the plant's end event (killed, then recovered): the replayed plant
    ends the run with a stopped event of its own, after the last recorded step (`steps`, as
    recorded_steps), so that the controller exits as it would at the end of a run."""
    last = max(steps, default=-1)
    step = last + 1
    node.log(f"the recording ends at plant step {last} without the plant's end event (cut short): "
             "the replayed plant stops the run there")
    ev = Event(step, (step - k0) * dt, NodeName.PLANT, EventKind.STOPPED, "replay: the recording ends here", node.run_id)
    pubs.get(node.keys.events).put(encode(ev), encoding=messages.zenoh_encoding(Event))


def feed_lockstep(node: runtime.Node, feed, pubs: Publishers, recorded_keys: Keys, info_bytes: bytes, k0: int, n_steps: int,
                  live: dict[int, Currents]) -> str | None:
    """Publish the recorded plant samples, waiting at each control step for the live currents; why it stopped."""
    old, new = recorded_keys.prefix, node.keys.prefix
    for r, _ev in feed:
        if node.stop.is_set():
            return STOPPED_BY_SIGNAL
        data = info_bytes if r.topic == recorded_keys.runinfo else restamp(r, node.run_id)
        pubs.get(rewrite_prefix(r.topic, old, new)).put(data, encoding=zenoh_encoding_of(r))
        if r.topic != recorded_keys.potentials or r.schema_name != Potentials.SCHEMA_NAME:
            continue
        try:
            step = int(r.decode().step)
        except DecodeError:
            continue
        if k0 <= step < k0 + n_steps and (failure := _await_currents(node, live, step, node.args.step_timeout)):
            return failure
    return None


def replace_plant(rec: RecordingReader, args: argparse.Namespace) -> int:
    meta = rec.run()
    k0, n_steps = meta.config.init.steps, meta.config.n_steps
    recorded_keys = Keys(meta.prefix)
    info = served_runinfo(rec, args)
    info_bytes = encode(info)
    recorded = {int(m.step): m for _, m in rec.decoded(recorded_keys.currents, Currents)}
    compared_with = "currents"
    if not recorded:  # its controller published plans: compare with what the plant applied from them
        recorded = {int(m.step): m for _, m in rec.decoded(recorded_keys.applied, Currents) if int(m.step) >= k0}
        compared_with = "applied"
    feed = plant_feed(rec, recorded_keys)
    steps = recorded_steps(feed, recorded_keys)
    cut_short = not any(ev is not None and ev.kind in RUN_OVER for _, ev in feed)  # no end event: killed, recovered
    listen = list(args.listen)
    if args.spawn_controller and not listen and not args.zenoh_config:
        listen = args.listen = [f"tcp/127.0.0.1:{runtime.free_port()}"]
    child, live, failure, wall = None, {}, None, 0.0
    with runtime.Node(NODE, args, prefix=args.prefix or meta.prefix) as node:
        keys = node.keys
        if (why := live_run(node)) is not None:
            node.log(f"error: {why}")
            return 2
        node.run_id = info.run_id
        try:
            node.subscribe(keys.currents, "currents")
            node.watch(keys.alive(NodeName.CONTROLLER, info.run_id), "controller")
            node.serve(keys.runinfo, lambda q: q.reply(keys.runinfo, info_bytes, encoding=messages.zenoh_encoding(RunInfo)))
            pubs = Publishers(node.session)
            for r, _ in feed:
                pubs.get(rewrite_prefix(r.topic, recorded_keys.prefix, keys.prefix))
            node.declare_alive(NodeName.PLANT)
            node.declare_alive()
            if args.spawn_controller:
                child = spawn_controller(node, listen)
            else:
                node.log(f"waiting for a controller on {keys.alive(NodeName.CONTROLLER, info.run_id)} (up to {args.wait_timeout:g} s)")
            if not controller_ready(node, pubs.get(keys.potentials)):
                if node.stop.is_set():
                    node.log("stopped by signal while waiting for a controller")
                    return 130
                node.log(f"error: no controller within {args.wait_timeout:g} s")
                return 1
            node.log(f"feeding {len(feed)} recorded plant samples, lock-step over {n_steps} control steps")
            t0 = time.monotonic()
            failure = feed_lockstep(node, feed, pubs, recorded_keys, info_bytes, k0, n_steps, live)
            wall = time.monotonic() - t0
            if failure is None and cut_short:
                end_without_plant(node, pubs, steps, k0, meta.config.neuron.dt)
            if child is None and failure is None:
                # the end event must reach the controller before this session (and the plant's
                # token) goes: a controller that sees the plant vanish first fails its run
                failure = _await_controller_gone(node, END_GRACE_S)
            if child is not None and failure is None:
                try:
                    child.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    failure = "the spawned controller did not exit after the end event"
        finally:
            if child is not None and child.poll() is None:
                child.terminate()
                try:
                    child.wait(timeout=10)
                except subprocess.TimeoutExpired:  # still starting up (a loaded machine): it must not outlive us
                    child.kill()
                    child.wait()
    result = compare(recorded, live, k0, [s for s in steps if k0 <= s < k0 + n_steps], n_steps)
    result["cut_short"] = cut_short
    result["compared_with"] = compared_with
    return report_comparison(args, info, result, n_steps, wall, failure, child)


def report_comparison(args, info: RunInfo, result: dict[str, Any], n_steps: int, wall: float, failure: str | None,
                      child) -> int:
    result["wall_s"] = wall
    result["controller"] = json.loads(info.config_json)["controller"]["name"]
    result["failure"] = failure
    if child is not None:
        result["controller_exit"] = child.returncode
    print(json.dumps(result, indent=2) if args.json else render_comparison(result, n_steps))
    if failure == STOPPED_BY_SIGNAL:
        return 130
    if failure:
        return 1
    incomplete = result["missing_steps"] or result["unrecorded_steps"] or result["absent_steps"]
    return 1 if args.strict and (result["differing"] or incomplete or not result["steps_compared"]) else 0


END_GRACE_S = 10.0


def _await_controller_gone(node: runtime.Node, timeout: float) -> str | None:
    """Wait until the controller's token goes away (it took the end of the run), at most `timeout`
    s; STOPPED_BY_SIGNAL where a signal came first.  A controller still there after it is told,
    not failed: it may be a long-lived one that outlives runs."""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        m = node.get(left)
        if node.stop.is_set() or (m is not None and m.tag == runtime.STOP):
            return STOPPED_BY_SIGNAL
        if m is not None and m.tag == "controller" and m.kind == zenoh.SampleKind.DELETE:
            return None
    node.log(f"the controller is still there {timeout:g} s after the end of the run; leaving it")
    return None


def _await_currents(node: runtime.Node, live: dict[int, Currents], step: int, timeout: float) -> str | None:
    deadline = time.monotonic() + timeout
    while step not in live:
        left = deadline - time.monotonic()
        if left <= 0:
            return f"no currents for step {step} within {timeout:g} s"
        m = node.get(left)
        if node.stop.is_set() or (m is not None and m.tag == runtime.STOP):
            return STOPPED_BY_SIGNAL
        if m is None:
            continue
        if m.tag == "controller":
            if m.kind == zenoh.SampleKind.DELETE:
                return f"the controller went away while step {step} was pending"
            continue
        try:
            cur = decode(m.payload, Currents, encoding=m.encoding)
        except DecodeError:
            continue
        if not node.foreign(m.key, cur.run_id, "currents"):
            live.setdefault(int(cur.step), cur)
    return None


def render_comparison(r: dict[str, Any], n_steps: int) -> str:
    lines = [
        f"controller {r['controller']}: {r['steps_compared']}/{n_steps} control steps compared, "
        f"{r['identical']} identical, {r['differing']} differing, max |diff| {r['max_abs_diff']:.6g}"
    ]
    if r.get("absent_steps"):
        why = "cut short" if r.get("cut_short") else "the others never recorded"
        lines.append(f"the recording holds the potentials of {r['steps_recorded']} of the {n_steps} control steps "
                     f"({why}): none for k={r['absent_steps'][:20]}")
    if r.get("compared_with") == "applied":
        lines.append("(the recording holds no Currents, its controller published plans: compared with the "
                     "currents its plant applied)")
    if r["first_differing_step"] is not None:
        lines.append(f"first differing step: k={r['first_differing_step']} (steps {r['differing_steps'][:20]})")
    if r["missing_steps"]:
        lines.append(f"no live currents for k={r['missing_steps'][:20]}")
    if r.get("unrecorded_steps"):
        lines.append(f"no recorded currents to compare with for k={r['unrecorded_steps'][:20]} (lost from the recording)")
    if r["recorded_solve_ms_mean"] is not None and r["live_solve_ms_mean"] is not None:
        lines.append(f"solve time per step: recorded {r['recorded_solve_ms_mean']:.3f} ms, live {r['live_solve_ms_mean']:.3f} ms")
    if r["failure"]:
        lines.append(f"FAILED: {r['failure']}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    try:
        rec = open_recording(args.recording)
        if rec.truncated:
            runtime.Log(NODE)(f"warning: {rec.path} is {rec.truncated}: replaying the samples before the cut")
        if args.replace == "plant":
            return replace_plant(rec, args)
        return replay(rec, args)
    except (RecordingError, sl_config.ConfigError) as exc:
        runtime.Log(NODE)(f"error: {exc}")
        return 2


if __name__ == "__main__":
    sys.exit(options.script(__name__, "replay"))
