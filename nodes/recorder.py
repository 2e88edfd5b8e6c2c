"""`spikeloop recorder --out FILE.mcap`: every sample under the prefix, to MCAP.

Samples are written byte for byte as they arrived, valid or not: one channel
per key expression (topic = the key) and transport encoding.  An encoding that
names a spikeloop schema gets that ros2msg schema and message encoding "cdr";
any other encoding is kept as the channel's message encoding, with no schema.
log_time is when the sample arrived, publish_time the sender's timestamp.

The run itself (resolved config, network, fingerprint, seed) is asked from the
plant and written as metadata "spikeloop.run" plus the attachments
config.json and network.json, so the file alone suffices to re-simulate.

Only the run the recorder joined is written: a valid message of another run
(its run_id: a second plant on the prefix, a replay) is counted as
foreign_run and left out.  A sample that is not a valid message of the schema its encoding names (or
names none) is still recorded, and counted per reason: the counters go out as
Diagnostics on ``<prefix>/recorder/diagnostics``, and so into the file.

The file is written as FILE.mcap.part and renamed to FILE.mcap when it is
finished; an existing FILE.mcap (or FILE.mcap.part) is refused unless
--overwrite is given, and a recording that holds no potentials (no plant
ever stepped) is removed rather than named.  The open chunk is closed at least
every CHUNK_SECONDS, so a recorder killed outright leaves FILE.mcap.part, which
``spikeloop recover FILE.mcap FIXED.mcap`` restores up to about that long
before the kill.  A write that fails (a full disk) ends the recorder with one
line, and what FILE.mcap.part holds up to then is left for recover.  Exit
status: 0 when the plant ends or stops the run, 1 on an error, including a
plant that goes away (liveliness) before its end event (the file is finished
either way) and a write that fails, 2 when FILE.mcap cannot be written at all.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import sys
import time
from pathlib import Path

import zenoh
from mcap.writer import CompressionType, Writer

from spikeloop import __version__
from spikeloop import config as cfgmod
from spikeloop.messages import BY_SCHEMA_NAME, DecodeError, Diagnostics, Event, EventKind, NodeName, Potentials, decode, encode
from spikeloop.messages import MCAP_CHANNEL_METADATA, MCAP_PROFILE, MESSAGE_ENCODING, RUN_METADATA, RUN_OVER
from spikeloop.messages import schema_from_encoding, schema_record, zenoh_encoding

from . import options, runinfo, runtime
from spikeloop.tools.outputs import OVERWRITE_HELP, Output, OutputError

NODE = NodeName.RECORDER
CHUNK_BYTES = 1024 * 1024
# A chunk is only written when it is closed, and a crash loses the open one:
# closing it at least this often bounds the loss to about this much time.
CHUNK_SECONDS = 0.5


class StepTrack:
    """Step continuity of one Potentials channel: the loss the wire cannot report."""

    def __init__(self) -> None:
        self.received = 0
        self.first: int | None = None
        self.last: int | None = None
        self.lost = 0
        self.out_of_order = 0

    def see(self, step: int) -> None:
        self.received += 1
        if self.last is None:
            # Potentials start at step 0: anything before the first one seen is lost.
            self.first, self.lost = step, step
        elif step > self.last:
            self.lost += step - self.last - 1
        else:
            self.out_of_order += 1
            return
        self.last = step

    def as_dict(self) -> dict[str, int | None]:
        return {
            "received": self.received, "first": self.first, "last": self.last,
            "lost": self.lost, "out_of_order": self.out_of_order,
        }


class WriteFailed(Exception):
    """The file could not be written on (a full disk): the recording ends there."""


class RecordingWriter:
    """The file being recorded: NAME.part until it is finished, then NAME if it holds a step."""

    def __init__(self, path: Path, overwrite: bool = False):
        self.path = path
        self.output = Output(path, overwrite, fixed_part=True)
        self.stream = self.output.open()
        self.writer = Writer(self.stream, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self.writer.start(profile=MCAP_PROFILE, library=f"spikeloop {__version__}")
        self.schemas: dict[str, int] = {}
        self.channels: dict[tuple[str, str], int] = {}
        self.sequence: dict[int, int] = {}
        self.tracks: dict[str, StepTrack] = {}
        self.messages = 0
        self.unflushed = 0
        self.flushed_at = time.monotonic()
        self.failed: str | None = None  # why a write failed; nothing is written after it

    @contextlib.contextmanager
    def writing(self):
        try:
            yield
        except OSError as exc:
            self.failed = exc.strerror or str(exc)
            raise WriteFailed(self.failed) from None

    def channel(self, topic: str, encoding: str) -> int:
        cid = self.channels.get((topic, encoding))
        if cid is None:
            name = schema_from_encoding(encoding)
            cls = BY_SCHEMA_NAME.get(name) if name else None
            if cls is not None:
                sid = self.schemas.get(cls.SCHEMA_NAME)
                if sid is None:
                    name, schema_encoding, data = schema_record(cls)
                    sid = self.schemas[cls.SCHEMA_NAME] = self.writer.register_schema(
                        name=name, encoding=schema_encoding, data=data
                    )
                cid = self.writer.register_channel(
                    topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=sid, metadata=MCAP_CHANNEL_METADATA
                )
            else:
                cid = self.writer.register_channel(
                    topic=topic, message_encoding=encoding, schema_id=0, metadata=MCAP_CHANNEL_METADATA
                )
            self.channels[(topic, encoding)] = cid
            self.sequence[cid] = 0
        return cid

    def add(self, topic: str, encoding: str, data: bytes, log_ns: int, pub_ns: int | None,
            run_id: str | None = None) -> tuple[object, str | None]:
        """Record one sample as it came, unless it is a message of a run other than `run_id` (when given):
        returns (the decoded message or None, why it is invalid (FOREIGN: not written) or None)."""
        cls = BY_SCHEMA_NAME.get(schema_from_encoding(encoding) or "")
        msg, bad = None, "encoding"
        if cls is not None:
            try:
                msg, bad = decode(data, cls), None
            except DecodeError as exc:
                bad = f"decode_{exc.reason}"
        if msg is not None and run_id is not None and msg.run_id != run_id:
            return msg, FOREIGN
        with self.writing():
            cid = self.channel(topic, encoding)
            self.sequence[cid] += 1
            self.writer.add_message(
                channel_id=cid, log_time=log_ns, data=data,
                publish_time=pub_ns if pub_ns is not None else log_ns, sequence=self.sequence[cid],
            )
        self.messages += 1
        self.unflushed += 1
        if bad:
            return None, bad
        if cls is Potentials:
            self.tracks.setdefault(topic, StepTrack()).see(int(msg.step))
        return msg, None

    def maybe_flush(self) -> None:
        if self.unflushed and time.monotonic() - self.flushed_at >= CHUNK_SECONDS:
            # Writer.flush() closes the open chunk (compressed, indexed) and
            # writes it out: the time bound on what a crash can lose.
            with self.writing():
                self.writer.flush()
            self.unflushed = 0
            self.flushed_at = time.monotonic()

    def run_info(self, info, prefix: str) -> None:
        now = time.time_ns()
        self.writer.add_metadata(
            name=RUN_METADATA,
            data={
                "config_json": info.config_json,
                "network_json": info.network_json,
                "fingerprint": info.fingerprint,
                "seed": str(info.seed),
                "prefix": prefix,
                "version": info.version,
                "run_id": info.run_id,
                "started_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            },
        )
        for name, text in (("config.json", info.config_json), ("network.json", info.network_json)):
            self.writer.add_attachment(
                create_time=now, log_time=now, name=name, media_type="application/json", data=text.encode("utf-8")
            )

    def finish(self, log) -> bool:
        """Close the file; it takes its name only if it holds a step of the run.  Returns whether it did."""
        if self.failed is None:
            with contextlib.suppress(WriteFailed), self.writing():
                self.writer.finish()
        if not self.tracks:
            # no plant step: nothing a report or replay could use, so no file
            self.output.discard()
            log(f"error: cannot write {self.output.tmp}: {self.failed}; no potentials were recorded, nothing is kept"
                if self.failed else f"no potentials recorded; {self.path} not written")
            return False
        if self.failed is None:
            try:
                with contextlib.suppress(WriteFailed), self.writing():
                    self.output.commit()
            except OutputError as exc:
                log(f"error: {exc}")
                return False
        if self.failed is not None:
            self.output.abandon()
            last = max(t.last for t in self.tracks.values())
            log(f"error: cannot write {self.output.tmp}: {self.failed} (at step {last}); what it holds up to then: "
                f"spikeloop recover {self.path} FIXED.mcap")
            return False
        log(f"wrote {self.path}")
        return True


# Why add() did not write a sample: a valid message of another run.
FOREIGN = "foreign_run"

# On a signal, how long to wait for the plant's last samples and its "stopped" event.
SIGNAL_WAIT_S = 3.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    options.add_common_args(p, explicit=True)
    options.add_wait_timeout(p)
    p.add_argument(
        "--out", required=True, type=Path, metavar="FILE.mcap",
        help="recording to write; until it is finished the data is in FILE.mcap.part",
    )
    p.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    p.add_argument(
        "--wait-for", action="append", default=None, metavar="NODE",
        help="nodes whose liveliness this recorder must see before it declares its own (repeatable; "
        "default: controller; 'none' for a run without one)",
    )
    p.add_argument(
        "--grace", type=options.nonnegative_arg, default=0.5, metavar="S",
        help="keep recording this long after the plant's end, for samples still in flight (default 0.5)",
    )


def main(args: argparse.Namespace) -> int:
    try:
        runinfo.precheck(args)  # before it waits for a plant
    except cfgmod.ConfigError as exc:
        runtime.Log(NODE)(f"error: {exc}")
        return 2
    with runtime.Node(NODE, args) as node:
        try:
            rec = RecordingWriter(args.out, args.overwrite)
        except OutputError as exc:
            node.log(f"error: {exc}")
            return 2
        status = 1
        try:
            status = record_run(node, rec)
        except WriteFailed:
            pass  # status 1: finish() says what failed and what the file kept
        finally:
            if not rec.finish(node.log) and rec.tracks:
                status = 1  # a recording that could not take its name
        return status


def start(node: runtime.Node, rec: "RecordingWriter", plants: runtime.Tokens) -> int | None:
    """Ask the plant for the run and wait for the nodes to record; an exit status if there is no run."""
    args, keys = node.args, node.keys
    node.log(f"recording {keys.all} to {args.out}")
    info = runinfo.plant_runinfo(node.session, keys, args, node.stop, node.reject, node.log,
                                 hint=node.hint(f"no plant has answered on {keys.runinfo}"))
    if isinstance(info, int):
        return info
    node.run_id = info.run_id
    other = runinfo.other_node(node.session, keys, NODE)
    if other:  # two files of one run, each missing what the other's start delayed
        node.log(f"error: a recorder is already running on prefix {keys.prefix} (its liveliness token {other} is "
                 "there); refusing to record a second copy")
        return 1
    if (why := runinfo.plant_of_run_gone(plants, info)) is not None:
        node.log(f"error: {why}")
        return 1
    with rec.writing():
        rec.run_info(info, args.prefix)
    # Seeing the controller's token means its currents reach this session
    # (directly between peers, or through the router or node both are
    # clients of), not only the plant's.  The plant starts on this node's
    # token, so nothing the controller sends is missed.
    need = [n for n in (args.wait_for or [NodeName.CONTROLLER]) if n != "none"]
    if need:
        node.log(f"waiting for {', '.join(need)} (up to {args.wait_timeout:g} s)")
        missing = wait_for_run(node, info, plants, need, node.hint(f"no token of {', '.join(need)} yet"))
        if isinstance(missing, str):
            node.log(f"error: {missing}")
            return 1
        if node.stop.is_set():
            node.log("stopped by signal before the run started; the recording holds no steps")
            return 0
        if missing:
            node.log(f"error: no liveliness token of {', '.join(missing)} within {args.wait_timeout:g} s")
            return 1
    node.declare_alive()
    return None


def wait_for_run(node: runtime.Node, info, plants: runtime.Tokens, need: list[str], hint=None) -> list[str] | str:
    """Wait for the run's nodes named in `need`: those still missing at the timeout, or why the run
    is over already (its plant went away meanwhile: the nodes it waited for would join another run)."""
    deadline = time.monotonic() + node.args.wait_timeout
    while True:
        left = deadline - time.monotonic()
        missing = runtime.wait_for_tokens(node.session, node.keys, need, min(1.0, max(0.0, left)), node.stop,
                                          run_id=info.run_id, hint=hint)
        if not missing or node.stop.is_set() or left <= 0:
            return missing
        if (why := runinfo.plant_of_run_gone(plants, info, wait_s=0.0)) is not None:
            return why


class Session:
    """One recording session: every sample to the file, until the plant's run is over."""

    def __init__(self, node: runtime.Node, rec: "RecordingWriter"):
        self.node, self.rec, self.keys = node, rec, node.keys
        self.finish_at: float | None = None
        self.why, self.status = "signal", 0
        self.plant_gone = False

    def record(self, m: runtime.Received):
        """Write one sample, unless it is a message of another run; returns the message (None if not one of ours)."""
        msg, bad = self.rec.add(m.key, m.encoding, m.payload, m.recv_ns, m.sent_ns, self.node.run_id)
        if bad == FOREIGN:
            self.node.foreign(m.key, msg.run_id)
            return None
        if bad:
            self.node.reject(m.key, bad)
        return msg

    def stopped(self) -> None:
        # A terminal's Ctrl-C stops every node at once: keep recording
        # briefly so the plant's last samples and "stopped" event land.
        if self.finish_at is None:
            self.finish_at = time.monotonic() + (0.0 if self.plant_gone else SIGNAL_WAIT_S)

    def plant_liveliness(self, m: runtime.Received) -> None:
        _, run = self.keys.parse_alive(m.key) or ("", "")
        if run != self.node.run_id:
            if m.kind == zenoh.SampleKind.PUT:
                self.node.foreign(m.key, run, "a plant")
            return
        if m.kind != zenoh.SampleKind.DELETE:
            return
        self.plant_gone = True
        now = time.monotonic()
        if self.node.stop.is_set():
            self.finish_at = min(self.finish_at or now, now + 0.2)
        elif self.finish_at is None:
            self.finish_at, self.why, self.status = now + self.node.args.grace, "the plant went away before its end event", 1
            self.node.log(f"error: {self.why} (after step {self.node.step or 0}); finishing the recording")

    def data(self, m: runtime.Received) -> None:
        msg = self.record(m)
        if isinstance(msg, (Potentials, Event)) and m.key in (self.keys.potentials, self.keys.events):
            self.node.step, self.node.time_ms = int(msg.step), float(msg.time_ms)
        if isinstance(msg, Event) and m.key == self.keys.events and msg.node == NodeName.PLANT and msg.kind in RUN_OVER:
            self.finish_at = min(self.finish_at or float("inf"), time.monotonic() + self.node.args.grace)
            self.why = f"plant {msg.kind}" if not self.node.stop.is_set() else self.why
            runtime.mark_finished()

    def run(self) -> int:
        for m in self.node.events(tick_s=0.1):
            self.rec.maybe_flush()
            if m is None:
                pass
            elif m.tag == runtime.STOP:
                self.stopped()
            elif m.tag == "plant":
                self.plant_liveliness(m)
            else:
                self.data(m)
            if self.finish_at is not None and time.monotonic() >= self.finish_at:
                break
        for m in self.node.drain():
            if m.tag == "data":
                self.record(m)
        return self.status

    def close(self) -> None:
        """The recorder's own last words, written directly: published ones would no longer come back."""
        node, rec = self.node, self.rec
        report = {topic: t.as_dict() for topic, t in rec.tracks.items()}
        lost = sum(t.lost for t in rec.tracks.values())
        now, step = time.time_ns(), node.step or 0
        diag = node.counters.message(step, node.time_ms)
        diag.run_id = node.run_id
        rec.add(self.keys.diagnostics_of(NODE), str(zenoh_encoding(Diagnostics)), encode(diag), now, now)
        ev = Event(step, node.time_ms, NODE, EventKind.CONTINUITY, json.dumps(report, sort_keys=True), node.run_id)
        rec.add(self.keys.events, str(zenoh_encoding(Event)), encode(ev), now, now)
        node.log(f"finished ({self.why}): {rec.messages} messages, {lost} potentials steps lost, "
                 f"counters {json.dumps(node.counters.counts)}; {json.dumps(report)}")


def record_run(node: runtime.Node, rec: "RecordingWriter") -> int:
    """Record until the plant ends the run; returns the exit status."""
    node.subscribe(node.keys.all, "data")
    node.watch(node.keys.alive_any(NodeName.PLANT), "plant")
    status = start(node, rec, node.hold(runtime.Tokens(node.session, node.keys, NodeName.PLANT)))
    if status is not None:
        return status
    session = Session(node, rec)
    status = session.run()
    session.close()
    return status


if __name__ == "__main__":
    sys.exit(options.script(__name__, "recorder"))
