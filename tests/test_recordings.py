"""Recordings: reading, `spikeloop info`, `report` and `recover`.

Recordings are made here by running the closed loop in-process and writing
every sample the nodes would publish in the recorder's layout (one channel
per key, CDR payloads, the ``spikeloop.run`` metadata and attachments), so
the expected contents are known exactly.
"""

from __future__ import annotations

import dataclasses
import io
import json
import random
import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from mcap.opcode import Opcode
from mcap_ros2.decoder import DecoderFactory

from spikeloop.tools import cli
from spikeloop import messages
from spikeloop.messages import Currents, Diagnostics, Event, Keys, Potentials, RunInfo
from spikeloop.tools import report as report_cmd
from spikeloop.messages import RUN_METADATA
from spikeloop.tools.recording import MAGIC, open_recording, scan
from spikeloop import config, controllers, episode
from spikeloop.network import generate
from spikeloop.observer import UObserver
from spikeloop.plant import Plant

UNKNOWN_ENCODING = "text/plain;charset=utf-8"


def write_recording(
    path: Path,
    preset: str = "paper-n15",
    seed: int = 0,
    controller: str = "random",
    overrides: tuple[str, ...] = (),
    prefix: str = "spikeloop",
    step_ns: int = 2_000_000,
    chunk_size: int = 1 << 20,
    t0_ns: int = 1_700_000_000_000_000_000,
) -> dict:
    """Run one closed loop in-process and record it as the recorder would.

    Returns what was written: per-topic counts, the records in order, the
    fires of the equivalent ``episode.run`` and the "end" summary.
    """
    cfg = config.load(preset, list(overrides))
    net = generate(cfg, seed)
    k = Keys(prefix)
    plant = Plant(cfg, net)
    ctl = controllers.make(cfg, net, seed, controller)
    ctl.reset()
    obs = UObserver(net.n, plant.p)
    written: list[tuple[str, str | None, bytes, int]] = []
    clock = [t0_ns]

    def emit(topic: str, msg=None, raw: bytes | None = None, gap: int = step_ns // 4) -> None:
        clock[0] += gap
        if msg is not None:
            written.append((topic, msg.SCHEMA_NAME, messages.encode(msg), clock[0]))
        else:
            written.append((topic, None, raw, clock[0]))

    def potentials() -> None:
        s = plant.state.k
        emit(k.potentials, Potentials(s, (s - cfg.init.steps) * cfg.neuron.dt, plant.state.v.copy()))

    info = RunInfo(cfg.to_json(), json.dumps(net.to_dict()), net.fingerprint(), seed, "test")
    emit(k.runinfo, info)
    emit(k.events, Event(0, -cfg.init.steps * cfg.neuron.dt, "plant", "start", ""))
    emit(f"{prefix}/notes", raw=b"free-form text from some other tool")
    all_n = np.arange(net.n, dtype=np.uint32)
    for s, cur in enumerate(plant.init_currents(seed)):
        potentials()
        obs.observe(s, plant.state.v)
        plant.advance(cur)
        emit(k.applied, Currents(s, all_n, cur, 0.0))
    k0 = cfg.init.steps
    ctrl = net.ctrl.astype(np.uint32)
    for step in range(cfg.n_steps):
        potentials()
        v = plant.state.v.copy()
        u_hat = obs.observe(k0 + step, v)
        i_ctrl = np.clip(np.asarray(ctl.act(step, v, u_hat), dtype=np.float64), cfg.controller.u_min, cfg.controller.u_max)
        solve = 0.25 + 0.01 * step
        emit(k.currents, Currents(k0 + step, ctrl, i_ctrl, solve))
        if step == 0:  # what a controller facing an executor next to the plant also sends; readers pass it over
            emit(k.plans, messages.Plan(k0, k0 + 1, 1, ctrl, i_ctrl.copy(), solve, 1))
        plant.apply_control(i_ctrl)
        emit(k.applied, Currents(k0 + step, ctrl, i_ctrl, 0.0))
        if step % 5 == 4:
            emit(k.diagnostics, Diagnostics(k0 + step + 1, (step + 1) * cfg.neuron.dt, "plant",
                                            ["late", "missing", "rejected"], np.array([0, 0, step // 5], np.uint64)))
    potentials()
    ep = episode.run(cfg, seed, controller)
    end = {"fires": ep.fires.as_dict(), "objective": ep.objective, "success": ep.success, "steps": cfg.n_steps}
    emit(k.events, Event(plant.state.k, cfg.n_steps * cfg.neuron.dt, "plant", "end", json.dumps(end)))

    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, chunk_size=chunk_size)
        w.start(profile=messages.MCAP_PROFILE, library="spikeloop-test")
        run_md = {
            "config_json": cfg.to_json(), "network_json": json.dumps(net.to_dict()), "fingerprint": net.fingerprint(),
            "seed": str(seed), "prefix": prefix, "version": "test", "started_at": "2026-01-01T00:00:00Z",
        }
        w.add_metadata(name=RUN_METADATA, data=run_md)
        for name, key in (("config.json", "config_json"), ("network.json", "network_json")):
            w.add_attachment(create_time=t0_ns, log_time=t0_ns, name=name, media_type="application/json",
                             data=run_md[key].encode())
        schema_ids = {}
        for cls in messages.ALL_TYPES:
            name, enc, data = messages.schema_record(cls)
            schema_ids[name] = w.register_schema(name=name, encoding=enc, data=data)
        channels, seq = {}, {}
        for topic, schema, data, t in written:
            if topic not in channels:
                enc, sid = (UNKNOWN_ENCODING, 0) if schema is None else (messages.ENCODING, schema_ids[schema])
                channels[topic] = w.register_channel(topic=topic, message_encoding=enc, schema_id=sid,
                                                     metadata=messages.MCAP_CHANNEL_METADATA)
                seq[topic] = 0
            seq[topic] += 1
            w.add_message(channel_id=channels[topic], log_time=t, data=data, publish_time=t - 50_000,
                          sequence=seq[topic])
        w.finish()
    counts: dict[str, int] = {}
    for topic, *_ in written:
        counts[topic] = counts.get(topic, 0) + 1
    return {"cfg": cfg, "net": net, "episode": ep, "counts": counts, "written": written, "end": end}


def spikeloop_run(out: Path, seed: int = 3, controller: str = "default", timeout: float = 120) -> dict:
    """A real run: plant, controller and recorder as processes over Zenoh (`spikeloop run`).

    Returns the fires of the Table I the run printed and the recorder's message count.
    """
    proc = subprocess.run(
        [sys.executable, "-m", "spikeloop", "run", "paper-n15", "--seed", str(seed), "--controller", controller,
         "--out", str(out)],
        capture_output=True, text=True, timeout=timeout, cwd=Path(__file__).resolve().parent.parent,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    text = proc.stdout + proc.stderr
    v1 = re.search(r"V1 fires\s+(\d+)\s+(\d+)", text)
    v2 = re.search(r"V2 fires\s+(\d+)\s+(\d+)", text)
    count = re.search(r"recorder\s+\| finished \([^)]*\): (\d+) messages", text)
    assert v1 and v2 and count, text
    return {
        "fires": {"v1_i1": int(v1[1]), "v1_i2": int(v1[2]), "v2_i1": int(v2[1]), "v2_i2": int(v2[2])},
        "messages": int(count[1]),
        "output": text,
    }


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    path = tmp_path_factory.mktemp("real") / "run.mcap"
    return path, spikeloop_run(path)


@pytest.mark.slow  # starts a process
def test_real_run_report_equals_what_the_run_printed_and_the_in_process_run(real, capsys):
    path, ran = real
    assert cli.main(["report", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    cfg = config.load("paper-n15")
    ep = episode.run(cfg, 3, "default")
    assert out["fires"] == ran["fires"] == ep.fires.as_dict()
    assert out["objective"] == ep.objective and out["success"] == ep.success
    assert out["complete"] and out["end_event_agrees"] is True
    assert out["solve_ms"]["count"] == cfg.n_steps
    m1, m2 = ep.fires.margins
    assert out["margins"] == {"i1": m1, "i2": m2}
    line = f"margins: I1 (V1 - V2) {m1}, I2 (V2 - V1) {m2}  (the paper's: 6, 12)"
    assert line in ran["output"]
    assert cli.main(["report", str(path)]) == 0 and line in capsys.readouterr().out


@pytest.mark.slow  # starts a process
def test_real_run_info_counts_and_ros2_decoding(real, capsys):
    path, ran = real
    assert cli.main(["info", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["finished"] and out["messages"] == ran["messages"]
    k = Keys(out["run"]["prefix"])
    counts = {t: v["count"] for t, v in out["topics"].items()}
    cfg = config.load("paper-n15")
    assert counts[k.potentials] == cfg.init.steps + cfg.n_steps + 1
    assert counts[k.applied] == cfg.init.steps + cfg.n_steps
    assert counts[k.currents] == cfg.n_steps
    r = open_recording(path)
    with open(path, "rb") as f:
        ros = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert len(ros) == len(r.records)
    for x, (schema, _, _, theirs) in zip(r.records, ros):
        ours = x.decode()
        assert schema.name == x.schema_name
        for name in (f.name for f in dataclasses.fields(ours)):
            assert np.array_equal(np.asarray(getattr(ours, name)), np.asarray(getattr(theirs, name)))


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    made = write_recording(path, chunk_size=2048)
    return path, made


def test_reading_agrees_with_the_mcap_library_and_mcap_ros2(rec):
    path, made = rec
    r = open_recording(path)
    assert r.finished and r.lost_bytes == 0
    assert [(x.topic, x.data, x.log_time) for x in r.records] == [(t, d, ts) for t, _, d, ts in made["written"]]
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = [(x, x.decode()) for x in r.records if x.schema_name is not None]
        ros = list(reader.iter_decoded_messages(topics=sorted({x.topic for x, _ in decoded})))
    assert len(ros) == len(decoded)
    seen_schemas = set()
    for (x, ours), (schema, channel, message, theirs) in zip(decoded, ros):
        assert channel.topic == x.topic and schema.name == x.schema_name
        seen_schemas.add(schema.name)
        for name in (f.name for f in dataclasses.fields(ours)):
            a, b = getattr(ours, name), getattr(theirs, name)
            if isinstance(a, np.ndarray):
                assert np.array_equal(a, np.asarray(b)), (x.topic, name)
            else:
                assert a == b, (x.topic, name)
    assert seen_schemas == set(messages.BY_SCHEMA_NAME)


def test_run_metadata_and_trajectory_match_the_in_process_run(rec):
    path, made = rec
    r = open_recording(path)
    meta = r.run()
    assert meta.config == made["cfg"] and meta.seed == 0 and meta.prefix == "spikeloop"
    assert meta.network.fingerprint() == made["net"].fingerprint()
    traj = r.trajectory(meta)
    ep = made["episode"]
    assert traj.complete
    np.testing.assert_array_equal(traj.v, ep.v)
    np.testing.assert_array_equal(traj.requested, ep.i_ctrl)
    np.testing.assert_array_equal(traj.applied, ep.i_ctrl)
    assert r.fires(meta, traj) == ep.fires
    assert r.end_summary() == made["end"]
    assert r.counters() == {"plant": {"late": 0, "missing": 0, "rejected": (made["cfg"].n_steps // 5) - 1}}


def test_info_counts_equal_the_messages_written(rec, capsys):
    path, made = rec
    assert cli.main(["info", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {t: v["count"] for t, v in out["topics"].items()} == made["counts"]
    assert out["messages"] == sum(made["counts"].values())
    assert out["finished"] is True
    assert out["topics"]["spikeloop/plant/potentials"]["schema"] == Potentials.SCHEMA_NAME
    assert out["topics"]["spikeloop/notes"]["encoding"] == UNKNOWN_ENCODING
    assert out["run"]["n"] == 15 and out["run"]["seed"] == 0 and out["run"]["preset"] == "paper-n15"
    assert out["steps"]["control"] == made["cfg"].n_steps
    assert cli.main(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "spikeloop/plant/potentials" in text and "finished" in text
    c = made["cfg"].controller
    assert out["run"]["inputs"] == [c.u_min, c.u_max]
    assert f"input bounds [{c.u_min:g}, {c.u_max:g}] (controller.u_min, u_max)" in text


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_report_table_and_plots(rec, tmp_path, capsys):
    path, made = rec
    plots = tmp_path / "plots"
    assert cli.main(["report", str(path), "--plots", str(plots), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    ep = made["episode"]
    assert out["fires"] == ep.fires.as_dict()
    assert out["objective"] == ep.objective and out["success"] == ep.success
    assert out["steps"] == made["cfg"].n_steps
    assert out["end_event_agrees"] is True
    assert out["solve_ms"]["count"] == made["cfg"].n_steps
    c = made["cfg"].controller
    assert out["inputs"] == {"u_min": c.u_min, "u_max": c.u_max,
                             "requested": [float(ep.i_ctrl.min()), float(ep.i_ctrl.max())]}
    files = [Path(p) for p in out["plots"]]
    assert {p.name for p in files} == set(report_cmd.PLOTS)
    for p in files:
        assert p.stat().st_size > 1000
        assert _png_size(p) == report_cmd.PLOTS[p.name]
    assert cli.main(["report", str(path)]) == 0
    text = capsys.readouterr().out
    assert "5-9" in text and "10-14" in text and f"objective {ep.objective}" in text
    assert f"inputs: the plant's bounds [{c.u_min:g}, {c.u_max:g}] (controller.u_min, u_max), requested [" in text


def test_report_of_a_different_controller_differs(tmp_path, capsys):
    # The table is computed, not a constant: two controllers, two tables.
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    ma = write_recording(a, controller="none")
    mb = write_recording(b, controller="constant")
    assert ma["episode"].fires != mb["episode"].fires
    for path, made in ((a, ma), (b, mb)):
        assert cli.main(["report", str(path), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["fires"] == made["episode"].fires.as_dict()


def _stream_messages(data: bytes) -> list[tuple]:
    out = []
    for r in StreamReader(io.BytesIO(data)).records:
        if type(r).__name__ == "Message":
            out.append((r.channel_id, r.log_time, r.sequence, bytes(r.data)))
    return out


def test_recover_yields_a_readable_prefix_at_any_cut(tmp_path, capsys):
    src = tmp_path / "long.mcap"
    write_recording(src, overrides=("task.t_e=60", "task.t_s=30"), chunk_size=1500)
    whole = src.read_bytes()
    original = [(r.topic, r.log_time, r.sequence, r.data) for r in open_recording(src).records]
    rng = random.Random(1234)
    cuts = sorted(rng.sample(range(8, len(whole)), 50))
    kept_counts = []
    for i, cut in enumerate(cuts):
        broken, fixed = tmp_path / f"cut{i}.mcap", tmp_path / f"fixed{i}.mcap"
        broken.write_bytes(whole[:cut])
        assert open_recording(broken).finished is False
        assert cli.main(["recover", str(broken), str(fixed)]) == 0
        with open(fixed, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary() is not None
            got = [(c.topic, m.log_time, m.sequence, bytes(m.data)) for _, c, m in reader.iter_messages()]
            md = {m.name: m.metadata for m in reader.iter_metadata()}
        assert got == original[: len(got)]
        if cut > len(whole) // 2:
            assert RUN_METADATA in md and len(got) > 0
        kept_counts.append(len(got))
    assert kept_counts == sorted(kept_counts)
    assert kept_counts[-1] > kept_counts[0]
    report = capsys.readouterr().out
    assert "kept" in report and "bytes" in report


def test_recover_of_a_finished_file_keeps_everything(rec, tmp_path, capsys):
    path, made = rec
    fixed = tmp_path / "same.mcap"
    assert cli.main(["recover", str(path), str(fixed)]) == 0
    a, b = open_recording(path), open_recording(fixed)
    assert [(r.topic, r.data, r.log_time, r.publish_time, r.sequence, r.encoding) for r in a.records] == [
        (r.topic, r.data, r.log_time, r.publish_time, r.sequence, r.encoding) for r in b.records
    ]
    assert b.metadata == a.metadata and b.attachments == a.attachments
    assert "lost 0 bytes" in capsys.readouterr().out


def test_truncated_recording_reads_as_far_as_it_goes(rec, tmp_path, capsys):
    path, made = rec
    whole = path.read_bytes()
    broken = tmp_path / "half.mcap"
    broken.write_bytes(whole[: len(whole) * 2 // 3])
    s = scan(broken)
    assert not s.footer and s.lost_bytes > 0
    r = open_recording(broken)
    assert not r.finished and 0 < len(r.records) < len(made["written"])
    assert r.run().config == made["cfg"]
    traj = r.trajectory()
    assert not traj.complete
    assert cli.main(["info", str(broken), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["finished"] is False and out["lost_bytes"] == s.lost_bytes
    assert cli.main(["report", str(broken), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["complete"] is False


def test_identify_and_replay_flag_a_truncated_recording_as_info_does(tmp_path, capsys, prefix):
    path = tmp_path / "long.mcap"
    write_recording(path, overrides=("task.t_s=60", "task.t_e=120"), chunk_size=4096)
    whole = path.read_bytes()
    cut = tmp_path / "half.mcap"
    cut.write_bytes(whole[: len(whole) // 2])
    assert cli.main(["info", str(cut)]) == 0
    flag = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("file: "))[6:].split(" - ")[0]
    assert flag.startswith("TRUNCATED (")
    model = tmp_path / "m.json"
    assert cli.main(["identify", str(cut), "--out", str(model)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0] and "--allow-truncated" in err[0], err
    assert not model.exists()
    assert cli.main(["identify", str(cut), "--out", str(model), "--allow-truncated"]) == 0
    assert flag in capsys.readouterr().out and model.exists()
    assert cli.main(["replay", str(cut), "--prefix", prefix, "--no-wait", "--linger", "0", "--as-fast-as-possible"]) == 0
    said = capsys.readouterr().err
    assert f"warning: {cut} is {flag}" in said and "replayed " in said, said


def test_a_damaged_chunk_behind_a_valid_index_is_an_error_not_a_wrong_report(rec, tmp_path, capsys):
    path, _ = rec
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    ci = chunks[len(chunks) // 2]  # one of the potentials' chunks, which every command reads
    middle = ci.chunk_start_offset + ci.chunk_length // 2  # inside the chunk's records, its index intact
    data[middle:middle + 8] = b"\xff" * 8
    broken = tmp_path / "flipped.mcap"
    broken.write_bytes(bytes(data))
    for argv in (["info", str(broken)], ["report", str(broken)]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert "unreadable chunk" in err and len(err.strip().splitlines()) == 1
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(broken), str(fixed)]) == 0
    assert f"skipped a damaged chunk at byte {ci.chunk_start_offset}" in capsys.readouterr().out
    # the chunks after the damaged one are kept, and only its messages are lost
    key = lambda r: (r.topic, r.data, r.log_time, r.sequence)  # noqa: E731
    before, after = [key(r) for r in open_recording(path).records], [key(r) for r in open_recording(fixed).records]
    assert set(after) <= set(before) and len(after) < len(before)
    later = [k for k in before if k[2] > ci.message_end_time]
    assert later and set(later) <= set(after)
    assert cli.main(["report", str(fixed), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["complete"] is False  # the lost steps are said, not scored as silence


def test_not_an_mcap_file_is_an_error(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"hello world" * 10)
    assert cli.main(["info", str(bad)]) == 2
    assert cli.main(["recover", str(bad), str(tmp_path / "out.mcap")]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


@pytest.mark.slow  # starts a process
def test_cli_dispatch_runs_info(rec):
    path, _ = rec
    out = subprocess.run([sys.executable, "-m", "spikeloop", "info", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "paper-n15" in out.stdout


def test_foxglove_layout_paths_name_recorded_topics_and_fields():
    layout = json.loads((Path(__file__).resolve().parent.parent / "recordings" / "foxglove-layout.json").read_text())
    k = Keys("spikeloop")
    schema_of = {k.potentials: Potentials, k.currents: Currents, k.applied: Currents, k.diagnostics: Diagnostics,
                 k.events: Event, k.runinfo: RunInfo}
    paths = []
    for panel_id, panel in layout["configById"].items():
        paths += [p["value"] for p in panel.get("paths", [])]
        if "topicPath" in panel:
            paths.append(panel["topicPath"])
    assert len(paths) > 10
    panels = set(layout["configById"])

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert set(leaves(layout["layout"])) == panels
    for p in paths:
        m = re.fullmatch(r'"([^"]+)"(?:\.(\w+)(?:\[(\d+)\])?)?', p)
        assert m, p
        topic, fname, index = m.groups()
        assert topic in schema_of, p
        if fname:
            assert fname in {f.name for f in dataclasses.fields(schema_of[topic])}, p
        if index is not None:
            assert int(index) < 15


def test_recover_says_what_a_damaged_chunk_took_with_it_when_there_is_no_summary(tmp_path, capsys):
    """A killed writer's file: the channel record sits in the first chunk only, so its damage orphans the rest."""
    part = tmp_path / "b.mcap.part"
    with open(part, "wb") as f:
        w = Writer(f, chunk_size=200)
        w.start(profile="", library="test")
        cid = w.register_channel(topic="t", message_encoding="json",
                                 schema_id=w.register_schema(name="x", encoding="jsonschema", data=b"{}"))
        for i in range(50):
            w.add_message(channel_id=cid, log_time=i, publish_time=i, data=b'{"a": %d}' % i)
    data = bytearray(part.read_bytes())
    first = data.index(bytes([Opcode.CHUNK]), len(MAGIC))
    data[first + 60] ^= 0xFF  # inside the first chunk's compressed records
    part.write_bytes(bytes(data))
    assert cli.main(["recover", str(tmp_path / "b.mcap"), str(tmp_path / "fixed.mcap")]) == 1
    err = capsys.readouterr().err
    assert "no message could be kept" in err and "whose channel record was in one" in err, err
    assert not (tmp_path / "fixed.mcap").exists()
