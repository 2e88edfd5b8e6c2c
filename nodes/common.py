"""What every node shares: command-line options, the Zenoh session, logging, signals.

Nodes are Zenoh peers listening on loopback only, with multicast scouting off,
unless told otherwise (``--listen`` / ``--connect`` / ``--zenoh-config``).
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import sys
import threading
import time
from typing import Any

import zenoh

from messages import DEFAULT_PREFIX, Keys

# Loopback, ephemeral port: a node reachable only from this machine.
DEFAULT_LISTEN = "tcp/127.0.0.1:0"


def add_common_args(parser: argparse.ArgumentParser, *, config: bool = True) -> None:
    """Options every node takes; `config=False` for nodes that take it from the plant."""
    if config:
        parser.add_argument("--config", default="paper-n15", help="preset name or TOML file (default paper-n15)")
        parser.add_argument("--seed", type=int, default=0, help="network and initial-current seed (default 0)")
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
