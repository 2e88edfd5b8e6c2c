"""`spikeloop recover BROKEN.mcap FIXED.mcap`: rewrite a truncated recording into a valid MCAP.

A recorder that was killed leaves no summary and no footer, and the file may
end inside a chunk. Every complete record is read front to back (see
``nodes.recording.scan``) and written again, with its schemas, channels,
metadata and attachments, into an indexed file that any MCAP reader opens.
What was after the last complete record is lost and reported.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mcap.writer import CompressionType, Writer

from .recording import RecordingError, Scan, scan


def rewrite(s: Scan, out: Path) -> int:
    """Write everything in ``s`` to ``out``; returns the number of messages written."""
    tmp = out.with_name(out.name + ".part")
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        header = s.header
        w.start(profile=header.profile if header else "", library=header.library if header else "spikeloop recover")
        for m in s.metadata:
            w.add_metadata(m.name, dict(m.metadata))
        for a in s.attachments:
            w.add_attachment(a.log_time, a.create_time, a.name, a.media_type, a.data)
        schema_ids = {0: 0}
        for sid, sc in s.schemas.items():
            schema_ids[sid] = w.register_schema(sc.name, sc.encoding, sc.data)
        channel_ids = {}
        for cid, ch in s.channels.items():
            # a channel whose schema record was lost keeps its messages as raw bytes
            channel_ids[cid] = w.register_channel(
                ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0), dict(ch.metadata)
            )
        for m in s.messages:
            w.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    # only a complete file takes the output's name
    os.replace(tmp, out)
    return len(s.messages)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="spikeloop recover", description=__doc__.splitlines()[0])
    p.add_argument("broken", help="a truncated (or any) MCAP recording")
    p.add_argument("fixed", help="where to write the rewritten, indexed file")
    args = p.parse_args(argv)
    src, dst = Path(args.broken), Path(args.fixed)
    if src.resolve() == dst.resolve():
        print("spikeloop recover: FIXED must be a different file from BROKEN", file=sys.stderr)
        return 2
    try:
        if not src.is_file():
            raise RecordingError(f"{src}: no such file")
        s = scan(src)
    except RecordingError as exc:
        print(f"spikeloop recover: {exc}", file=sys.stderr)
        return 2
    n = rewrite(s, dst)
    per_topic: dict[str, int] = {}
    for m in s.messages:
        topic = s.channels[m.channel_id].topic
        per_topic[topic] = per_topic.get(topic, 0) + 1
    state = "finished (footer present)" if s.footer else f"truncated: {s.stopped}"
    print(f"{src}: {s.size} bytes, {state}")
    print(
        f"kept {n} messages on {len(per_topic)} topics, {len(s.schemas)} schemas, {len(s.channels)} channels, "
        f"{len(s.metadata)} metadata, {len(s.attachments)} attachments; "
        f"lost {s.lost_bytes} bytes after byte {s.complete_bytes}"
    )
    for topic, count in sorted(per_topic.items()):
        print(f"  {topic}: {count}")
    if s.messages:
        print(f"last kept message: log_time {s.messages[-1].log_time} ns")
    print(f"wrote {dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
