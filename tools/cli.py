"""`spikeloop <command>`: one argparse tree over the nodes and the tools.

Every command is a module with ``add_arguments(parser)`` and ``main(args)``
(and, where options depend on each other, ``check_args(args)``); the tree names
them all, and imports only the one that runs, so that a node on the bus does
not pay for matplotlib or torch it never uses.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from spikeloop import __version__
from spikeloop.nodes import console
from spikeloop.nodes.options import Parser, add_command, first_paragraph, run_verb

COMMANDS = {
    "run": ("spikeloop.tools.run", "launch plant, controller and recorder as separate processes"),
    "plant": ("spikeloop.nodes.plant", "the simulated network (publishes potentials)"),
    "controller": ("spikeloop.nodes.controller", "TDU-MPC controller node (publishes currents)"),
    "recorder": ("spikeloop.nodes.recorder", "record every sample under the prefix to MCAP"),
    "router": ("spikeloop.nodes.router", "a Zenoh router for multi-host setups"),
    "replay": ("spikeloop.nodes.replay", "republish a recording on Zenoh"),
    "view": ("spikeloop.nodes.view", "watch the live bus or a recording in Foxglove (WebSocket)"),
    "evaluate": ("spikeloop.tools.evaluate", "Table I over many seeded networks, in-process"),
    "info": ("spikeloop.tools.info", "summarise a recording"),
    "report": ("spikeloop.tools.report", "Table I, statistics and figures from a recording"),
    "recover": ("spikeloop.tools.recover", "rewrite a truncated recording into a valid MCAP"),
    "identify": ("spikeloop.tools.identify", "a network model from a recording's potentials and currents"),
    "layout": ("spikeloop.tools.layout", "write the Foxglove layout that fits a run's network"),
    "secure-config": ("spikeloop.tools.secure_config", "generate the TLS + ACL secure profile"),
    "bench": ("spikeloop.tools.bench", "speed benchmarks with same-run baselines"),
}


def parser(command: str | None = None) -> tuple[argparse.ArgumentParser, object | None]:
    """The whole tree; only `command`'s options are filled in (its module is imported)."""
    top = Parser(prog="spikeloop", description="Closed-loop control of spiking neuronal networks over Zenoh.")
    top.add_argument("--version", action="store_true", help="print the version and exit")
    sub = top.add_subparsers(dest="command", metavar="<command>", title="commands")
    module = None
    for name, (path, text) in COMMANDS.items():
        p = sub.add_parser(name, help=text, description=text)
        if name == command:
            module = importlib.import_module(path)
            p.description = first_paragraph(module.__doc__) or text
            add_command(module, p)
            chosen = p
    return (top if module is None else chosen), module


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    console.survive_closed_pipe()
    try:
        return dispatch(argv)
    except KeyboardInterrupt:  # Ctrl-C before a command installed its own handling (imports, start-up)
        print(f"spikeloop{' ' + argv[0] if argv and argv[0] in COMMANDS else ''}: interrupted", file=sys.stderr)
        return 130


def dispatch(argv: list[str]) -> int:
    # `spikeloop -v run ...` as well as `spikeloop run -v ...`: leading -v / -q go after the command
    lead = 0
    while lead < len(argv) and argv[lead] in ("-v", "-q", "--verbose", "--quiet"):
        lead += 1
    if lead and lead < len(argv):
        argv = [argv[lead], *argv[:lead], *argv[lead + 1:]]
    if argv[:1] == ["--version"]:
        print(f"spikeloop {__version__}")
        return 0
    command = argv[0] if argv and argv[0] in COMMANDS else None
    if command is None:
        top, _ = parser()
        if not argv or argv[0] in ("-h", "--help", "-v", "-q", "--verbose", "--quiet"):
            top.print_help()
            return 0 if argv else 2
        top.error(f"unknown command {argv[0]!r} (choose from {', '.join(COMMANDS)})")
    p, module = parser(command)
    return run_verb(module, p, argv[1:])


if __name__ == "__main__":
    sys.exit(main())
