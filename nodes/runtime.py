"""The node runtime: what every process on the bus shares.

A node has one Zenoh session, one inbox that all its subscriptions feed, a
log, counters published as Diagnostics, a rate-limited log of rejected input
and a liveliness token; :class:`Node` holds them together.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import queue
import re
import signal
import socket
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from spikeloop.messages import Diagnostics, Keys, encode, zenoh_encoding

from . import console
from .options import DEFAULT_LISTEN


# Gossip tries one connection per announcement; when two peers learn of each
# other at once and both dial, both links can be refused and the pair never
# links (the secure test: 3 failures in 32 runs under load).  One side dials: every node we
# configure listens on loopback, so either side can reach the other.
GOSSIP_AUTOCONNECT = {"to_router": "always", "to_peer": "greater-zid"}

# How long a node waits in silence before it says what it reaches the bus through.
HINT_AFTER_S = 5.0

# One try of a client to reach its endpoint: long enough for a TCP or TLS handshake across a lab network.
CLIENT_TRY_MS = 1000


def node_mode(listen: list[str] | None, connect: list[str] | None) -> str:
    """The Zenoh mode of a node given these endpoints (and no config file).

    One --connect and no --listen: a client.  It talks through the one endpoint
    it was told about (a router, or a node that listens), which routes for it.
    As a peer it would also have to be dialled back on the locators gossip hands
    out, a loopback port of its own that no other host can reach, and a router
    does not carry traffic between peers: the two-host recipes never linked.
    Several --connect, or a --listen: a peer, linked to each endpoint itself.
    """
    return "client" if connect and len(connect) == 1 and not listen else "peer"


def zenoh_config(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    mode: str | None = None,
    file: str | None = None,
) -> zenoh.Config:
    """A session's config: `mode` (default: the file's, else peer) with our scouting and endpoint defaults.

    A peer or router listens on DEFAULT_LISTEN unless told otherwise; a client listens on nothing.
    """
    conf = zenoh.Config.from_file(file) if file else zenoh.Config()
    if mode is not None or not file:
        conf.insert_json5("mode", json.dumps(mode or "peer"))
    client = mode_of(conf) == "client"
    if not file:
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/autoconnect_strategy", json.dumps(GOSSIP_AUTOCONNECT))
    if listen or not (file or client):
        conf.insert_json5("listen/endpoints", json.dumps(list(listen or [DEFAULT_LISTEN])))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if client:
        # A client's session opens only once linked.  Each open is one bounded try and
        # open_session retries, so that a signal is seen between tries and the node can say
        # what it waits for.
        conf.insert_json5("connect/timeout_ms", json.dumps(CLIENT_TRY_MS))
    return conf


def zenoh_reason(exc: Exception) -> str:
    """A Zenoh error as one line, without the Rust source locations it carries."""
    text = " ".join(str(exc).split())
    if "Address already in use" in text:
        return "address already in use"
    return re.sub(r" at /\S+:\d+:?\d*\.?\]?", "", text).strip() or type(exc).__name__


def mode_of(conf: zenoh.Config) -> str:
    return json.loads(conf.get_json("mode")) or "peer"


def endpoints(conf: zenoh.Config, which: str) -> list[str]:
    """A config's listen or connect endpoints (a per-mode value read for the config's mode)."""
    value = json.loads(conf.get_json(f"{which}/endpoints") or "[]")
    if isinstance(value, dict):
        value = value.get(mode_of(conf), [])
    return list(value or [])


BLOCK_CLOSE = "transport/link/tx/queue/congestion_control/block/wait_before_close"  # in microseconds


def session_config(args: argparse.Namespace, mode: str | None = None, node: str | None = None,
                   block_close_s: float | None = None) -> zenoh.Config:
    """A node's config from its options; without a config file the mode follows the endpoints (node_mode).
    `block_close_s` caps how long a put (BLOCK) waits on a link that takes nothing before Zenoh closes
    that link.  A file Zenoh refuses ends the process with a one-line error."""
    if mode is None and not args.zenoh_config:
        mode = node_mode(args.listen, args.connect)
    try:
        conf = zenoh_config(args.listen, args.connect, mode=mode, file=args.zenoh_config)
        if block_close_s is not None:
            us = min(int(block_close_s * 1e6), int(json.loads(conf.get_json(BLOCK_CLOSE))))
            conf.insert_json5(BLOCK_CLOSE, json.dumps(max(1, us)))
        return conf
    except zenoh.ZError as exc:
        tag = f"[{node}] " if node else ""
        raise SystemExit(f"{tag}error: cannot open the Zenoh session (--zenoh-config {args.zenoh_config}): {zenoh_reason(exc)}") from None


def open_session(
    args: argparse.Namespace, conf: zenoh.Config, node: str | None = None, stop: threading.Event | None = None
) -> zenoh.Session:
    """The node's session; a config or endpoint Zenoh refuses ends the process with a one-line error.

    A client retries its endpoint until the node's --wait-timeout (60 s where
    it has none), saying once after HINT_AFTER_S that nothing answers there yet.
    """
    tag = f"[{node}] " if node else ""
    try:
        if mode_of(conf) == "client":
            return _open_client(conf, args, tag, Log(node or "spikeloop"), stop)
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        where = [f"--listen {' '.join(args.listen)}"] if args.listen else []
        where += [f"--zenoh-config {args.zenoh_config}"] if args.zenoh_config else []
        raise SystemExit(f"{tag}error: cannot open the Zenoh session ({', '.join(where) or 'defaults'}): {zenoh_reason(exc)}") from None


REACH = "a router, or a node started with --listen, must be up there, reachable from this host and accept this node"


def _open_client(conf: zenoh.Config, args: argparse.Namespace, tag: str, log: "Log", stop: threading.Event | None) -> zenoh.Session:
    where = ", ".join(endpoints(conf, "connect")) or "no endpoint"
    wait_s = float(getattr(args, "wait_timeout", None) or 60.0)
    start, hinted = time.monotonic(), False
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            reason = zenoh_reason(exc)
            if "Unable to connect" not in reason:
                raise SystemExit(f"{tag}error: cannot open the Zenoh session (a client of {where}): {reason}") from None
        if stop is not None and stop.is_set():
            log(f"stopped by signal before {where} answered")
            raise SystemExit(128 + (signalled() or signal.SIGINT))
        waited = time.monotonic() - start
        if waited >= wait_s:
            raise SystemExit(f"{tag}error: nothing answered on {where} within {wait_s:g} s ({REACH})")
        if not hinted and waited >= HINT_AFTER_S:
            hinted = True
            log(f"warning: nothing answers on {where} yet ({REACH}); trying for up to {wait_s:g} s")
        (stop.wait if stop is not None else time.sleep)(0.2)


class Log:
    """One-line messages on stderr, tagged with the node name, through the `logging` module.

    A message says its level: "error: ..." and "warning: ..." are logged as
    such, everything else as info (hidden by -q).
    """

    def __init__(self, node: str):
        self.node = str(node)
        self.logger = console.logger(self.node)

    def __call__(self, msg: str) -> None:
        self.logger.log(console.level_of(msg), f"[{self.node}] {msg}")

    def debug(self, msg: str) -> None:
        self.logger.debug(f"[{self.node}] {msg}")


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


# Per command (reset_signals, before each): the signal stop_on_signals caught, and whether the
# node's run had reached its end (mark_finished).
_SIGNALLED: list[int] = []
_FINISHED: list[bool] = []


def signalled() -> int | None:
    """The first SIGINT / SIGTERM a stop_on_signals handler caught in this process before the node's
    run reached its end (mark_finished), or None."""
    return _SIGNALLED[0] if _SIGNALLED and not _FINISHED else None


def reset_signals() -> None:
    """Forget what an earlier command of this process caught (options.run_verb, before each command)."""
    _SIGNALLED.clear()
    _FINISHED.clear()


def mark_finished() -> None:
    """The node's run is over (the plant's summary is out, the recorder saw the end): a signal after
    this, while it lingers, stops nothing that was not done."""
    if not _SIGNALLED:
        _FINISHED.append(True)


class _SignalEvent(threading.Event):
    """An Event that a signal handler may set while the thread it interrupts is inside this same
    Event's set() or wait(): its condition's lock is re-entrant.  With a plain Event a second
    signal landing in the first one's handler waits for a lock its own thread holds, for ever
    (measured: 6 of 10 routers given a burst of SIGINT/SIGTERM never exited)."""

    def __init__(self):
        super().__init__()
        self._cond = threading.Condition(threading.RLock())


def stop_on_signals(on_stop=None) -> threading.Event:
    """SIGINT / SIGTERM / SIGHUP set the returned event (and call `on_stop`); the node's loop ends, and the
    command exits 128 + the signal's number (130, 143) where it would have exited 0 (options.run_verb)."""
    stop = _SignalEvent()

    def handler(signum, frame):  # noqa: ARG001
        if stop.is_set():  # a further signal: the first one is being handled
            return
        _SIGNALLED.append(signum)
        stop.set()
        if on_stop is not None:
            on_stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    # a closed terminal or a lost ssh session: the node still ends its run cleanly (recording
    # finished); under nohup (SIGHUP ignored) it runs on, as asked
    if hasattr(signal, "SIGHUP") and signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN:
        signal.signal(signal.SIGHUP, handler)
    # `kill -USR1 <pid>`: every thread's Python stack on stderr (a node that stopped stepping says where)
    if hasattr(signal, "SIGUSR1"):
        try:
            faulthandler.register(signal.SIGUSR1, all_threads=True, chain=False)
        except (AttributeError, ValueError, OSError):  # stderr without a file descriptor (in-process, captured)
            pass
    return stop


def alive_tokens(session: zenoh.Session, keys: Keys, node: str = "") -> list[tuple[str, str]]:
    """(node, run id) of every liveliness token on the prefix (of `node` only, when given)."""
    key = keys.alive_any(node) if node else keys.alive_all
    found = (keys.parse_alive(str(r.ok.key_expr)) for r in session.liveliness().get(key, timeout=1.0) if r.ok is not None)
    return [t for t in found if t is not None]


class Tokens:
    """The run ids of one node's liveliness tokens on the prefix, as a liveliness subscriber (present
    ones included) sees them: tokens are pushed to it, where a one-shot query can miss them."""

    def __init__(self, session: zenoh.Session, keys: Keys, node: str):
        self.keys = keys
        self._alive: set[str] = set()
        self._gone: set[str] = set()
        self._cond = threading.Condition()
        self.sub = session.liveliness().declare_subscriber(keys.alive_any(node), self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        parsed = self.keys.parse_alive(str(sample.key_expr))
        if parsed is None:
            return
        with self._cond:
            (self._alive.add if sample.kind == zenoh.SampleKind.PUT else self._alive.discard)(parsed[1])
            (self._gone.discard if sample.kind == zenoh.SampleKind.PUT else self._gone.add)(parsed[1])
            self._cond.notify_all()

    def present(self, run_id: str, wait_s: float) -> bool:
        """Whether run `run_id`'s token is there, waiting up to `wait_s` for it to show (not once it went)."""
        with self._cond:
            self._cond.wait_for(lambda: run_id in self._alive or run_id in self._gone, wait_s)
            return run_id in self._alive

    def runs(self, wait_s: float = 0.0) -> set[str]:
        """The runs whose token is there, waiting up to `wait_s` for a first one to show."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self._alive), wait_s)
            return set(self._alive)


def wait_for_tokens(
    session: zenoh.Session, keys: Keys, nodes: list[str], timeout_s: float, stop: threading.Event | None = None,
    run_id: str = "", hint=None,
) -> list[str]:
    """Wait until every named node's liveliness token of run `run_id` is present; returns those still missing.
    `hint` (Node.hint) is called while they are."""
    deadline = time.monotonic() + timeout_s
    missing = list(nodes)
    while missing and time.monotonic() < deadline and not (stop and stop.is_set()):
        alive = {n for n, run in alive_tokens(session, keys) if run == run_id}
        missing = [n for n in nodes if n not in alive]
        if missing:
            if hint is not None:
                hint()
            time.sleep(0.05)
    return missing


def prefix_hint(session: zenoh.Session, keys: Keys) -> str:
    """For a node that waited in vain for others: the nodes alive under other prefixes, or that there are none."""
    others: dict[str, list[str]] = {}
    try:
        replies = session.liveliness().get("**/alive/**", timeout=1.0)
        for r in replies:
            if r.ok:
                prefix, _, name = str(r.ok.key_expr).rpartition("/alive/")
                if prefix != keys.prefix:
                    others.setdefault(prefix, []).append(name.split("/", 1)[0])  # the node, not its run id
    except zenoh.ZError:  # a secure profile's access rules may not let it look beyond its prefix
        return ""
    if not others:
        return f" (no node is alive under another prefix either: are they started, connected here, with --prefix {keys.prefix}?)"
    seen = "; ".join(f"{', '.join(sorted(names))} under {prefix}" for prefix, names in sorted(others.items()))
    return f" (alive under other prefixes: {seen}; the nodes of one run need one --prefix, here {keys.prefix})"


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
        # queue.Queue, not SimpleQueue: the plant waits on it with timeouts of a
        # fraction of a microsecond, and SimpleQueue.get (CPython 3.11) can turn
        # a deadline that passed while it took its lock into a wait without
        # end: a real-time plant stopped stepping, parked in that call.
        self.queue: queue.Queue[Received] = queue.Queue()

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

    def __init__(self, session: zenoh.Session, key: str, cls: type, express: bool = False, run=lambda: ""):
        self.session, self.key, self.run = session, key, run
        self.pub = session.declare_publisher(
            key, encoding=zenoh_encoding(cls), congestion_control=zenoh.CongestionControl.BLOCK, express=express
        )

    def put(self, msg: Any) -> None:
        """Publish `msg`, stamped with the run of the node that sends it (unless it names one)."""
        if not msg.run_id:
            msg.run_id = self.run()
        self.pub.put(encode(msg), timestamp=self.session.new_timestamp())

    @property
    def matched(self) -> bool:
        return self.pub.matching_status.matching


class Counters:
    """A node's named counters, published as Diagnostics when they change (at most every `every_s`)."""

    def __init__(self, node: str, out: "Out | None" = None, every_s: float = 0.5, start: tuple[str, ...] = ()):
        self.node, self.out, self.every_s = node, out, every_s
        # Counters named in `start` exist from the beginning, so a recording shows "0 late" rather than nothing.
        self.counts: dict[str, int] = dict.fromkeys(start, 0)
        self.dirty = False
        self.sent_at = 0.0

    def count(self, name: str, notify: bool = True) -> int:
        """Bump a counter; `notify=False` for routine counts that need no Diagnostics of their own."""
        n = self.counts[name] = self.counts.get(name, 0) + 1
        self.dirty |= notify
        return n

    def message(self, step: int, time_ms: float):
        names = sorted(self.counts)
        return Diagnostics(int(step), float(time_ms), self.node, names, np.array([self.counts[n] for n in names], dtype=np.uint64))

    def due_in(self) -> float | None:
        """Seconds until a change is due to go out; None when nothing changed."""
        if not self.dirty or self.out is None:
            return None
        return max(0.0, self.sent_at + self.every_s - time.monotonic())

    def maybe_publish(self, step: int, time_ms: float, force: bool = False) -> None:
        now = time.monotonic()
        if self.out is not None and (force or (self.dirty and now - self.sent_at >= self.every_s)):
            self.out.put(self.message(step, time_ms))
            self.dirty, self.sent_at = False, now


# Tag of the message a signal puts into the inbox: a node blocked on its inbox wakes at once.
STOP = "stop"


class Node:
    """One process on the bus: its session, keys, log, inbox, counters, rejections and liveliness.

    Subscriptions, queryables and tokens declared through the node live as
    long as it does.  Iterating over the node yields what arrives, a STOP
    message on SIGINT / SIGTERM, and None every `tick_s` when given, while
    the node's counters go out as Diagnostics on their own schedule::

        with Node(NodeName.RECORDER, args) as node:
            node.subscribe(node.keys.all, "data")
            for m in node.events(tick_s=0.1):
                ...
    """

    def __init__(self, name: str, args: argparse.Namespace, *, prefix: str | None = None, mode: str | None = None,
                 counters_every_s: float = 0.5, counters_start: tuple[str, ...] = (), block_close_s: float | None = None):
        self.name, self.args = str(name), args
        self.keys = Keys(prefix or args.prefix)
        self.log = Log(self.name)
        self.inbox = Inbox()
        self.stop = stop_on_signals(self._wake_on_stop)
        self.conf = session_config(args, mode, self.name, block_close_s)
        self.session = open_session(args, self.conf, node=self.name, stop=self.stop)
        self._held: list[Any] = []
        self.counters = Counters(self.name, self.publisher(self.keys.diagnostics_of(self.name), Diagnostics),
                                 every_s=counters_every_s, start=counters_start)
        self.rejections = RejectLog(self.log)
        self.step: int | None = None  # where the node is: stamps its log lines and Diagnostics
        self.time_ms = 0.0
        # The run this node belongs to: minted by the plant, taken from its RunInfo by the others.
        # Everything it publishes carries it; a sample of another run is foreign (see foreign()).
        self.run_id = ""
        self._foreign_runs: set[str] = set()

    def _wake_on_stop(self) -> None:
        # Called in a signal handler, which may interrupt this thread inside the
        # inbox's own lock: the stop message is put from another thread.
        msg = Received(STOP, "", b"", "", None, time.time_ns(), None)
        threading.Thread(target=self.inbox.queue.put, args=(msg,), name="stop", daemon=True).start()

    # -- declarations, held as long as the node ------------------------------

    def subscribe(self, key: str, tag: str) -> None:
        self._held.append(self.inbox.subscribe(self.session, key, tag))

    def watch(self, key: str, tag: str) -> None:
        self._held.append(self.inbox.watch(self.session, key, tag))

    def hold(self, declared: Any) -> Any:
        """Keep something declared on the session (e.g. a subscriber with its own handler) as long as the node."""
        self._held.append(declared)
        return declared

    def serve(self, key: str, handler) -> None:
        self._held.append(self.session.declare_queryable(key, handler))

    def declare_alive(self, name: str | None = None) -> None:
        """The liveliness token others wait for (this node's, or `name`'s for a stand-in), bound to the
        node's run: declare it only once ready for what they send."""
        self._held.append(self.session.liveliness().declare_token(self.keys.alive(name or self.name, self.run_id)))

    def publisher(self, key: str, cls: type, express: bool = False) -> "Out":
        return Out(self.session, key, cls, express=express, run=lambda: self.run_id)

    def foreign(self, key: str, run_id: str, what: str = "samples") -> bool:
        """Whether `run_id` (a sample's, or a token's) is another run than this node's: such input is
        counted (foreign_run) and never used, and each other run is logged once."""
        if run_id == self.run_id:
            return False
        self.count("foreign_run")
        if run_id not in self._foreign_runs:
            self._foreign_runs.add(run_id)
            self.log(f"ignoring {what} of another run ({run_id or 'no run id'}) on {key}: this node belongs to run "
                     f"{self.run_id}; a second plant on prefix {self.keys.prefix}?")
        return True

    # -- what a wait that takes long says ---------------------------------------

    def reach(self) -> str:
        """How this node's session reaches the bus: its endpoints, what it is linked to now, its prefix."""
        info = self.session.info
        routers, peers = len(info.routers_zid()), len(info.peers_zid())
        connect, listen = ", ".join(endpoints(self.conf, "connect")), ", ".join(endpoints(self.conf, "listen"))
        on = f"prefix {self.keys.prefix}"
        if mode_of(self.conf) == "client":
            through = "a router" if routers else "a node listening there" if peers else "nothing yet"
            return f"this node reaches the bus only through {connect} ({through}), {on}: the others must be linked there too"
        text = f"this node listens on {listen or 'nothing'}" + (f" and connects to {connect}" if connect else "")
        text += f", linked to {routers} router(s) and {peers} peer(s), {on}"
        if routers and not peers:
            # how the two-host recipes failed when every node was a peer: gossip named loopback ports
            text += "; a router carries no traffic between peers: give a node one --connect and no --listen to make it the router's client"
        return text

    def hint(self, waiting: str):
        """A callable for a wait's loop: once HINT_AFTER_S have passed, it logs `waiting` and how the node reaches the bus."""
        due, said = time.monotonic() + HINT_AFTER_S, []

        def maybe() -> None:
            if not said and time.monotonic() >= due:
                said.append(True)
                self.log(f"{waiting} after {HINT_AFTER_S:g} s; {self.reach()}")

        return maybe

    # -- bookkeeping -----------------------------------------------------------

    def count(self, name: str, notify: bool = True) -> int:
        return self.counters.count(name, notify)

    def reject(self, key: str, reason: str, msg_step: int | None = None) -> None:
        """Count a rejected input and log it (rate limited)."""
        self.counters.count(f"rejected.{reason}")
        self.rejections.note(key, reason, self.step, msg_step)

    def publish_counters(self, force: bool = False) -> None:
        self.counters.maybe_publish(self.step or 0, self.time_ms, force=force)

    # -- the loop --------------------------------------------------------------

    def get(self, timeout: float | None) -> "Received | None":
        """The next message within `timeout` s (None: wait), publishing counters when they are due."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            due = self.counters.due_in()
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            wait = left if due is None else due if left is None else min(due, left)
            m = self.inbox.get(wait)
            self.publish_counters()
            if m is not None or (left is not None and time.monotonic() >= deadline):
                return m

    def events(self, tick_s: float | None = None):
        """Messages as they arrive (a STOP message after a signal); None every `tick_s` without one."""
        while True:
            yield self.get(tick_s)

    __iter__ = events

    def drain(self) -> list["Received"]:
        """Everything already waiting, without blocking."""
        return self.inbox.drain()

    def close(self) -> None:
        """Close the session, and with it everything the node declared (again: nothing).

        Not undeclared one by one first: a token undeclared before the session
        closes can overtake the node's last puts still queued, and a peer would
        see the node go away before its last message.
        """
        if self.session is None:
            return
        session, self.session = self.session, None
        try:
            session.close()
        except zenoh.ZError as exc:  # a link to a host gone from the network cannot be flushed
            self.log(f"warning: the Zenoh session did not close cleanly: {zenoh_reason(exc)}")
        self._held.clear()

    def __enter__(self) -> "Node":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
