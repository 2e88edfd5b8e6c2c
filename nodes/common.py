"""What every node shares: command-line options, the Zenoh session, logging, signals.

Nodes are Zenoh peers listening on loopback only, with multicast scouting off,
unless told otherwise (``--listen`` / ``--connect`` / ``--zenoh-config``).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import queue
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from spikeloop.messages import DEFAULT_PREFIX, DecodeError, Diagnostics, Keys, RunInfo, decode, encode, zenoh_encoding

try:
    VERSION = importlib.metadata.version("spikeloop")
except importlib.metadata.PackageNotFoundError:  # running from a plain checkout
    VERSION = "0+unknown"

# Loopback, ephemeral port: a node reachable only from this machine.
DEFAULT_LISTEN = "tcp/127.0.0.1:0"


def add_common_args(parser: argparse.ArgumentParser, *, config: bool = True, explicit: bool = False) -> None:
    """Options every node takes; `config=False` for nodes that take no config at all.

    `explicit=True` is for nodes that take the run from the plant: --config and
    --seed then default to None, so that only values the user actually gave
    are checked against the plant's.
    """
    if config:
        parser.add_argument(
            "--config", default=None if explicit else "paper-n15",
            help="preset name or TOML file" + (" (checked against the plant's)" if explicit else " (default paper-n15)"),
        )
        parser.add_argument(
            "--seed", type=int, default=None if explicit else 0,
            help="network and initial-current seed" + (" (checked against the plant's)" if explicit else " (default 0)"),
        )
        parser.add_argument(
            "--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
            help="override a TOML field, e.g. --set synapse.model=hard (repeatable)",
        )
        parser.add_argument("--t-end", type=float, default=None, metavar="MS", help="run length (task.t_e) in ms")
    parser.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key-expression prefix (default {DEFAULT_PREFIX})")
    parser.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT",
        help=f"Zenoh endpoint to listen on (repeatable; default {DEFAULT_LISTEN})",
    )
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to connect to")
    parser.add_argument("--zenoh-config", default=None, metavar="FILE", help="a Zenoh JSON5 config file (secure profile)")


def overrides(args: argparse.Namespace) -> list[str]:
    """The --set list with --t-end folded in."""
    out = list(getattr(args, "overrides", []) or [])
    if getattr(args, "t_end", None) is not None:
        out.append(f"task.t_e={float(args.t_end)}")
    return out


def zenoh_config(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    mode: str = "peer",
    file: str | None = None,
) -> zenoh.Config:
    conf = zenoh.Config.from_file(file) if file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if not file:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if listen or not file:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen or [DEFAULT_LISTEN])))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def open_session(args: argparse.Namespace, mode: str = "peer") -> zenoh.Session:
    return zenoh.open(zenoh_config(args.listen, args.connect, mode=mode, file=args.zenoh_config))


def keys(args: argparse.Namespace) -> Keys:
    return Keys(args.prefix)


class Log:
    """One-line messages on stderr, tagged with the node name."""

    def __init__(self, node: str):
        self.node = node

    def __call__(self, msg: str) -> None:
        print(f"[{self.node}] {msg}", file=sys.stderr, flush=True)


class RejectLog:
    """One line per rejected input, without letting a flood of them flood the log.

    The first `burst` of each reason are logged; after that at most one line
    per reason every `every_s`, saying how many were only counted meanwhile.
    The node's counters count every one.
    """

    def __init__(self, log: "Log", burst: int = 10, every_s: float = 5.0):
        self.log, self.burst, self.every_s = log, burst, every_s
        self.seen: dict[str, int] = {}
        self.logged: dict[str, tuple[int, float]] = {}  # reason -> (count, monotonic time) at its last line

    def note(self, key: str, reason: str, step: int | None, msg_step: int | None = None) -> bool:
        """Count one rejection; returns whether it was logged."""
        n = self.seen[reason] = self.seen.get(reason, 0) + 1
        now = time.monotonic()
        at = "" if step is None else f" at step {step}"
        about = "" if msg_step is None else f" (message for step {msg_step})"
        if n <= self.burst:
            more = f"; further {reason} rejections at most every {self.every_s:g} s" if n == self.burst else ""
        else:
            last_n, last_t = self.logged[reason]
            if now - last_t < self.every_s:
                return False
            more = f"; {n - last_n - 1} more since the last line, counted"
        self.logged[reason] = (n, now)
        self.log(f"rejected input on {key}{at}: {reason}{about}{more}")
        return True


def stop_on_signals() -> threading.Event:
    """SIGINT / SIGTERM set the returned event; the node's loop checks it and exits 0."""
    stop = threading.Event()

    def handler(signum, frame):  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def wait_for_tokens(
    session: zenoh.Session, k: Keys, nodes: list[str], timeout_s: float, stop: threading.Event | None = None
) -> list[str]:
    """Wait until every named node's liveliness token is present; returns those still missing."""
    deadline = time.monotonic() + timeout_s
    missing = list(nodes)
    while missing and time.monotonic() < deadline and not (stop and stop.is_set()):
        alive = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in session.liveliness().get(k.alive_all, timeout=1.0) if r.ok}
        missing = [n for n in nodes if n not in alive]
        if missing:
            time.sleep(0.05)
    return missing


def free_port() -> int:
    """A TCP port free on loopback right now (for tests and the launcher)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sample_time_ns(sample: Any) -> int | None:
    """The sender's timestamp of a Zenoh sample in ns since the epoch, if it has one."""
    ts = sample.timestamp
    if ts is None:
        return None
    return int(ts.get_time().timestamp() * 1e9)


def add_wait_timeout(parser: argparse.ArgumentParser, default: float = 60.0) -> None:
    parser.add_argument(
        "--wait-timeout", type=float, default=default, metavar="S",
        help=f"how long to wait for the other nodes at start-up (default {default:g} s)",
    )


@dataclass(frozen=True)
class Received:
    """What a node's loop gets from its inbox: one sample, copied out of Zenoh."""

    tag: str
    key: str
    payload: bytes
    encoding: str
    kind: zenoh.SampleKind
    recv_ns: int  # time.time_ns() when it arrived
    sent_ns: int | None  # the sender's timestamp, if it had one


class Inbox:
    """One queue that every subscription of a node feeds.

    The callbacks only copy the sample and tag it, so all of a node's logic
    lives in its single loop over `get()`; a sample's bytes are taken in the
    callback because Zenoh may reuse its buffers once the callback returns.
    """

    def __init__(self) -> None:
        self.queue: queue.SimpleQueue[Received] = queue.SimpleQueue()

    def callback(self, tag: str):
        def put(sample: zenoh.Sample) -> None:
            self.queue.put(
                Received(
                    tag, str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding),
                    sample.kind, time.time_ns(), sample_time_ns(sample),
                )
            )

        return put

    def subscribe(self, session: zenoh.Session, key: str, tag: str):
        return session.declare_subscriber(key, self.callback(tag))

    def watch(self, session: zenoh.Session, key: str, tag: str):
        """Liveliness of `key` (PUT when a token appears, DELETE when it goes), present ones included."""
        return session.liveliness().declare_subscriber(key, self.callback(tag), history=True)

    def drain(self) -> list[Received]:
        """Everything already waiting, without blocking."""
        out = []
        while True:
            try:
                out.append(self.queue.get_nowait())
            except queue.Empty:
                return out

    def get(self, timeout: float | None) -> Received | None:
        try:
            return self.queue.get(timeout=timeout) if timeout is None or timeout > 0 else self.queue.get_nowait()
        except queue.Empty:
            return None


class Out:
    """A publisher of one message type, stamped with the session's clock.

    BLOCK rather than Zenoh's default DROP: every message here is something the
    recorder must keep and the loop must not lose.
    """

    def __init__(self, session: zenoh.Session, key: str, cls: type, express: bool = False):
        self.session, self.key = session, key
        self.pub = session.declare_publisher(
            key, encoding=zenoh_encoding(cls), congestion_control=zenoh.CongestionControl.BLOCK, express=express
        )

    def put(self, msg: Any) -> None:
        self.pub.put(encode(msg), timestamp=self.session.new_timestamp())

    @property
    def matched(self) -> bool:
        return bool(self.pub.matching_status)


def runinfo_problem(info: RunInfo) -> str | None:
    """Why a decoded RunInfo cannot be what a plant serves (a counter name), or None.

    The bytes decoded, but the JSON inside is anyone's: it must give a valid
    config and a network whose fingerprint is the one claimed.
    """
    from spikeloop import config as cfgmod
    from spikeloop.network import Network, generate

    try:
        cfg = cfgmod.from_json(info.config_json)
    except (cfgmod.ConfigError, ValueError, TypeError, AttributeError):
        return "runinfo_config"
    try:
        net = Network.from_dict(json.loads(info.network_json))
    # Untrusted JSON can break a constructor in any way; every way means the same: not a network.
    except Exception:  # noqa: BLE001
        return "runinfo_network"
    if net.fingerprint() != info.fingerprint:
        return "runinfo_fingerprint"
    nc = cfg.network
    # Sizes first: generating the network of a config claiming millions of neurons is what must not happen.
    if net.n != (len(nc.ctrl) + len(nc.v1) + len(nc.v2) or sum(nc.module_sizes)):
        return "runinfo_mismatch"
    if generate(cfg, int(info.seed)).fingerprint() != info.fingerprint:
        return "runinfo_mismatch"
    return None


def fetch_runinfo(
    session: zenoh.Session, k: Keys, timeout_s: float, stop: threading.Event | None = None, reject=None
) -> RunInfo | None:
    """Ask the plant what it runs, retrying until it answers; None on timeout or stop.

    A reply that is not a valid RunInfo is skipped and passed to
    `reject(key, reason)`, so a stranger answering the query can delay the
    start but not choose the run.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not (stop and stop.is_set()):
        for reply in session.get(k.runinfo, timeout=1.0):
            if reply.ok is None:
                continue
            key = str(reply.ok.key_expr)
            try:
                info = decode(reply.ok.payload.to_bytes(), RunInfo, encoding=reply.ok.encoding)
            except DecodeError as exc:
                if reject:
                    reject(key, f"decode_{exc.reason}")
                continue
            problem = runinfo_problem(info)
            if problem is None:
                return info
            if reject:
                reject(key, problem)
        time.sleep(0.1)
    return None


class Counters:
    """A node's named counters, published as Diagnostics when they change (at most every `every_s`)."""

    def __init__(self, node: str, out: "Out | None" = None, every_s: float = 0.5):
        self.node, self.out, self.every_s = node, out, every_s
        self.counts: dict[str, int] = {}
        self.dirty = False
        self.sent_at = 0.0

    def count(self, name: str) -> None:
        self.counts[name] = self.counts.get(name, 0) + 1
        self.dirty = True

    def message(self, step: int, time_ms: float):
        names = sorted(self.counts)
        return Diagnostics(int(step), float(time_ms), self.node, names, np.array([self.counts[n] for n in names], dtype=np.uint64))

    def maybe_publish(self, step: int, time_ms: float, force: bool = False) -> None:
        now = time.monotonic()
        if self.out is not None and (force or (self.dirty and now - self.sent_at >= self.every_s)):
            self.out.put(self.message(step, time_ms))
            self.dirty, self.sent_at = False, now


def check_runinfo(args: argparse.Namespace, info: RunInfo) -> str | None:
    """Why the plant's run is not the one the user asked for with --config/--seed, or None.

    Only the network is compared: it is what a controller or a recording must
    never silently mix up; the rest of the config is taken from the plant.
    """
    if getattr(args, "config", None) is None and getattr(args, "seed", None) is None:
        return None
    from spikeloop import config as cfgmod
    from spikeloop.network import generate

    plant_cfg = cfgmod.from_json(info.config_json)
    cfg = cfgmod.load(args.config, overrides(args)) if args.config is not None else plant_cfg
    seed = args.seed if args.seed is not None else int(info.seed)
    mine = generate(cfg, seed).fingerprint()
    if mine != info.fingerprint:
        return (
            f"network mismatch: --config {args.config or '(plant)'} --seed {seed} gives fingerprint {mine}, "
            f"the plant runs {info.fingerprint} (seed {info.seed}); refusing to join a different network"
        )
    return None


def plant_runinfo(session: zenoh.Session, k: Keys, args: argparse.Namespace, stop, reject, log) -> RunInfo | int:
    """The plant's RunInfo, checked against --config/--seed; or the exit status when there is none."""
    log(f"asking the plant on {k.runinfo} (up to {args.wait_timeout:g} s)")
    info = fetch_runinfo(session, k, args.wait_timeout, stop, reject)
    if info is None:
        if stop.is_set():
            log("stopped by signal before the plant answered")
            return 0
        log(f"error: no plant answered on {k.runinfo} within {args.wait_timeout:g} s")
        return 1
    from spikeloop.config import ConfigError

    try:
        problem = check_runinfo(args, info)
    except ConfigError as exc:
        problem = str(exc)
    if problem:
        log(f"error: {problem}")
        return 1
    return info

