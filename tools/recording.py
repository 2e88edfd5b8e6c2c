"""Reading spikeloop recordings: the MCAP files the recorder writes.

A recording has one channel per Zenoh key (the topic is the key string), the
``ros2msg`` schemas of the message types with ``cdr`` payloads that are
exactly the Zenoh sample bytes, a metadata record ``spikeloop.run`` (config,
network, seed, prefix, ...) and the attachments ``config.json`` and
``network.json``. log_time is the recorder's receive time, publish_time the
sender's timestamp, both in ns.

A recorder that is killed leaves a file without summary or footer, possibly
ending inside a record. :func:`open_recording` reads a finished file through
its index and falls back to a sequential scan of every complete record
otherwise; :func:`scan` is that scan, shared with ``spikeloop recover``.
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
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
from spikeloop.objective import Fires, fire_counts

from .outputs import part_path

MAGIC = b"\x89MCAP0\r\n"
# opcode (1 byte) + record length (8 bytes)
_RECORD_PREFIX = struct.Struct("<BQ")


class RecordingError(Exception):
    """A file that cannot be read as a spikeloop recording."""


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

    def decode(self) -> Any:
        """The message, or None for a schema this version does not know.

        Raises messages.DecodeError for a payload that does not match its schema.
        """
        if self.schema_name not in BY_SCHEMA_NAME or self.encoding != messages.ENCODING:
            return None
        return messages.decode_any(self.schema_name, self.data)


@dataclass
class Scan:
    """Everything complete in a file read front to back."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)  # file order
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    size: int = 0
    complete_bytes: int = 0  # the prefix holding only whole records
    footer: bool = False
    stopped: str | None = None  # why reading stopped before the footer

    @property
    def lost_bytes(self) -> int:
        return self.size - self.complete_bytes


def _frame(data: bytes) -> tuple[list[tuple[int, int]], int, bool]:
    """The (start, end) of every whole record, the length of the prefix they
    make up (trailing magic included), and whether it ends with the footer.

    Needed because mcap's ReadDataStream returns short reads without
    complaint: a record cut by the end of the file would be parsed from
    whatever bytes are left.
    """
    spans = []
    pos = len(MAGIC)
    while pos + _RECORD_PREFIX.size <= len(data):
        opcode, length = _RECORD_PREFIX.unpack_from(data, pos)
        end = pos + _RECORD_PREFIX.size + length
        if end > len(data):
            break
        spans.append((pos, end))
        pos = end
        if opcode == Opcode.FOOTER:
            if data[pos : pos + len(MAGIC)] == MAGIC:
                pos += len(MAGIC)
            return spans, pos, True
    return spans, pos, False


def _records_at(data: bytes, start: int, end: int) -> list:
    """The record framed at data[start:end], its chunk broken up; [] for an unknown opcode."""
    reader = StreamReader(io.BytesIO(data[start:end]), skip_magic=True, emit_chunks=True, validate_crcs=False)
    try:
        rec = next(iter(reader.records))
    except EndOfFile:
        return []
    if isinstance(rec, Chunk):
        # the chunk's own CRC covers exactly its records, so a complete chunk
        # that fails it is damaged, not truncated
        return breakup_chunk(rec, validate_crc=True)
    return [rec]


def scan(path: str | Path) -> Scan:
    """Read every complete record of a possibly truncated file, in file order.

    Stops cleanly at the first incomplete record, or at a record that does
    not parse (a chunk that does not decompress or fails its CRC), so what it
    returns is always a prefix of the messages the writer wrote.
    """
    data = Path(path).read_bytes()
    if not data.startswith(MAGIC):
        raise RecordingError(f"{path}: not an MCAP file (bad magic)")
    out = Scan(size=len(data))
    spans, out.complete_bytes, out.footer = _frame(data)
    for start, end in spans:
        try:
            recs = _records_at(data, start, end)
        except Exception as exc:  # noqa: BLE001 - whatever the damage, the prefix ends here
            out.stopped = f"unreadable record at byte {start} ({type(exc).__name__}: {exc})"
            out.footer = False
            out.complete_bytes = start
            break
        for r in recs:
            _take(out, r)
    pos = out.complete_bytes
    if out.stopped is None and not out.footer:
        out.stopped = f"end of file inside a record at byte {pos}" if pos < len(data) else "no footer"
    return out


def _take(out: Scan, rec: Any) -> None:
    if isinstance(rec, Header):
        out.header = rec
    elif isinstance(rec, Schema):
        out.schemas[rec.id] = rec
    elif isinstance(rec, Channel):
        out.channels[rec.id] = rec
    elif isinstance(rec, Message):
        # A message whose channel record was lost cannot be interpreted.
        if rec.channel_id in out.channels:
            out.messages.append(rec)
    elif isinstance(rec, Metadata):
        out.metadata.append(rec)
    elif isinstance(rec, Attachment):
        out.attachments.append(rec)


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
    source: str = RUN_METADATA  # where it came from: the metadata record, or the RunInfo sample


@dataclass
class Trajectory:
    """Per-step arrays of one run, indexed by control step k (NaN where nothing was recorded)."""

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
class Recording:
    path: Path
    finished: bool
    header: Header | None
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    records: list[Record]  # log-time order
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    size: int
    lost_bytes: int = 0
    stopped: str | None = None

    # --- messages -------------------------------------------------------------

    def topics(self) -> dict[str, dict[str, Any]]:
        """Per topic: message count, schema name, encoding, first/last log time."""
        out: dict[str, dict[str, Any]] = {}
        for ch in self.channels.values():
            schema = self.schemas.get(ch.schema_id)
            out.setdefault(
                ch.topic,
                {"count": 0, "schema": schema.name if schema else None, "encoding": ch.message_encoding,
                 "first_ns": None, "last_ns": None},
            )
        for r in self.records:
            t = out[r.topic]
            t["count"] += 1
            t["first_ns"] = r.log_time if t["first_ns"] is None else t["first_ns"]
            t["last_ns"] = r.log_time
        return out

    def select(self, topic: str) -> list[Record]:
        return [r for r in self.records if r.topic == topic]

    def decoded(self, topic: str, cls: type) -> list[tuple[Record, Any]]:
        """Samples on ``topic`` that decode as ``cls``; others are skipped."""
        out = []
        for r in self.select(topic):
            if r.schema_name != cls.SCHEMA_NAME:
                continue
            try:
                out.append((r, r.decode()))
            except messages.DecodeError:
                continue
        return out

    @property
    def duration_ns(self) -> int:
        if not self.records:
            return 0
        return self.records[-1].log_time - self.records[0].log_time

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
                )
            except (KeyError, ValueError) as exc:
                raise RecordingError(f"{self.path}: metadata {RUN_METADATA!r} is unusable: {exc}") from None
        for r in self.records:
            if r.schema_name == RunInfo.SCHEMA_NAME and r.topic.endswith("/plant/runinfo"):
                info = r.decode()
                return RunMeta(
                    config=sl_config.from_json(info.config_json),
                    network=Network.from_dict(json.loads(info.network_json)),
                    seed=int(info.seed),
                    prefix=r.topic[: -len("/plant/runinfo")],
                    fingerprint=info.fingerprint,
                    version=info.version,
                    source="runinfo sample",
                )
        raise RecordingError(f"{self.path}: no {RUN_METADATA!r} metadata and no RunInfo sample")

    def keys(self) -> Keys:
        return Keys(self.run().prefix)

    def trajectory(self, meta: RunMeta | None = None) -> Trajectory:
        meta = meta or self.run()
        cfg, net = meta.config, meta.network
        k = Keys(meta.prefix)
        k0, ns, n = cfg.init.steps, cfg.n_steps, net.n
        v = np.full((ns + 1, n), np.nan)
        v_init = np.full((k0, n), np.nan)
        seen = np.zeros(ns + 1, dtype=bool)
        for _, msg in self.decoded(k.potentials, Potentials):
            s = int(msg.step)
            if msg.v.size != n:
                continue
            if s < k0:
                v_init[s] = msg.v
            elif s - k0 <= ns and not seen[s - k0]:
                # the first sample of a step wins: a duplicate is a resend
                v[s - k0] = msg.v
                seen[s - k0] = True

        def per_step(topic: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            full = np.full((ns, n), np.nan)
            init = np.full((k0, n), np.nan)
            solve = np.full(ns, np.nan)
            for _, msg in self.decoded(topic, Currents):
                s = int(msg.step)
                idx = msg.neurons.astype(np.int64)
                if idx.size and (idx.max() >= n):
                    continue
                if s < k0:
                    init[s] = 0.0
                    init[s, idx] = msg.amplitude
                elif s - k0 < ns and np.isnan(solve[s - k0]):
                    full[s - k0] = 0.0
                    full[s - k0, idx] = msg.amplitude
                    solve[s - k0] = msg.solve_ms
            return full[:, net.ctrl], init, solve

        requested, _, solve_ms = per_step(k.currents)
        applied, applied_init, _ = per_step(k.applied)
        return Trajectory(
            v=v,
            v_init=v_init,
            requested=requested,
            applied=applied,
            applied_init=applied_init,
            solve_ms=solve_ms,
            missing_potentials=[int(i) for i in np.flatnonzero(~seen)],
        )

    def fires(self, meta: RunMeta | None = None, traj: Trajectory | None = None) -> Fires:
        """Table I's fire counts from the recorded control-phase potentials.

        Missing steps (a truncated file) count as no fires.
        """
        meta = meta or self.run()
        traj = traj or self.trajectory(meta)
        v = np.nan_to_num(traj.v, nan=-np.inf)
        return fire_counts(v, meta.config, meta.network.v1, meta.network.v2)

    def counters(self) -> dict[str, dict[str, int]]:
        """The latest Diagnostics counters of every node found under any prefix."""
        out: dict[str, dict[str, int]] = {}
        for r in self.records:
            if r.schema_name != Diagnostics.SCHEMA_NAME:
                continue
            try:
                d = r.decode()
            except messages.DecodeError:
                continue
            out[d.node] = {name: int(c) for name, c in zip(d.names, d.counts)}
        return out

    def events(self) -> list[Event]:
        out = []
        for r in self.records:
            if r.schema_name == Event.SCHEMA_NAME:
                try:
                    out.append(r.decode())
                except messages.DecodeError:
                    continue
        return out

    def end_summary(self) -> dict[str, Any] | None:
        """The JSON detail of the plant's "end" event, if it was recorded."""
        for ev in self.events():
            if ev.node == NodeName.PLANT and ev.kind == EventKind.END:
                try:
                    detail = json.loads(ev.detail)
                except ValueError:
                    return None
                return detail if isinstance(detail, dict) else None
        return None


def _records(schemas: dict[int, Schema], channels: dict[int, Channel], msgs: Iterator[Message]) -> list[Record]:
    out = []
    for m in msgs:
        ch = channels[m.channel_id]
        schema = schemas.get(ch.schema_id) if ch.schema_id else None
        out.append(
            Record(
                topic=ch.topic,
                schema_name=schema.name if schema else None,
                encoding=ch.message_encoding,
                log_time=m.log_time,
                publish_time=m.publish_time,
                sequence=m.sequence,
                data=bytes(m.data),
            )
        )
    return out


def _open_indexed(path: Path) -> Recording | None:
    """Read through the summary; None when the file has no usable one."""
    with open(path, "rb") as f:
        try:
            reader = SeekingReader(f)
            summary = reader.get_summary()
            if summary is None:
                return None
            header = reader.get_header()
            msgs = [m for _, _, m in reader.iter_messages(log_time_order=True)]
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            attachments = {a.name: bytes(a.data) for a in reader.iter_attachments()}
        except Exception:  # noqa: BLE001 - any inconsistency means: scan instead
            return None
    size = path.stat().st_size
    return Recording(
        path=path,
        finished=True,
        header=header,
        schemas=dict(summary.schemas),
        channels=dict(summary.channels),
        records=_records(summary.schemas, summary.channels, iter(msgs)),
        metadata=metadata,
        attachments=attachments,
        size=size,
    )


def open_recording(path: str | Path) -> Recording:
    """Open a recording, finished (indexed) or truncated (scanned)."""
    path = Path(path)
    if not path.is_file():
        part = part_path(path)
        if not path.exists() and part.is_file():
            raise RecordingError(
                f"{path}: no such file; {part} is an unfinished recording (spikeloop recover {path} FIXED.mcap)"
            )
        raise RecordingError(f"{path}: no such file")
    rec = _open_indexed(path)
    if rec is not None:
        return rec
    s = scan(path)
    # stable sort: ties keep their file (receive) order
    msgs = sorted(s.messages, key=lambda m: m.log_time)
    metadata: dict[str, dict[str, str]] = {}
    for m in s.metadata:
        metadata[m.name] = dict(m.metadata)
    return Recording(
        path=path,
        # a footer without summary: the writer finished, it just wrote no index
        finished=s.footer,
        header=s.header,
        schemas=s.schemas,
        channels=s.channels,
        records=_records(s.schemas, s.channels, iter(msgs)),
        metadata=metadata,
        attachments={a.name: bytes(a.data) for a in s.attachments},
        size=s.size,
        lost_bytes=s.lost_bytes,
        stopped=s.stopped,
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
