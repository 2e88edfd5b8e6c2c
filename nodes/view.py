"""`spikeloop view [REC.mcap]`: watch the loop live in Foxglove, over its WebSocket protocol.

Live (no file): a Zenoh subscriber to ``<prefix>/**`` like the recorder.  Every
sample of one of our types is passed to a Foxglove WebSocket server
(``foxglove-sdk``) on a channel named by its key, with the type's ``ros2msg``
schema text and the CDR payload unchanged, so Foxglove decodes it as it
decodes a recording.  Channels are advertised as their keys first appear;
nodes may come and go.  The viewer never makes the loop wait: samples land in
a bounded ring (the oldest dropped when the forwarder lags) and the server's
per-client queue drops the oldest message when a client reads too slowly.

With a recording: its messages are served the same way with their original
spacing (``--rate`` scales it), starting when the first client subscribes.

Needs the optional dependency: ``pip install 'spikeloop[view]'``.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

from spikeloop.messages import BY_SCHEMA_NAME, DEFAULT_PREFIX, NodeName, Currents, Diagnostics, Event, Keys, Plan, Potentials, RunInfo
from spikeloop.messages import schema_from_encoding, schema_record

from . import options, runtime

NODE = NodeName.VIEW
# Samples the forwarder may lag behind before the oldest are dropped: about 0.3 s of a paper-n30 run.
RING = 1024
INSTALL_HINT = "it needs the foxglove-sdk package: pip install 'spikeloop[view]'"


class Bridge:
    """Foxglove channels, created on first sight of a topic and schema (used from one thread).

    Keyed by both, as the recorder keys its MCAP channels: a stranger's sample of
    another type on one of our keys must not reach clients under our schema.
    """

    def __init__(self, foxglove, context) -> None:
        self.fg, self.context = foxglove, context
        self.channels: dict[tuple[str, str], object] = {}
        self.skipped: set[str] = set()
        self.forwarded = 0

    def channel(self, topic: str, schema_name: str | None):
        ch = self.channels.get((topic, schema_name))
        if ch is not None:
            return ch
        cls = BY_SCHEMA_NAME.get(schema_name or "")
        if cls is None:
            return None
        name, enc, data = schema_record(cls)
        ch = self.channels[(topic, name)] = self.fg.Channel(
            topic, schema=self.fg.Schema(name=name, encoding=enc, data=data), message_encoding="cdr", context=self.context,
        )
        return ch

    def forward(self, topic: str, schema_name: str | None, data: bytes, log_ns: int) -> bool:
        ch = self.channel(topic, schema_name)
        if ch is None:
            # Foxglove cannot decode a sample without one of our schemas: not shown.
            self.skipped.add(topic)
            return False
        ch.log(data, log_time=log_ns)
        self.forwarded += 1
        return True


class FirstSubscriber:
    """Server listener: `event` is set once any client subscribes to any channel.

    A client subscribes channel by channel (Foxglove one message at a time, others
    in one burst); `settled` waits for the subscriptions after the first to come in,
    so that playback does not start before them and lose the first samples (the
    recording's one RunInfo, say)."""

    SETTLE_S = 0.3  # quiet after the latest subscription
    SETTLE_MAX_S = 2.0  # after the first, at most

    def __init__(self) -> None:
        self.event = threading.Event()
        self.channels = 0  # set once they are advertised; all subscribed: no need to wait
        self.subscribed: set[int] = set()
        self.first = self.latest = 0.0
        self.lock = threading.Lock()

    def on_subscribe(self, client, channel) -> None:  # noqa: ARG002
        with self.lock:
            self.latest = time.monotonic()
            self.first = self.first or self.latest
            self.subscribed.add(int(channel.id))
        self.event.set()

    def on_unsubscribe(self, client, channel) -> None:  # noqa: ARG002
        """The server calls it on every unsubscribe and disconnect: nothing to do, but it must exist."""

    def settled(self, stop: threading.Event) -> None:
        while not stop.is_set():
            with self.lock:
                now = time.monotonic()
                done = ((self.channels and len(self.subscribed) >= self.channels)
                        or now - self.latest >= self.SETTLE_S or now - self.first >= self.SETTLE_MAX_S)
            if done:
                return
            stop.wait(0.02)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", nargs="?", type=Path, default=None, help="serve this MCAP file instead of the live bus")
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key-expression prefix (default {DEFAULT_PREFIX})")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to connect to")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help=f"Zenoh endpoint to listen on (default {options.DEFAULT_LISTEN})")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="a Zenoh JSON5 config file")
    p.add_argument("--host", default="127.0.0.1", help="WebSocket address (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0 picks a free one)")
    p.add_argument("--rate", type=options.positive_arg, default=1.0, help="recording playback speed (default 1: as recorded)")


def check_args(args: argparse.Namespace) -> str | None:
    if not 0 <= args.port <= 65535:
        return f"--port {args.port}: not a TCP port"
    try:
        Keys(args.prefix)
    except ValueError as exc:
        return f"--prefix: {exc}"
    return None


def start_server(foxglove, args, listener=None):
    context = foxglove.Context()
    server = foxglove.start_server(
        name="spikeloop", host=args.host, port=args.port, context=context, server_listener=listener,
    )
    return context, server


def serve_live(foxglove, args) -> int:
    import zenoh

    with runtime.Node(NODE, args) as node:
        keys = node.keys
        context, server = start_server(foxglove, args)
        bridge = Bridge(foxglove, context)
        # The contract's own keys are advertised before any client connects: a
        # channel created while a client is connected is advertised to it before
        # the server accepts subscriptions to it ("Unknown channel ID"), and a
        # client that subscribes at once would never receive it.
        for key, cls in ((keys.potentials, Potentials), (keys.currents, Currents), (keys.plans, Plan),
                         (keys.applied, Currents), (keys.diagnostics, Diagnostics), (keys.events, Event),
                         (keys.runinfo, RunInfo), (keys.diagnostics_of(NodeName.CONTROLLER), Diagnostics),
                         (keys.diagnostics_of(NodeName.RECORDER), Diagnostics)):
            bridge.channel(key, cls.SCHEMA_NAME)
        # A ring buffer, not a Python callback: Zenoh's receive path never waits
        # for this process, and when the forwarder falls behind the oldest samples
        # are dropped here instead of pushing back on the publishers (BLOCK).
        sub = node.hold(node.session.declare_subscriber(keys.all, zenoh.handlers.RingChannel(RING)))

        def forward() -> None:
            try:
                while True:
                    sample = sub.recv()
                    if sample.kind == zenoh.SampleKind.PUT:
                        bridge.forward(str(sample.key_expr), schema_from_encoding(sample.encoding),
                                       sample.payload.to_bytes(), time.time_ns())
            except zenoh.ZError:  # the session closed: the channel ends
                return

        forwarder = threading.Thread(target=forward, name="forward", daemon=True)
        forwarder.start()
        try:
            node.log(f"serving {keys.all} on ws://{args.host}:{server.port} (Foxglove: Open connection -> Foxglove WebSocket)")
            shown: set[str] = set()
            for m in node.events(tick_s=0.5):  # new channels are logged as they appear
                if m is not None and m.tag == runtime.STOP:
                    break
                new = set(bridge.channels) - shown
                for topic, schema in sorted(new):
                    node.log(f"channel {topic} ({schema})")
                shown |= new
            skipped = f"; not shown (no spikeloop schema): {', '.join(sorted(bridge.skipped))}" if bridge.skipped else ""
            node.log(f"stopped: {bridge.forwarded} messages forwarded on {len(bridge.channels)} channels{skipped}")
            return 0
        finally:
            node.close()
            forwarder.join(5)
            server.stop()


def serve_recording(foxglove, args, stop: threading.Event, log) -> int:
    from spikeloop.tools.recording import RecordingError, open_recording

    try:
        rec = open_recording(args.recording)
    except RecordingError as exc:
        log(f"error: {exc}")
        return 2
    listener = FirstSubscriber()
    context, server = start_server(foxglove, args, listener)
    bridge = Bridge(foxglove, context)
    try:
        for r in rec.records:
            bridge.channel(r.topic, r.schema_name)
        listener.channels = len(bridge.channels)
        log(f"serving {args.recording} ({len(rec.records)} messages) on ws://{args.host}:{server.port}; "
            "playback starts when a client subscribes")
        while not listener.event.wait(0.2):
            if stop.is_set():
                return 0
        listener.settled(stop)
        if not rec.records:
            log("the recording holds no messages")
        t0_rec, t0 = (rec.records[0].log_time if rec.records else 0), time.monotonic()
        for r in rec.records:
            due = t0 + (r.log_time - t0_rec) / 1e9 / args.rate
            if stop.wait(max(0.0, due - time.monotonic())):
                break
            bridge.forward(r.topic, r.schema_name, r.data, r.log_time)
        skipped = f" ({', '.join(sorted(bridge.skipped))} not shown: no spikeloop schema)" if bridge.skipped else ""
        log(f"played {bridge.forwarded} messages{skipped}; serving until Ctrl-C")
        stop.wait()
        return 0
    finally:
        server.stop()


def main(args: argparse.Namespace) -> int:
    log = runtime.Log(NODE)
    try:
        import foxglove
    except ImportError:
        print(f"spikeloop view: {INSTALL_HINT}", file=sys.stderr)
        return 2
    try:
        if args.recording is not None:
            return serve_recording(foxglove, args, runtime.stop_on_signals(), log)
        return serve_live(foxglove, args)
    except RuntimeError as exc:
        # foxglove-sdk reports a port already in use (and the like) as RuntimeError
        log(f"error: cannot serve on {args.host}:{args.port}: {exc}")
        return 1


if __name__ == "__main__":
    sys.exit(options.script(__name__, "view"))
