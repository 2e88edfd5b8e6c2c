"""`spikeloop recover BROKEN.mcap FIXED.mcap`: rewrite a truncated recording into a valid MCAP.

A recorder that was killed leaves no summary and no footer, and the file may
end inside a chunk. Every complete record is read front to back (see
``tools.recording.scan``) and written again, with its schemas, channels,
metadata and attachments, into an indexed file that any MCAP reader opens.
What was after the last complete record is lost and reported.  A chunk that
fails its CRC or does not decompress (a damaged file) is passed over by its
own length, its messages lost and reported, and the chunks after it kept; the
rewritten file then lacks those steps, which `report` and `info` say.

A killed recorder's data is in BROKEN.mcap.part (the recorder renames it to
BROKEN.mcap only when it finishes); given BROKEN.mcap that does not exist,
recover reads BROKEN.mcap.part.  FIXED is written beside its final name and
renamed into place when complete; an existing FIXED is refused unless
--overwrite is given.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mcap.writer import CompressionType, Writer

from .outputs import OVERWRITE_HELP, Output, OutputError, part_path
from .recording import RecordingError, Scan, scan


def rewrite(s: Scan, out: Output) -> int:
    """Write everything in ``s`` to ``out``, streaming its messages in file order; returns how many."""
    with out as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        header = s.header
        w.start(profile=header.profile if header else "", library=header.library if header else "spikeloop recover")
        for m in s.metadata:
            w.add_metadata(name=m.name, data=dict(m.metadata))
        for a in s.attachments:
            w.add_attachment(
                create_time=a.create_time, log_time=a.log_time, name=a.name, media_type=a.media_type, data=a.data
            )
        schema_ids = {0: 0}
        for sid, sc in s.schemas.items():
            schema_ids[sid] = w.register_schema(name=sc.name, encoding=sc.encoding, data=sc.data)
        channel_ids = {}
        for cid, ch in s.channels.items():
            # a channel whose schema record was lost keeps its messages as raw bytes
            channel_ids[cid] = w.register_channel(
                topic=ch.topic, message_encoding=ch.message_encoding, schema_id=schema_ids.get(ch.schema_id, 0),
                metadata=dict(ch.metadata),
            )
        for m in s.iter_messages():
            w.add_message(
                channel_id=channel_ids[m.channel_id], log_time=m.log_time, data=m.data,
                publish_time=m.publish_time, sequence=m.sequence,
            )
        w.finish()
    return s.message_count


def source(path: Path) -> Path:
    """The file to read for ``path``: itself, or the unfinished recording a killed recorder left for it."""
    if path.exists() or not part_path(path).is_file():
        return path
    return part_path(path)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("broken", help="a truncated (or any) MCAP recording")
    p.add_argument("fixed", help="where to write the rewritten, indexed file")
    p.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)


def main(args: argparse.Namespace) -> int:
    given, dst = Path(args.broken), Path(args.fixed)
    src = source(given)
    if src.resolve() == dst.resolve():
        print("spikeloop recover: FIXED must be a different file from BROKEN", file=sys.stderr)
        return 2
    try:
        out = Output(dst, args.overwrite)
        if src.is_dir():
            raise RecordingError(f"{src}: is a directory")
        if not src.is_file():
            raise RecordingError(f"{src}: no such file")
        s = scan(src, skip_damaged=True)
    except (OutputError, RecordingError) as exc:
        print(f"spikeloop recover: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"spikeloop recover: cannot read {src}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    if src != given:
        print(f"{given} does not exist; reading {src}, the unfinished recording a recorder left for it")
    if s.damaged and not s.message_count:
        print(f"spikeloop recover: {src}: no message could be kept ({len(s.damaged)} damaged chunk(s), "
              f"{s.orphaned} messages whose channel record was in one); nothing written", file=sys.stderr)
        return 1
    try:
        n = rewrite(s, out)
    except OutputError as exc:
        print(f"spikeloop recover: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"spikeloop recover: cannot write {dst}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    per_topic: dict[str, int] = {}
    for cid, (count, _, _) in s.channel_stats.items():
        topic = s.channels[cid].topic
        per_topic[topic] = per_topic.get(topic, 0) + count
    state = "finished (footer present)" if s.footer else f"truncated: {s.stopped}"
    print(f"{src}: {s.size} bytes, {state}")
    print(
        f"kept {n} messages on {len(per_topic)} topics, {len(s.schemas)} schemas, {len(s.channels)} channels, "
        f"{len(s.metadata)} metadata, {len(s.attachments)} attachments; "
        + (f"lost {s.lost_bytes - s.size + s.complete_bytes} bytes in {len(s.damaged)} damaged chunk(s) and "
           f"{s.size - s.complete_bytes} bytes after byte {s.complete_bytes}" if s.damaged
           else f"lost {s.size - s.complete_bytes} bytes after byte {s.complete_bytes}")
    )
    for at, length, why in s.damaged:
        print(f"skipped a damaged chunk at byte {at} ({length} bytes, its messages lost): {why}")
    if s.orphaned:
        print(f"dropped {s.orphaned} messages of channels whose only record was in a damaged chunk "
              "(the file has no summary to take it from)")
    for topic, count in sorted(per_topic.items()):
        print(f"  {topic}: {count}")
    if s.last_log_time is not None:
        print(f"last kept message: log_time {s.last_log_time} ns")
    print(f"wrote {dst}")
    return 0


if __name__ == "__main__":
    from spikeloop.tools.cli import main as cli_main

    sys.exit(cli_main(["recover", *sys.argv[1:]]))
