"""`spikeloop router`: a Zenoh router, for nodes on several hosts.

A node given the router as its one --connect (and no --listen) is its Zenoh
client, and the router carries everything between them, whichever host each
runs on.  The router listens on loopback unless told otherwise, and runs until
SIGINT / SIGTERM.
"""

from __future__ import annotations

import argparse
import sys

import zenoh

from spikeloop.messages import NodeName

from . import options, runtime

NODE = NodeName.ROUTER
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", action="append", type=options.endpoint, default=[], metavar="ENDPOINT", help=f"(repeatable; default {DEFAULT_LISTEN})")
    p.add_argument("--connect", action="append", type=options.endpoint, default=[], metavar="ENDPOINT", help="another router to join")
    p.add_argument("--zenoh-config", type=options.existing_file, default=None, metavar="FILE", help="a Zenoh JSON5 config file (secure profile)")


def main(args: argparse.Namespace) -> int:
    log, stop = runtime.Log(NODE), runtime.stop_on_signals()
    listen = args.listen or ([] if args.zenoh_config else [DEFAULT_LISTEN])
    try:
        session = zenoh.open(runtime.zenoh_config(listen, args.connect, mode="router", file=args.zenoh_config))
    except Exception as exc:  # zenoh raises its own ZError, e.g. for a port in use
        log(f"error: cannot start the router on {', '.join(listen) or 'the configured endpoints'}: {runtime.zenoh_reason(exc)}")
        return 1
    try:
        log(f"routing on {', '.join(listen) or 'the configured endpoints'} (zenoh id {session.info.zid()}); Ctrl-C to stop")
        stop.wait()
        log("stopped by signal")
        return 0
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(options.script(__name__, "router"))
