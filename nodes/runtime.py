"""The node runtime: what every process on the bus shares.

A node has one Zenoh session, one inbox that all its subscriptions feed, a
log, counters published as Diagnostics, a rate-limited log of rejected input
and a liveliness token; :class:`Node` holds them together.
"""

from __future__ import annotations

import argparse
import json
import queue
import re
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from spikeloop.messages import Diagnostics, Keys, encode, zenoh_encoding

from .options import DEFAULT_LISTEN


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
