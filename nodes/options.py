"""Command-line options shared by the nodes and the tools: argparse types and option groups.

Nodes are Zenoh peers listening on loopback only, with multicast scouting off,
unless told otherwise (``--listen`` / ``--connect`` / ``--zenoh-config``); a
node given one ``--connect`` and no ``--listen`` is a client of that endpoint
(runtime.node_mode).
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path

from spikeloop.messages import DEFAULT_PREFIX, Keys


# Loopback, ephemeral port: a node reachable only from this machine.
DEFAULT_LISTEN = "tcp/127.0.0.1:0"


# Zenoh accepts `tcp/127.0.0.1:notaport` as a connect endpoint and then only
# retries it forever, so endpoints with a port are checked here.
_PORTED = ("tcp", "udp", "tls", "quic", "ws")


_ENDPOINT = re.compile(r"^(?P<proto>[A-Za-z0-9_-]+)/(?P<addr>[^?#]+)(?:[?#].*)?$")


class Parser(argparse.ArgumentParser):
    """argparse, with its errors on one line (argparse prints its usage block above them)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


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
    if Path(text).is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a directory, not a file")
    if not Path(text).is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return text


# A seed travels as RunInfo's uint64.
SEED_LIMIT = 2**64
_DIGITS = re.compile(r"[0-9]+")


def seed_value(text: str) -> int:
    """A network seed: decimal digits (no sign, no '_', ASCII only) for an integer in [0, 2**64); ValueError if not."""
    text = text.strip()
    if not _DIGITS.fullmatch(text) or int(text) >= SEED_LIMIT:
        raise ValueError(f"expected an integer in 0..{SEED_LIMIT - 1}, got {text!r}")
    return int(text)


def seed_arg(text: str) -> int:
    """argparse type of --seed."""
    try:
        return seed_value(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def seed_range(text: str) -> range:
    """'A:B' -> range(A, B), B exclusive and at most 2**64; a single seed A -> range(A, A + 1); ValueError if not."""
    a, sep, b = text.partition(":")
    try:
        lo = seed_value(a)
        hi = (seed_value(b) if b.strip() != str(SEED_LIMIT) else SEED_LIMIT) if sep else lo + 1
    except ValueError:
        raise ValueError(f"expected A:B (0 <= A < B <= 2**64) or one seed A, got {text!r}") from None
    if hi <= lo:
        raise ValueError(f"expected A:B with A < B (B is exclusive), got {text!r}")
    return range(lo, hi)


def seeds_arg(text: str) -> range:
    """argparse type of --seeds."""
    try:
        return seed_range(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _number(text: str, low: float, inclusive: bool, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not math.isfinite(value) or value < low or (value == low and not inclusive):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text}")
    return value


def positive_arg(text: str) -> float:
    """argparse type of a timeout or a rate: a finite number > 0."""
    return _number(text, 0.0, False, "a number > 0")


def nonnegative_arg(text: str) -> float:
    """argparse type of a time that may be 0: a finite number >= 0."""
    return _number(text, 0.0, True, "a number >= 0")


def _integer(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {value}")
    return value


def count_arg(text: str) -> int:
    """argparse type of a count that may be 0."""
    return _integer(text, 0)


def positive_int(text: str) -> int:
    """argparse type of a count that must be at least 1 (sizes, steps, repetitions)."""
    return _integer(text, 1)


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
        "--connect", action="append", type=endpoint, default=[], metavar="ENDPOINT",
        help="Zenoh endpoint to connect to (repeatable; one and no --listen: this node is a client of it)",
    )
    parser.add_argument(
        "--zenoh-config", type=existing_file, default=None, metavar="FILE", help="a Zenoh JSON5 config file (secure profile)"
    )


def add_wait_timeout(parser: argparse.ArgumentParser, default: float = 60.0) -> None:
    parser.add_argument(
        "--wait-timeout", type=positive_arg, default=default, metavar="S",
        help=f"how long to wait for the other nodes at start-up (default {default:g} s)",
    )


def overrides(args: argparse.Namespace) -> list[str]:
    """The --set list with --t-end folded in."""
    out = list(getattr(args, "overrides", []) or [])
    if getattr(args, "t_end", None) is not None:
        out.append(f"task.t_e={float(args.t_end)}")
    return out


def first_paragraph(doc: str | None) -> str:
    return (doc or "").strip().split("\n\n")[0].strip()


def add_command(module, parser: argparse.ArgumentParser) -> None:
    """A command's own options, and the ones every command takes (-v / -q)."""
    from . import console

    module.add_arguments(parser)
    console.add_verbosity(parser)


def run_verb(module, parser: argparse.ArgumentParser, argv: list[str]) -> int:
    """Parse `argv` with the command's parser, check, set up the console, and run `module.main`."""
    from . import console

    args = parser.parse_args(argv)
    check = getattr(module, "check_args", None)
    problem = check(args) if check else None
    if problem:
        parser.error(problem)
    console.setup(args.verbosity)
    console.survive_closed_pipe()
    runtime = sys.modules.get("spikeloop.nodes.runtime")
    if runtime is not None:
        runtime.reset_signals()
    try:
        rc = int(module.main(args) or 0)
    except KeyboardInterrupt:  # a command without signal handling of its own (evaluate, identify, ...)
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130
    # A node stopped by Ctrl-C or SIGTERM ended cleanly, but not its run: a script
    # (`plant ... && report ...`) must be able to tell.
    runtime = sys.modules.get("spikeloop.nodes.runtime")  # imported by the command, if it is a node
    sig = runtime.signalled() if runtime is not None else None
    return 128 + sig if rc == 0 and sig is not None else rc


def script(module_name: str, command: str) -> int:
    """`python -m spikeloop.nodes.<name>`: the command, without the rest of the tree (how `run` starts nodes)."""
    module = sys.modules[module_name]
    parser = Parser(prog=f"spikeloop {command}", description=first_paragraph(module.__doc__))
    add_command(module, parser)
    return run_verb(module, parser, sys.argv[1:])
