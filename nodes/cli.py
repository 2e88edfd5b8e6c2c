"""`spikeloop <command>`: dispatch to the node and tool modules."""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "run": ("spikeloop.nodes.run", "launch plant, controller and recorder as separate processes"),
    "plant": ("spikeloop.nodes.plant", "the simulated network (publishes potentials)"),
    "controller": ("spikeloop.nodes.controller", "TDU-MPC controller node (publishes currents)"),
    "recorder": ("spikeloop.nodes.recorder", "record every sample under the prefix to MCAP"),
    "router": ("spikeloop.nodes.router", "a Zenoh router for multi-host setups"),
    "evaluate": ("spikeloop.nodes.evaluate", "Table I over many seeded networks, in-process"),
    "info": ("spikeloop.nodes.info", "summarise a recording"),
    "replay": ("spikeloop.nodes.replay", "republish a recording on Zenoh"),
    "report": ("spikeloop.nodes.report", "Table I, statistics and figures from a recording"),
    "recover": ("spikeloop.nodes.recover", "rewrite a truncated recording into a valid MCAP"),
    "secure-config": ("spikeloop.nodes.secure_config", "generate the TLS + ACL secure profile"),
    "bench": ("spikeloop.nodes.bench", "speed benchmarks with same-run baselines"),
    "view": ("spikeloop.nodes.view", "watch the live bus or a recording in Foxglove (WebSocket)"),
    "layout": ("spikeloop.nodes.layout", "write the Foxglove layout that fits a run's network"),
}


def usage() -> str:
    lines = ["usage: spikeloop <command> [options]", "       spikeloop --version", "", "commands:"]
    for name, (mod, text) in COMMANDS.items():
        lines.append(f"  {name:<14} {text}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    if argv[0] == "--version":
        from .common import VERSION

        print(f"spikeloop {VERSION}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"spikeloop: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    try:
        mod = importlib.import_module(COMMANDS[name][0])
    except ModuleNotFoundError as exc:
        if exc.name == COMMANDS[name][0]:
            print(f"spikeloop: command {name!r} is not available in this build", file=sys.stderr)
            return 2
        raise
    return int(mod.main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
