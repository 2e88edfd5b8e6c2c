"""What every node shares: command-line options, the Zenoh session, logging, signals.

Nodes are Zenoh peers listening on loopback only, with multicast scouting off,
unless told otherwise (``--listen`` / ``--connect`` / ``--zenoh-config``).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import queue
import re
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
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


# Zenoh accepts `tcp/127.0.0.1:notaport` as a connect endpoint and then only
# retries it forever, so endpoints with a port are checked here.
_PORTED = ("tcp", "udp", "tls", "quic", "ws")
_ENDPOINT = re.compile(r"^(?P<proto>[A-Za-z0-9_-]+)/(?P<addr>[^?#]+)(?:[?#].*)?$")


def endpoint(text: str) -> str:
    """argparse type of --listen / --connect: `<protocol>/<address>`, a port 0..65535 where there is one."""
    m = _ENDPOINT.match(text)
    if not m:
        raise argparse.ArgumentTypeError(f"invalid endpoint {text!r}: expected <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    if m["proto"] in _PORTED:
        host, sep, port = m["addr"].rpartition(":")
        if not sep or not host or not port.isdigit() or int(port) > 65535:
            raise argparse.ArgumentTypeError(
                f"invalid endpoint {text!r}: {m['proto']}/ needs HOST:PORT with a port in 0..65535"
            )
    return text


def existing_file(text: str) -> str:
    """argparse type of an input file that must be there (--zenoh-config)."""
    if not Path(text).is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return text


def seed_arg(text: str) -> int:
    """argparse type of --seed: numpy seeds are integers >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def prefix_arg(text: str) -> str:
    """argparse type of --prefix: a key expression spikeloop can put its keys under."""
    try:
        Keys(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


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
            "--seed", type=seed_arg, default=None if explicit else 0,
            help="network and initial-current seed" + (" (checked against the plant's)" if explicit else " (default 0)"),
        )
        parser.add_argument(
            "--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
            help="override a TOML field, e.g. --set synapse.model=hard (repeatable)",
        )
        parser.add_argument("--t-end", type=float, default=None, metavar="MS", help="run length (task.t_e) in ms")
    parser.add_argument("--prefix", type=prefix_arg, default=DEFAULT_PREFIX, help=f"key-expression prefix (default {DEFAULT_PREFIX})")
    parser.add_argument(
        "--listen", action="append", type=endpoint, default=[], metavar="ENDPOINT",
        help=f"Zenoh endpoint to listen on (repeatable; default {DEFAULT_LISTEN})",
    )
    parser.add_argument(
        "--connect", action="append", type=endpoint, default=[], metavar="ENDPOINT", help="Zenoh endpoint to connect to"
    )
    parser.add_argument(
        "--zenoh-config", type=existing_file, default=None, metavar="FILE", help="a Zenoh JSON5 config file (secure profile)"
    )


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


def zenoh_reason(exc: Exception) -> str:
    """A Zenoh error as one line, without the Rust source locations it carries."""
    text = " ".join(str(exc).split())
    if "Address already in use" in text:
        return "address already in use"
    return re.sub(r" at /\S+:\d+:?\d*\.?\]?", "", text).strip() or type(exc).__name__


def open_session(args: argparse.Namespace, mode: str = "peer", node: str | None = None) -> zenoh.Session:
    """The node's session; a config or endpoint Zenoh refuses ends the process with a one-line error."""
    try:
        return zenoh.open(zenoh_config(args.listen, args.connect, mode=mode, file=args.zenoh_config))
    except zenoh.ZError as exc:
        where = [f"--listen {' '.join(args.listen)}"] if args.listen else []
        where += [f"--zenoh-config {args.zenoh_config}"] if args.zenoh_config else []
        tag = f"[{node}] " if node else ""
        raise SystemExit(f"{tag}error: cannot open the Zenoh session ({', '.join(where) or 'defaults'}): {zenoh_reason(exc)}") from None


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


def runinfo_problem(info: RunInfo, regenerate: bool = True) -> str | None:
    """Why a decoded RunInfo cannot be what a plant serves (a counter name), or None.

    The bytes decoded, but the JSON inside is anyone's: it must give a valid
    config and a network whose fingerprint is the one claimed.  `regenerate`
    also draws the network from config and seed (seconds at N = 10,000).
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
    if regenerate and generate(cfg, int(info.seed)).fingerprint() != info.fingerprint:
        return "runinfo_mismatch"
    return None


def runinfo_replies(session: zenoh.Session, k: Keys, timeout_s: float = 1.0) -> list[tuple[str, bytes, str]]:
    """Every answer on the RunInfo key as (key, payload, encoding), one per queryable.

    Not consolidated: Zenoh's default keeps one reply per key, and two plants
    on one prefix answer on the same key.
    """
    return [
        (str(r.ok.key_expr), r.ok.payload.to_bytes(), str(r.ok.encoding))
        for r in session.get(k.runinfo, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE)
        if r.ok is not None
    ]


def other_plant(session: zenoh.Session, k: Keys) -> str | None:
    """The key of a plant's liveliness token already on this prefix, or None."""
    for r in session.liveliness().get(k.alive("plant"), timeout=1.0):
        if r.ok is not None:
            return str(r.ok.key_expr)
    return None


def valid_runinfos(session: zenoh.Session, k: Keys, reject=None) -> list[RunInfo]:
    """One query on the RunInfo key: every answer that is a valid RunInfo (others go to `reject(key, reason)`)."""
    infos = []
    for key, payload, encoding in runinfo_replies(session, k):
        try:
            info = decode(payload, RunInfo, encoding=encoding)
        except DecodeError as exc:
            if reject:
                reject(key, f"decode_{exc.reason}")
            continue
        problem = runinfo_problem(info)
        if problem is None:
            infos.append(info)
        elif reject:
            reject(key, problem)
    return infos


def fetch_runinfos(
    session: zenoh.Session, k: Keys, timeout_s: float, stop: threading.Event | None = None, reject=None
) -> list[RunInfo]:
    """Ask the plant what it runs, retrying until one answers; [] on timeout or stop.

    Every valid answer of the first query that has one is returned: more than
    one means more than one plant on the prefix.  A reply that is not a valid
    RunInfo is skipped and passed to `reject(key, reason)`, so a stranger
    answering the query can delay the start but not choose the run.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not (stop and stop.is_set()):
        infos = valid_runinfos(session, k, reject)
        if infos:
            return infos
        time.sleep(0.1)
    return []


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


# Controller fields the plant enforces (spikeloop.safety): a controller may not widen them on its own.
PLANT_ENFORCED = frozenset({"controller.u_min", "controller.u_max"})


def _own(sec: str, key: str, own: tuple[str, ...]) -> bool:
    return sec in own and f"{sec}.{key}" not in PLANT_ENFORCED


def check_runinfo(args: argparse.Namespace, info: RunInfo, own: tuple[str, ...] = ()) -> str | None:
    """Why the plant's run is not the one the user asked for, or None.

    With --config/--seed the network is compared: it is what a controller or
    a recording must never silently mix up.  Every --set (and --t-end) outside
    the config sections in `own`, which this node applies itself, must
    resolve to the value the plant runs: the rest of the config is taken from
    the plant, and an override that would be dropped is refused instead.
    """
    from spikeloop import config as cfgmod
    from spikeloop.network import generate

    plant_cfg = cfgmod.from_json(info.config_json)
    for text in overrides(args):
        (sec, key), value = cfgmod.parse_override(text)
        if _own(sec, key, own):
            continue
        data = plant_cfg.to_dict()
        data.setdefault(sec, {})[key] = value
        mine, theirs = (getattr(getattr(c, sec), key) for c in (cfgmod.from_dict(data), plant_cfg))
        if mine != theirs:
            who = "enforces" if f"{sec}.{key}" in PLANT_ENFORCED else "sets"
            return f"--set {text}: the plant runs {sec}.{key} = {theirs!r}, and only the plant {who} it"
    if getattr(args, "config", None) is None and getattr(args, "seed", None) is None:
        return None
    cfg = cfgmod.load(args.config, overrides(args)) if args.config is not None else plant_cfg
    seed = args.seed if args.seed is not None else int(info.seed)
    mine = generate(cfg, seed).fingerprint()
    if mine != info.fingerprint:
        return (
            f"network mismatch: --config {args.config or '(plant)'} --seed {seed} gives fingerprint {mine}, "
            f"the plant runs {info.fingerprint} (seed {info.seed}); refusing to join a different network"
        )
    return None


def local_config(args: argparse.Namespace, info: RunInfo, own: tuple[str, ...]):
    """The plant's config with this node's own --set overrides (sections in `own`) applied."""
    from spikeloop import config as cfgmod

    data = cfgmod.from_json(info.config_json).to_dict()
    for text in overrides(args):
        (sec, key), value = cfgmod.parse_override(text)
        if _own(sec, key, own):
            data.setdefault(sec, {})[key] = value
    return cfgmod.from_dict(data)


def plant_runinfo(
    session: zenoh.Session, k: Keys, args: argparse.Namespace, stop, reject, log, own: tuple[str, ...] = ()
) -> RunInfo | int:
    """The plant's RunInfo, checked against --config/--seed/--set; or the exit status when there is none.

    Two plants answering on one prefix is an error: their potentials would
    interleave and this node's currents would reach both.
    """
    log(f"asking the plant on {k.runinfo} (up to {args.wait_timeout:g} s)")
    infos = fetch_runinfos(session, k, args.wait_timeout, stop, reject)
    if not infos:
        if stop.is_set():
            log("stopped by signal before the plant answered")
            return 0
        log(f"error: no plant answered on {k.runinfo} within {args.wait_timeout:g} s")
        return 1
    if len(infos) > 1:
        seeds = ", ".join(f"seed {i.seed} network {i.fingerprint}" for i in infos)
        log(f"error: {len(infos)} plants answer on {k.runinfo} ({seeds}); refusing to proceed: one plant per --prefix")
        return 1
    info = infos[0]
    from spikeloop.config import ConfigError

    try:
        problem = check_runinfo(args, info, own)
    except ConfigError as exc:
        problem = str(exc)
    if problem:
        log(f"error: {problem}")
        return 1
    return info
