"""Streamed reads: the decoder factory, the log-time merge of a scanned file, and the one-pass statistics."""

from __future__ import annotations

import random

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from spikeloop import messages
from spikeloop.messages import Potentials
from spikeloop.tools import report as report_cmd
from spikeloop.tools.recording import SpikeloopDecoderFactory, open_recording

from .test_recordings import UNKNOWN_ENCODING, write_recording


def test_the_decoder_factory_decodes_spikeloop_payloads_in_mcap_s_own_reader(tmp_path):
    path = tmp_path / "r.mcap"
    made = write_recording(path, chunk_size=4096)
    with open(path, "rb") as f:
        got = list(make_reader(f, decoder_factories=[SpikeloopDecoderFactory()]).iter_decoded_messages())
    assert len(got) == len(made["written"])
    for (schema, channel, message, msg), (topic, name, data, _) in zip(got, made["written"]):
        assert channel.topic == topic
        if name is None:
            assert channel.message_encoding == UNKNOWN_ENCODING and msg is None
        else:
            assert type(msg).SCHEMA_NAME == name == schema.name
            assert messages.encode(msg) == data
    # a payload that does not match its schema decodes to None rather than stopping the iteration
    dec = SpikeloopDecoderFactory().decoder_for(messages.ENCODING, got[0][0])
    assert dec(b"\x00\x01") is None


def test_a_scanned_file_streams_in_stable_log_time_order_across_overlapping_chunks(tmp_path):
    # Receive times out of order across chunks: the merge must match a stable sort of file order.
    path = tmp_path / "shuffled.mcap"
    rng = random.Random(7)
    times = [1_000 + rng.randrange(0, 400) for _ in range(600)]
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, chunk_size=700)
        w.start(profile=messages.MCAP_PROFILE, library="test")
        chans = [w.register_channel(topic=f"t{i}", message_encoding="text/plain", schema_id=0) for i in range(3)]
        for i, t in enumerate(times):
            w.add_message(channel_id=chans[i % 3], log_time=t, data=f"{i}".encode(), publish_time=t, sequence=i)
        w.finish()
    whole = path.read_bytes()
    broken = tmp_path / "cut.mcap"
    broken.write_bytes(whole[: len(whole) - 40])  # the footer is gone: scanned, not indexed
    r = open_recording(broken)
    assert not r.finished and r.scanned is not None and len(r.scanned.units) > 5
    file_order = [(m.log_time, bytes(m.data)) for m in r.scanned.iter_messages()]
    assert [int(d) for _, d in file_order] == list(range(len(file_order)))
    want = sorted(file_order, key=lambda x: x[0])
    assert [(x.log_time, x.data) for x in r.iter_records()] == want
    # the indexed reader of the whole file gives the same order
    assert [(x.log_time, x.data) for x in open_recording(path).iter_records()] == want
    # and a topic filter keeps that order
    assert [x.data for x in r.iter_records("t1")] == [d for _, d in want if int(d) % 3 == 1]
    assert r.topics()["t2"]["count"] == sum(1 for _, d in file_order if int(d) % 3 == 2)


def test_stats_equal_the_numbers_of_the_whole_trajectory_whole_or_truncated(tmp_path):
    path = tmp_path / "long.mcap"
    write_recording(path, seed=1, controller="random", overrides=("task.t_e=100",), chunk_size=3000)
    whole = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 3 // 5])
    for p in (path, cut):
        r = open_recording(p)
        meta = r.run()
        st, traj = r.stats(meta), r.trajectory(meta)
        assert st.fires == r.fires(meta, traj)
        assert st.missing_potentials == traj.missing_potentials
        np.testing.assert_array_equal(st.solve_ms, traj.solve_ms)
        assert st.counters == r.counters() and st.end == r.end_summary()
        data = report_cmd.figure_data(r, meta)
        assert report_cmd.period_fires(meta, data) == report_cmd.period_fires(meta, traj)
        np.testing.assert_array_equal(data.applied, traj.applied)
        v_all = np.concatenate([traj.v_init, traj.v])
        np.testing.assert_array_equal(data.v, v_all[:, data.cols])
        with np.errstate(invalid="ignore"):
            rows, neurons = np.nonzero(v_all >= meta.config.neuron.v_peak)
        assert sorted(zip(data.spike_rows.tolist(), data.spike_neurons.tolist())) == sorted(
            zip(rows.tolist(), neurons.tolist()))
    assert open_recording(cut).stats().missing_potentials  # the cut is inside the run


def test_figures_of_a_large_module_draw_a_bounded_even_sample():
    idx = np.arange(100, 3434)
    drawn = report_cmd.drawn_neurons(idx)
    assert drawn.size == report_cmd.MAX_TRACES and drawn[0] == 100 and drawn[-1] == 3433
    assert np.all(np.diff(drawn) > 0)
    small = np.arange(5, 15)
    assert np.array_equal(report_cmd.drawn_neurons(small), small)


def test_potentials_are_streamed_not_held(tmp_path, monkeypatch):
    # report without --plots never builds a Trajectory
    path = tmp_path / "r.mcap"
    write_recording(path)
    r = open_recording(path)

    def refuse(*a, **k):
        raise AssertionError("the report held the trajectory")

    monkeypatch.setattr(type(r), "trajectory", refuse)
    monkeypatch.setattr(type(r), "records", property(refuse))
    a = report_cmd.analyse(r)
    assert a["complete"] and a["end_event_agrees"] is True
    assert isinstance(next(iter(r._messages(cls=Potentials))), Potentials)
