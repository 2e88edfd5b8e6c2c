"""Reading spikeloop recordings: the MCAP files the recorder writes.

A recording has one channel per Zenoh key (the topic is the key string), the
``ros2msg`` schemas of the message types with ``cdr`` payloads that are
exactly the Zenoh sample bytes, a metadata record ``spikeloop.run`` (config,
network, seed, prefix, ...) and the attachments ``config.json`` and
``network.json``. log_time is the recorder's receive time, publish_time the
sender's timestamp, both in ns.

Reads stream: :func:`open_recording` reads only the header, schemas,
channels, metadata and attachments, and every pass over the messages
(:meth:`RecordingReader.iter_records`, :meth:`RecordingReader.iter_decoded`
and what is built on them) reads the file again a chunk at a time, in log-time
order, decoding with :class:`SpikeloopDecoderFactory`.  Memory follows the
chunk size and what the caller keeps, not the file's length.

A recorder that is killed leaves a file without summary or footer, possibly
ending inside a record. A finished file is read through its index (mcap's
``SeekingReader``); any other is first framed front to back by :func:`scan`
(every complete record, chunks checked, message payloads not kept), and its
messages are then streamed from the offsets that scan found.  :func:`scan` is
shared with ``spikeloop recover``.
"""

from __future__ import annotations

import heapq
import io
import json
import os
import struct
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
from mcap.decoder import DecoderFactory
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from spikeloop import messages
from spikeloop.messages import BY_SCHEMA_NAME, RUN_METADATA, Currents, Diagnostics, Event, EventKind, Keys, NodeName, Potentials, RunInfo
from spikeloop import config as sl_config
from spikeloop.config import Config
from spikeloop.network import Network
from spikeloop.objective import FireCounter, Fires, PeriodCounter, fire_counts

from .outputs import part_path

MAGIC = b"\x89MCAP0\r\n"
# opcode (1 byte) + record length (8 bytes)
_RECORD_PREFIX = struct.Struct("<BQ")


class RecordingError(Exception):
    """A file that cannot be read as a spikeloop recording."""


def _undecodable(data: bytes) -> None:
    return None


class SpikeloopDecoderFactory(DecoderFactory):
    """Decodes spikeloop's CDR payloads for an mcap reader, by schema name.

    A ``cdr`` channel whose schema is a spikeloop message type decodes with
    :func:`spikeloop.messages.decode`; a payload that does not match its schema
    decodes to None, and so does every other channel (another encoding, an
    unknown or missing schema), so ``iter_decoded_messages`` neither stops at a
    bad sample nor raises DecoderNotFoundError for a stranger's channel.
    """

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any]:
        cls = BY_SCHEMA_NAME.get(schema.name) if schema is not None else None
        if cls is None or message_encoding != messages.ENCODING:
            return _undecodable
        # A recording made before a field was appended holds the older definition: decoded by it.
        definition = _definition(schema)

        def decode(data: bytes) -> Any:
            try:
                return messages.decode(data, cls, definition=definition)
            except messages.DecodeError:
                return None

        return decode


DECODERS = SpikeloopDecoderFactory()


def _definition(schema: Schema | None) -> str | None:
    try:
        return bytes(schema.data).decode("utf-8") if schema is not None else None
    except UnicodeDecodeError:
        return ""  # no definition at all: decodes as nothing


@dataclass(frozen=True)
class Record:
    """One recorded Zenoh sample."""

    topic: str
    schema_name: str | None  # None for samples of an unknown encoding
    encoding: str  # the MCAP message encoding: "cdr", or the raw Zenoh encoding
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    definition: str | None = None  # the schema text it was recorded with

    def decode(self) -> Any:
        """The message, or None for a schema this version does not know.

        Raises messages.DecodeError for a payload that does not match its schema.
        """
        if self.schema_name not in BY_SCHEMA_NAME or self.encoding != messages.ENCODING:
            return None
        return messages.decode_any(self.schema_name, self.data, self.definition)


# --- the front-to-back scan -------------------------------------------------------


@dataclass(frozen=True)
class _Unit:
    """A record that holds messages (a chunk, or a message outside any chunk), as scan found it."""

    start: int  # file offset of the record
    end: int
    first_pos: int  # the position (in records, file order) of its first record
    min_log: int  # log-time range of the messages kept from it
    max_log: int
    channel_ids: frozenset[int]


@dataclass
class Scan:
    """Everything complete in a file read front to back.

    Schemas, channels, metadata and attachments are kept; messages are not:
    :meth:`iter_messages` reads them again from the offsets found.
    """

    path: Path | None = None
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    size: int = 0
    complete_bytes: int = 0  # the prefix holding only whole records
    footer: bool = False
    stopped: str | None = None  # why reading stopped before the footer
    units: list[_Unit] = field(default_factory=list)  # file order
    # per channel id: [count, first log_time, last log_time] of the messages kept
    channel_stats: dict[int, list[int]] = field(default_factory=dict)
    # where (record position, file order) each channel id was first defined: a
    # message before its channel record cannot be interpreted and is dropped
    channel_pos: dict[int, int] = field(default_factory=dict)
    last_log_time: int | None = None  # of the last message kept, in file order
    # chunks skipped as damaged (scan(..., skip_damaged=True)): (byte offset, length, why)
    damaged: list[tuple[int, int, str]] = field(default_factory=list)
    # messages dropped because no channel record defines their channel (it was in a damaged chunk)
    orphaned: int = 0

    @property
    def lost_bytes(self) -> int:
        return self.size - self.complete_bytes + sum(n for _, n, _ in self.damaged)

    @property
    def message_count(self) -> int:
        return sum(c[0] for c in self.channel_stats.values())

    def _messages_of(self, f, unit: _Unit, channel_ids: set[int] | None) -> Iterator[tuple[int, Message]]:
        f.seek(unit.start)
        for i, rec in enumerate(_records_in(f.read(unit.end - unit.start))):
            if isinstance(rec, Message) and self.channel_pos.get(rec.channel_id, unit.first_pos + i) < unit.first_pos + i:
                if channel_ids is None or rec.channel_id in channel_ids:
                    yield unit.first_pos + i, rec

    def iter_messages(self, log_time_order: bool = False, channel_ids: Iterable[int] | None = None) -> Iterator[Message]:
        """The messages kept, in file order or (stable) log-time order, one chunk in memory at a time.

        Log-time order merges the chunks as mcap's indexed reader does: a chunk
        is read once the earliest message waiting is not before its first
        message, so only chunks that overlap in time are held together; ties
        keep their file order.
        """
        if self.path is None:
            raise RecordingError("scan without a file: nothing to read")
        wanted = None if channel_ids is None else set(channel_ids)
        units = [u for u in self.units if wanted is None or u.channel_ids & wanted]
        with open(self.path, "rb") as f:
            if not log_time_order:
                for u in units:
                    for _, m in self._messages_of(f, u, wanted):
                        yield m
                return
            pending = sorted(units, key=lambda u: (u.min_log, u.first_pos))
            heap: list[tuple[int, int, Message]] = []
            i = 0
            while i < len(pending) or heap:
                while i < len(pending) and (not heap or pending[i].min_log <= heap[0][0]):
                    for pos, m in self._messages_of(f, pending[i], wanted):
                        heapq.heappush(heap, (m.log_time, pos, m))
                    i += 1
                yield heapq.heappop(heap)[2]


def _records_in(data: bytes) -> list:
    """The one record framed in ``data`` (opcode, length, body), its chunk broken up; [] for an unknown opcode."""
    reader = StreamReader(io.BytesIO(data), skip_magic=True, emit_chunks=True, validate_crcs=False)
    try:
        rec = next(iter(reader.records))
    except EndOfFile:
        return []
    if isinstance(rec, Chunk):
        # the chunk's own CRC covers exactly its records, so a complete chunk
        # that fails it is damaged, not truncated
        return breakup_chunk(rec, validate_crc=True)
    return [rec]


def scan(path: str | Path, skip_damaged: bool = False) -> Scan:
    """Frame every complete record of a possibly truncated file, in file order.

    Stops cleanly at the first incomplete record, or at a record that does
    not parse (a chunk that does not decompress or fails its CRC), so the
    messages it finds are always a prefix of those the writer wrote.  With
    `skip_damaged` (recover) a chunk that fails to parse is passed over by its
    own length and listed in `damaged`, when the record after it frames as a
    known one: the messages are then those the writer wrote but the damaged
    chunks'.  Reads one record at a time: memory follows the largest record,
    not the file.

    A record is framed by its own length before it is parsed, because mcap's
    ReadDataStream returns short reads without complaint: a record cut by the
    end of the file would be parsed from whatever bytes are left.
    """
    path = Path(path)
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if f.read(len(MAGIC)) != MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (bad magic)")
        out = Scan(path=path, size=size)
        if skip_damaged:
            _known_from_summary(out, f)
        pos, record_pos = len(MAGIC), 0
        while pos + _RECORD_PREFIX.size <= size:
            prefix = f.read(_RECORD_PREFIX.size)
            opcode, length = _RECORD_PREFIX.unpack(prefix)
            end = pos + _RECORD_PREFIX.size + length
            if out.damaged and out.damaged[-1][0] + out.damaged[-1][1] == pos and opcode not in KNOWN_OPCODES:
                # the damaged chunk's own length was wrong: nothing after it can be framed
                bad = out.damaged.pop()
                pos = bad[0]
                out.stopped = f"unreadable record at byte {pos} ({bad[2]}; no record frames after it)"
                break
            if end > size:
                break
            body = f.read(length)
            if len(body) < length:  # the file shrank under us
                break
            try:
                recs = _records_in(prefix + body)
            except Exception as exc:  # noqa: BLE001 - whatever the damage, the prefix ends here
                why = f"{type(exc).__name__}: {exc}"
                if skip_damaged and opcode == Opcode.CHUNK:
                    out.damaged.append((pos, end - pos, why))
                    pos = end
                    continue
                out.stopped = f"unreadable record at byte {pos} ({why})"
                break
            _take(out, recs, pos, end, record_pos)
            record_pos += len(recs)
            pos = end
            if opcode == Opcode.FOOTER:
                if f.read(len(MAGIC)) == MAGIC:
                    pos += len(MAGIC)
                out.footer = True
                break
        out.complete_bytes = pos
    if out.stopped is None and not out.footer:
        out.stopped = f"end of file inside a record at byte {pos}" if pos < size else "no footer"
    return out


KNOWN_OPCODES = frozenset(int(o) for o in Opcode)


def _known_from_summary(out: Scan, f) -> None:
    """The schemas and channels of the file's summary, where it has a readable one, as defined from
    its start: a damaged chunk may hold the only other record of a channel the chunks after it use."""
    try:
        f.seek(0)
        summary = SeekingReader(f).get_summary()
    except Exception:  # noqa: BLE001 - a truncated or damaged file has none to offer
        summary = None
    finally:
        f.seek(len(MAGIC))
    if summary is None:
        return
    out.schemas.update(summary.schemas)
    for cid, ch in summary.channels.items():
        out.channels[cid] = ch
        out.channel_pos[cid] = -1


def _take(out: Scan, recs: list, start: int, end: int, first_pos: int) -> None:
    kept: list[Message] = []
    for i, rec in enumerate(recs):
        if isinstance(rec, Header):
            out.header = rec
        elif isinstance(rec, Schema):
            out.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            out.channels[rec.id] = rec
            out.channel_pos.setdefault(rec.id, first_pos + i)
        elif isinstance(rec, Message):
            # A message whose channel record was lost cannot be interpreted.
            if rec.channel_id in out.channels:
                kept.append(rec)
            else:
                out.orphaned += 1
        elif isinstance(rec, Metadata):
            out.metadata.append(rec)
        elif isinstance(rec, Attachment):
            out.attachments.append(rec)
    if not kept:
        return
    for m in kept:
        st = out.channel_stats.get(m.channel_id)
        if st is None:
            out.channel_stats[m.channel_id] = [1, m.log_time, m.log_time]
        else:
            st[0] += 1
            st[1], st[2] = min(st[1], m.log_time), max(st[2], m.log_time)
    out.last_log_time = kept[-1].log_time
    times = [m.log_time for m in kept]
    out.units.append(_Unit(start, end, first_pos, min(times), max(times), frozenset(m.channel_id for m in kept)))


# --- what a run is ------------------------------------------------------------------


@dataclass
class RunMeta:
    """What the run was, from the recording alone."""

    config: Config
    network: Network
    seed: int
    prefix: str
    fingerprint: str = ""
    version: str = ""
    started_at: str = ""
    run_id: str = ""  # empty for recordings made before run ids
    source: str = RUN_METADATA  # where it came from: the metadata record, or the RunInfo sample


@dataclass
class Trajectory:
    """Per-step arrays of one run, indexed by control step k (NaN where nothing was recorded).

    Holds every potential: (n_steps + 1) x N floats.  For a long run at large N
    use :meth:`RecordingReader.stats`, which keeps counts only.
    """

    v: np.ndarray  # (n_steps + 1, n) potentials at k = 0 .. n_steps
    v_init: np.ndarray  # (init_steps, n) potentials during initialisation
    requested: np.ndarray  # (n_steps, n_ctrl) what the controller sent, per V_ctrl neuron
    applied: np.ndarray  # (n_steps, n_ctrl) what the plant applied
    applied_init: np.ndarray  # (init_steps, n) the random initialisation current
    solve_ms: np.ndarray  # (n_steps,) from the controller's currents
    missing_potentials: list[int]  # control steps k without a Potentials sample

    @property
    def complete(self) -> bool:
        return not self.missing_potentials


@dataclass
class RunStats:
    """What ``spikeloop report`` states about a run, accumulated in one pass.

    Memory: a flag and a solve time per control step, the fire counters, the
    last counters of each node and the end event; no potentials are kept.
    """

    fires: Fires
    periods: dict[str, Any]  # PeriodCounter's summary
    solve_ms: np.ndarray  # (n_steps,) from the controller's currents, NaN where none
    missing_potentials: list[int]
    counters: dict[str, dict[str, int]]
    end: dict[str, Any] | None
    # the smallest and largest current the controller asked for at a control step, None where none
    input_range: tuple[float, float] | None = None

    @property
    def complete(self) -> bool:
        return not self.missing_potentials


class StepFilter:
    """The rules by which a recorded sample counts for its step, shared by every reader of steps.

    Potentials: the first sample of a control step wins (a duplicate is a
    resend), one of the wrong size is ignored; during initialisation the last
    one is kept.  Currents: the first sample of a control step whose neuron
    indices are in range.  Steps are the plant's (init steps, then k0 + k).
    """

    def __init__(self, cfg: Config, n: int):
        self.k0, self.ns, self.n = cfg.init.steps, cfg.n_steps, n
        self.seen = np.zeros(self.ns + 1, dtype=bool)

    def potential(self, msg: Potentials) -> tuple[str, int] | None:
        """("init", s) or ("control", k) where ``msg`` is to be taken, else None."""
        s = int(msg.step)
        if msg.v.size != self.n:
            return None
        if s < self.k0:
            return ("init", s) if s >= 0 else None
        k = s - self.k0
        if k <= self.ns and not self.seen[k]:
            self.seen[k] = True
            return "control", k
        return None

    @property
    def missing(self) -> list[int]:
        return [int(i) for i in np.flatnonzero(~self.seen)]

    def currents(self, msg: Currents, taken: np.ndarray) -> tuple[str, int] | None:
        """As :meth:`potential` for one Currents topic; ``taken`` (n_steps,) marks its control steps already filled."""
        s = int(msg.step)
        idx = msg.neurons
        if idx.size and int(idx.max()) >= self.n:
            return None
        if s < self.k0:
            return ("init", s) if s >= 0 else None
        k = s - self.k0
        if k < self.ns and not taken[k]:
            taken[k] = True
            return "control", k
        return None


@dataclass
class RecordingReader:
    """A recording opened for reading: its header, schemas, channels, metadata and attachments.

    Messages are not held: every method that needs them streams the file (see
    the module's docstring).  ``records`` is the exception, kept for small
    files and tests: it holds every message.
    """

    path: Path
    finished: bool
    header: Header | None
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    size: int
    lost_bytes: int = 0
    stopped: str | None = None
    # the framed file when it is read without an index; None: through its summary
    scanned: Scan | None = field(default=None, repr=False)

    @property
    def truncated(self) -> str | None:
        """The flag `info` shows for a file its writer did not finish (a killed recorder, a cut copy), or None."""
        return None if self.finished else truncation(self.stopped, self.lost_bytes)

    # --- messages, streamed -------------------------------------------------------

    def _channel_ids(self, topics: Iterable[str] | str | None = None, schema: str | None = None) -> set[int] | None:
        if topics is None and schema is None:
            return None
        wanted = {topics} if isinstance(topics, str) else (None if topics is None else set(topics))
        out = set()
        for cid, ch in self.channels.items():
            if wanted is not None and ch.topic not in wanted:
                continue
            if schema is not None and self._schema_name(ch) != schema:
                continue
            out.add(cid)
        return out

    def _schema_name(self, ch: Channel) -> str | None:
        sc = self.schemas.get(ch.schema_id) if ch.schema_id else None
        return sc.name if sc else None

    def _stream(self, channel_ids: set[int] | None, decode: bool) -> Iterator[tuple[Channel, Message, Any]]:
        """(channel, message, decoded message or None) in log-time order."""
        if channel_ids is not None and not channel_ids:
            return
        if self.scanned is not None:
            decoders: dict[int, Callable[[bytes], Any]] = {}
            for m in self.scanned.iter_messages(log_time_order=True, channel_ids=channel_ids):
                ch = self.channels[m.channel_id]
                msg = None
                if decode:
                    dec = decoders.get(m.channel_id)
                    if dec is None:
                        sc = self.schemas.get(ch.schema_id) if ch.schema_id else None
                        dec = decoders[m.channel_id] = DECODERS.decoder_for(ch.message_encoding, sc)
                    msg = dec(m.data)
                yield ch, m, msg
            return
        topics = None if channel_ids is None else sorted({self.channels[c].topic for c in channel_ids})
        with open(self.path, "rb") as f:
            reader = SeekingReader(f, validate_crcs=True, decoder_factories=[DECODERS])
            try:
                if decode:
                    for _, ch, m, msg in reader.iter_decoded_messages(topics=topics, log_time_order=True):
                        if channel_ids is None or ch.id in channel_ids:
                            yield ch, m, msg
                else:
                    for _, ch, m in reader.iter_messages(topics=topics, log_time_order=True):
                        if channel_ids is None or ch.id in channel_ids:
                            yield ch, m, None
            except (RecordingError, GeneratorExit):
                raise
            except Exception as exc:  # noqa: BLE001 - a damaged chunk behind a valid index
                raise RecordingError(
                    f"{self.path}: unreadable chunk ({type(exc).__name__}: {exc}); "
                    f"spikeloop recover keeps what precedes the damaged chunk"
                ) from None

    @cached_property
    def _definitions(self) -> dict[int, str | None]:
        """Each schema's text by id, read once rather than for every record."""
        return {sid: _definition(sc) for sid, sc in self.schemas.items()}

    def _record(self, ch: Channel, m: Message) -> Record:
        return Record(
            topic=ch.topic, schema_name=self._schema_name(ch), encoding=ch.message_encoding,
            log_time=m.log_time, publish_time=m.publish_time, sequence=m.sequence, data=bytes(m.data),
            definition=self._definitions.get(ch.schema_id),
        )

    def iter_records(self, topics: Iterable[str] | str | None = None) -> Iterator[Record]:
        """Every sample (or those on ``topics``) in log-time order, ties in file order, streamed."""
        for ch, m, _ in self._stream(self._channel_ids(topics), decode=False):
            yield self._record(ch, m)

    def iter_decoded(
        self, topics: Iterable[str] | str | None = None, cls: type | None = None
    ) -> Iterator[tuple[Record, Any]]:
        """(record, message) of the samples on ``topics`` (all if None) of schema ``cls`` (any if None)
        that decode, in log-time order, streamed; a payload that does not match its schema is skipped."""
        ids = self._channel_ids(topics, cls.SCHEMA_NAME if cls is not None else None)
        for ch, m, msg in self._stream(ids, decode=True):
            if msg is not None:
                yield self._record(ch, m), msg

    def _messages(self, topics: Iterable[str] | str | None = None, cls: type | None = None) -> Iterator[Any]:
        """As :meth:`iter_decoded`, the messages only (no Record is built)."""
        ids = self._channel_ids(topics, cls.SCHEMA_NAME if cls is not None else None)
        for _, _, msg in self._stream(ids, decode=True):
            if msg is not None:
                yield msg

    # --- messages, held (small files) ------------------------------------------------

    @cached_property
    def records(self) -> list[Record]:
        """Every sample in log-time order, all in memory: for small files; tools stream with iter_records."""
        return list(self.iter_records())

    def select(self, topic: str) -> list[Record]:
        return list(self.iter_records(topic))

    def decoded(self, topic: str, cls: type) -> list[tuple[Record, Any]]:
        """Samples on ``topic`` that decode as ``cls``; others are skipped."""
        return list(self.iter_decoded(topic, cls))

    # --- what the file holds -------------------------------------------------------------

    @cached_property
    def _channel_stats(self) -> dict[int, list[int]]:
        if self.scanned is not None:
            return self.scanned.channel_stats
        out: dict[int, list[int]] = {}
        # In log-time order although counts and bounds need none: mcap's reader
        # in file order queues every chunk before it yields a message (the whole
        # file in memory), in log-time order it holds the overlapping ones only.
        for ch, m, _ in self._stream(None, decode=False):
            st = out.get(ch.id)
            if st is None:
                out[ch.id] = [1, m.log_time, m.log_time]
            else:
                st[0] += 1
                st[2] = m.log_time
        return out

    def topics(self) -> dict[str, dict[str, Any]]:
        """Per topic: message count, schema name, encoding, first/last log time."""
        out: dict[str, dict[str, Any]] = {}
        for cid, ch in self.channels.items():
            t = out.setdefault(
                ch.topic,
                {"count": 0, "schema": self._schema_name(ch), "encoding": ch.message_encoding,
                 "first_ns": None, "last_ns": None},
            )
            st = self._channel_stats.get(cid)
            if st is None:
                continue
            t["count"] += st[0]
            t["first_ns"] = st[1] if t["first_ns"] is None else min(t["first_ns"], st[1])
            t["last_ns"] = st[2] if t["last_ns"] is None else max(t["last_ns"], st[2])
        return out

    @property
    def message_count(self) -> int:
        return sum(st[0] for st in self._channel_stats.values())

    @property
    def start_ns(self) -> int | None:
        return min((st[1] for st in self._channel_stats.values()), default=None)

    @property
    def duration_ns(self) -> int:
        if not self._channel_stats:
            return 0
        return max(st[2] for st in self._channel_stats.values()) - self.start_ns

    # --- the run ----------------------------------------------------------------

    def run(self) -> RunMeta:
        """Config, network, seed and prefix: from the metadata record, else the RunInfo sample."""
        md = self.metadata.get(RUN_METADATA)
        if md is not None:
            try:
                return RunMeta(
                    config=sl_config.from_json(md["config_json"]),
                    network=Network.from_dict(json.loads(md["network_json"])),
                    seed=int(md["seed"]),
                    prefix=md["prefix"],
                    fingerprint=md.get("fingerprint", ""),
                    version=md.get("version", ""),
                    started_at=md.get("started_at", ""),
                    run_id=md.get("run_id", ""),
                )
            except (KeyError, ValueError) as exc:
                raise RecordingError(f"{self.path}: metadata {RUN_METADATA!r} is unusable: {exc}") from None
        topics = [ch.topic for ch in self.channels.values() if ch.topic.endswith("/plant/runinfo")]
        for r, info in self.iter_decoded(topics, RunInfo):
            return RunMeta(
                config=sl_config.from_json(info.config_json),
                network=Network.from_dict(json.loads(info.network_json)),
                seed=int(info.seed),
                prefix=r.topic[: -len("/plant/runinfo")],
                fingerprint=info.fingerprint,
                version=info.version,
                run_id=info.run_id,
                source="runinfo sample",
            )
        raise RecordingError(f"{self.path}: no {RUN_METADATA!r} metadata and no RunInfo sample")

    def keys(self) -> Keys:
        return Keys(self.run().prefix)

    @cached_property
    def run_ids(self) -> dict[str, int]:
        """How many messages of each run id the file holds (streamed once).  A recorder writes one run
        only: more than one id means samples of another run got in (a file written by something else,
        or pieced together); recordings made before run ids hold only the empty one."""
        out: dict[str, int] = {}
        for msg in self._messages():
            out[msg.run_id] = out.get(msg.run_id, 0) + 1
        return out

    def mixed_runs(self) -> str | None:
        """A one-line warning when the file holds messages of more than one run, else None."""
        ids = self.run_ids
        if len(ids) <= 1:
            return None
        own = self.run().run_id
        parts = [f"{rid or 'no run id'}: {n}{' (the run)' if rid and rid == own else ''}" for rid, n in sorted(ids.items())]
        return f"MIXED RUNS: messages of {len(ids)} runs in one file ({', '.join(parts)})"

    def trajectory(self, meta: RunMeta | None = None) -> Trajectory:
        """Every recorded potential and current of the run, in one pass (memory: the whole trajectory)."""
        meta = meta or self.run()
        cfg, net = meta.config, meta.network
        k = Keys(meta.prefix)
        k0, ns, n = cfg.init.steps, cfg.n_steps, net.n
        steps = StepFilter(cfg, n)
        v = np.full((ns + 1, n), np.nan)
        v_init = np.full((k0, n), np.nan)
        full = {t: np.full((ns, n), np.nan) for t in (k.currents, k.applied)}
        init = {t: np.full((k0, n), np.nan) for t in (k.currents, k.applied)}
        taken = {t: np.zeros(ns, dtype=bool) for t in (k.currents, k.applied)}
        solve = {t: np.full(ns, np.nan) for t in (k.currents, k.applied)}
        for r, msg in self.iter_decoded([k.potentials, k.currents, k.applied]):
            if r.topic == k.potentials and isinstance(msg, Potentials):
                at = steps.potential(msg)
                if at is not None:
                    (v_init if at[0] == "init" else v)[at[1]] = msg.v
            elif r.topic in full and isinstance(msg, Currents):
                at = steps.currents(msg, taken[r.topic])
                if at is None:
                    continue
                row = (init if at[0] == "init" else full)[r.topic][at[1]]
                row[:] = 0.0
                row[msg.neurons.astype(np.int64)] = msg.amplitude
                if at[0] == "control":
                    solve[r.topic][at[1]] = msg.solve_ms
        return Trajectory(
            v=v,
            v_init=v_init,
            requested=full[k.currents][:, net.ctrl],
            applied=full[k.applied][:, net.ctrl],
            applied_init=init[k.applied],
            solve_ms=solve[k.currents],
            missing_potentials=steps.missing,
        )

    def fires(self, meta: RunMeta | None = None, traj: Trajectory | None = None) -> Fires:
        """Table I's fire counts from the recorded control-phase potentials.

        Missing steps (a truncated file) count as no fires.  Without ``traj``
        the counts are streamed (see :meth:`stats`).
        """
        meta = meta or self.run()
        if traj is None:
            return self.stats(meta).fires
        v = np.nan_to_num(traj.v, nan=-np.inf)
        return fire_counts(v, meta.config, meta.network.v1, meta.network.v2)

    def stats(self, meta: RunMeta | None = None) -> RunStats:
        """Fires, period success, solve times, counters and end event in one streamed pass.

        The same numbers as fire_counts / period_success over :meth:`trajectory`,
        :meth:`counters` and :meth:`end_summary`, without holding a potential.
        """
        meta = meta or self.run()
        cfg, net = meta.config, meta.network
        k = Keys(meta.prefix)
        steps = StepFilter(cfg, net.n)
        fires, periods = FireCounter(cfg, net.v1, net.v2), PeriodCounter(cfg, net.v1, net.v2)
        taken = np.zeros(cfg.n_steps, dtype=bool)
        solve = np.full(cfg.n_steps, np.nan)
        diag = self._channel_ids(schema=Diagnostics.SCHEMA_NAME) or set()
        events = self._channel_ids(schema=Event.SCHEMA_NAME) or set()
        pot = self._channel_ids(k.potentials, Potentials.SCHEMA_NAME) or set()
        cur = self._channel_ids(k.currents, Currents.SCHEMA_NAME) or set()
        counters: dict[str, dict[str, int]] = {}
        end: dict[str, Any] | None = None
        end_seen = False
        lo, hi = np.inf, -np.inf
        for ch, _, msg in self._stream(diag | events | pot | cur, decode=True):
            if msg is None:
                continue
            if ch.id in pot:
                at = steps.potential(msg)
                if at is not None and at[0] == "control":
                    fires.add(at[1], msg.v)
                    periods.add(at[1], msg.v)
            elif ch.id in cur:
                at = steps.currents(msg, taken)
                if at is not None and at[0] == "control":
                    solve[at[1]] = msg.solve_ms
                    if msg.amplitude.size:
                        lo, hi = min(lo, float(msg.amplitude.min())), max(hi, float(msg.amplitude.max()))
            elif ch.id in diag:
                counters[msg.node] = _counts(msg)
            elif ch.id in events and not end_seen and msg.node == NodeName.PLANT and msg.kind == EventKind.END:
                end_seen, end = True, _end_detail(msg)
        return RunStats(
            fires=fires.fires, periods=periods.summary(), solve_ms=solve, missing_potentials=steps.missing,
            counters=counters, end=end, input_range=(lo, hi) if lo <= hi else None,
        )

    def counters(self) -> dict[str, dict[str, int]]:
        """The latest Diagnostics counters of every node found under any prefix."""
        out: dict[str, dict[str, int]] = {}
        for d in self._messages(cls=Diagnostics):
            out[d.node] = _counts(d)
        return out

    def iter_events(self) -> Iterator[Event]:
        yield from self._messages(cls=Event)

    def events(self) -> list[Event]:
        return list(self.iter_events())

    def end_summary(self) -> dict[str, Any] | None:
        """The JSON detail of the plant's "end" event, if it was recorded."""
        for ev in self.iter_events():
            if ev.node == NodeName.PLANT and ev.kind == EventKind.END:
                return _end_detail(ev)
        return None


def _counts(d: Diagnostics) -> dict[str, int]:
    return {name: int(c) for name, c in zip(d.names, d.counts)}


def _end_detail(ev: Event) -> dict[str, Any] | None:
    try:
        detail = json.loads(ev.detail)
    except ValueError:
        return None
    return detail if isinstance(detail, dict) else None


def truncation(stopped: str | None, lost_bytes: int) -> str:
    return f"TRUNCATED ({stopped}; {lost_bytes} bytes unreadable)"


def _open_indexed(path: Path) -> RecordingReader | None:
    """Open through the summary; None when the file has no usable one (then it is scanned).

    A summary without chunk indexes (an unchunked file) is not used either:
    mcap would read such a file whole to order it.
    """
    with open(path, "rb") as f:
        try:
            size = os.fstat(f.fileno()).st_size
            reader = SeekingReader(f)  # it reads no chunk here: their CRCs are checked where they are read
            summary = reader.get_summary()
            if summary is None or not summary.chunk_indexes:
                return None
            for ci in summary.chunk_indexes:
                # the index must point at whole chunk records inside the file
                if ci.chunk_start_offset + ci.chunk_length > size:
                    return None
                f.seek(ci.chunk_start_offset)
                if f.read(1) != bytes([Opcode.CHUNK]):
                    return None
            header = reader.get_header()
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            attachments = {a.name: bytes(a.data) for a in reader.iter_attachments()}
        except Exception:  # noqa: BLE001 - any inconsistency means: scan instead
            return None
    return RecordingReader(
        path=path,
        finished=True,
        header=header,
        schemas=dict(summary.schemas),
        channels=dict(summary.channels),
        metadata=metadata,
        attachments=attachments,
        size=size,
    )


def open_recording(path: str | Path) -> RecordingReader:
    """Open a recording, finished (indexed) or truncated (scanned); reads no message yet."""
    path = Path(path)
    if not path.is_file():
        part = part_path(path)
        if not path.exists() and part.is_file():
            raise RecordingError(
                f"{path}: no such file; {part} is an unfinished recording (spikeloop recover {path} FIXED.mcap)"
            )
        raise RecordingError(f"{path}: is a directory, not a recording" if path.is_dir() else f"{path}: no such file")
    rec = _open_indexed(path)
    if rec is not None:
        return rec
    s = scan(path)
    metadata: dict[str, dict[str, str]] = {}
    for m in s.metadata:
        metadata[m.name] = dict(m.metadata)
    return RecordingReader(
        path=path,
        # a footer without summary: the writer finished, it just wrote no index
        finished=s.footer,
        header=s.header,
        schemas=s.schemas,
        channels=s.channels,
        metadata=metadata,
        attachments={a.name: bytes(a.data) for a in s.attachments},
        size=s.size,
        lost_bytes=s.lost_bytes,
        stopped=s.stopped,
        scanned=s,
    )


def compact_ranges(idx) -> str:
    """[5, 6, 7, 9] -> '5-7, 9': module labels as in Table I."""
    idx = sorted(int(i) for i in idx)
    parts, start = [], None
    for i, x in enumerate(idx):
        if start is None:
            start = x
        if i + 1 == len(idx) or idx[i + 1] != x + 1:
            parts.append(f"{start}" if start == x else f"{start}-{x}")
            start = None
    return ", ".join(parts)
