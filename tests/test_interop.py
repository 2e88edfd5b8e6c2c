"""Recordings that other tools read: rosbags (a ROS 2 bag reader that insists on
the MCAP ``ros2`` profile) opens what the recorder writes, and what
``spikeloop recover`` writes from it, and decodes every spikeloop message to
the values spikeloop decodes.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from spikeloop.tools import cli
from spikeloop import messages
from spikeloop.messages import BY_SCHEMA_NAME, RunInfo
from spikeloop.nodes import recorder

from .test_recordings import UNKNOWN_ENCODING, write_recording

rosbags = pytest.importorskip("rosbags.highlevel")


def record(tmp_path: Path) -> tuple[Path, list]:
    """The samples of an in-process run, through the recorder's own writer."""
    made = write_recording(tmp_path / "reference.mcap")
    written = made["written"]
    path = tmp_path / "rec.mcap"
    rec = recorder.RecordingWriter(path)
    (info,) = [messages.decode(data, RunInfo) for _, schema, data, _ in written if schema == RunInfo.SCHEMA_NAME]
    rec.run_info(info, "spikeloop")
    for topic, schema, data, t in written:
        encoding = str(messages.zenoh_encoding(BY_SCHEMA_NAME[schema])) if schema else UNKNOWN_ENCODING
        rec.add(topic, encoding, data, t, t - 50_000)
    assert rec.finish(lambda line: None)
    return path, written


def read_with_rosbags(path: Path) -> list[tuple[str, str, bytes, object]]:
    out = []
    with rosbags.AnyReader([path]) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype) if conn.msgtype in BY_SCHEMA_NAME else None
            out.append((conn.topic, conn.msgtype, bytes(raw), msg))
    return out


def assert_same(written: list, got: list) -> None:
    assert [(t, d) for t, _, d, _ in written] == [(t, d) for t, _, d, _ in got]
    for (_, schema, data, _), (_, msgtype, _, theirs) in zip(written, got):
        if schema is None:
            continue
        assert msgtype == schema
        ours = messages.decode(data, BY_SCHEMA_NAME[schema])
        for field in dataclasses.fields(ours):
            assert np.array_equal(np.asarray(getattr(ours, field.name)), np.asarray(getattr(theirs, field.name))), field


def test_rosbags_reads_every_message_of_a_recording(tmp_path):
    path, written = record(tmp_path)
    with open(path, "rb") as f:
        assert make_reader(f).get_header().profile == "ros2"
    assert_same(written, read_with_rosbags(path))
    with rosbags.AnyReader([path]) as reader:
        for conn in reader.connections:
            (qos,) = conn.ext.offered_qos_profiles
            assert qos.reliability.name == "RELIABLE" and qos.durability.name == "VOLATILE", conn.topic


def test_rosbags_reads_a_recovered_recording(tmp_path, capsys):
    path, written = record(tmp_path)
    whole = path.read_bytes()
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(whole[: len(whole) - 200])
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(broken), str(fixed)]) == 0
    got = read_with_rosbags(fixed)
    assert 0 < len(got) <= len(written)
    assert_same(written[: len(got)], got)
