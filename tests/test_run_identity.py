"""Every sample knows its run: no node uses, applies or records a sample of another run.

The plant mints a run id at start; the controller and the recorder bind to
the run whose RunInfo they accepted.  These tests put a second run on the
prefix in the ways a person can: a plant killed and another started in its
place, a stranger publishing under another run id mid-run, a replay onto a
live prefix.
"""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest
import zenoh

from spikeloop.messages import Currents, Event, EventKind, Keys, NodeName, Potentials, encode, zenoh_encoding
from spikeloop.nodes import runtime
from spikeloop.tools.cli import main as cli_main
from spikeloop.tools.recording import open_recording

from .conftest import REPO

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions

START_S = 90  # start-up on a loaded machine, never the verdict
LEGACY = REPO / "tests" / "data" / "before-run-ids.mcap"  # recorded by main at 4e6d44e, before run ids


def plant(spawn, prefix, seed, *endpoint, extra=(), label=None):
    return spawn.node("plant", *endpoint, "--prefix", prefix, "--config", "paper-n15", "--seed", str(seed),
                      *extra, label=label)


def error_lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if "error:" in ln]


def kill9(p) -> None:
    os.kill(p.popen.pid, signal.SIGKILL)
    p.popen.wait(10)


def test_a_controller_never_drives_the_plant_started_in_place_of_its_own(spawn, port, prefix):
    """Reproduction 1: the plant the controller asked is killed, another (seed 5) starts on its port."""
    at = ("--listen", f"tcp/127.0.0.1:{port}")
    first = plant(spawn, prefix, 0, *at, extra=("--no-recorder", "--t-end", "50"), label="plant-a")
    first.wait_for_text("waiting for controller", START_S)
    ctl = spawn.node("controller", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--wait-timeout", "60")
    ctl.wait_for_text("the plant answered", START_S)
    kill9(first)
    second = plant(spawn, prefix, 5, *at, extra=("--no-recorder", "--t-end", "50", "--wait-timeout", "8"),
                   label="plant-b")
    assert ctl.wait(START_S) == 1, ctl.err
    lines = error_lines(ctl.err)
    assert len(lines) == 1 and "went away before the run started" in lines[0], ctl.err
    assert "controlling network" not in ctl.err
    # the new plant never stepped with it: it gives up waiting for a controller of its own run
    assert second.wait(START_S) == 1, second.err
    assert "stepping:" not in second.err and "gave up" in second.err, second.err
    assert "Traceback" not in ctl.err + second.err


def test_a_recorder_never_writes_the_run_of_the_plant_started_in_place_of_its_own(spawn, port, prefix, tmp_path):
    """Reproduction 2: the plant is killed while the recorder waits for the controller, another starts."""
    at = ("--listen", f"tcp/127.0.0.1:{port}")
    out = tmp_path / "c2b.mcap"
    first = plant(spawn, prefix, 0, *at, extra=("--t-end", "100"), label="plant-a")
    first.wait_for_text("waiting for controller", START_S)
    rec = spawn.node("recorder", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--out", str(out),
                     "--wait-timeout", "60")
    rec.wait_for_text("waiting for controller", START_S)
    kill9(first)
    second = plant(spawn, prefix, 5, *at, extra=("--t-end", "100", "--wait-timeout", "10"), label="plant-b")
    second.wait_for_text("waiting for", START_S)
    ctl = spawn.node("controller", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--wait-timeout", "60")
    assert rec.wait(START_S) == 1, rec.err
    lines = error_lines(rec.err)
    assert lines and "went away before the run started" in lines[0], rec.err
    # nothing of either run under the name: no steps of its own run were recorded
    assert not out.exists() and not list(tmp_path.glob("*.part")), list(tmp_path.iterdir())
    assert second.wait(START_S) == 1 and "stepping:" not in second.err, second.err
    ctl.close()
    assert "Traceback" not in rec.err + second.err


def test_samples_of_another_run_are_neither_used_nor_recorded(spawn, port, prefix, tmp_path):
    """A stranger publishes potentials (for a step ahead), an end event and currents under another run id,
    mid-run: the controller answers none of it and goes on, the plant applies none of it, the recorder
    writes none of it, and each counts them."""
    at = ("--connect", f"tcp/127.0.0.1:{port}")
    out = tmp_path / "run.mcap"
    k, n_steps, k0 = Keys(prefix), 300, 10
    p = plant(spawn, prefix, 0, "--listen", f"tcp/127.0.0.1:{port}", extra=("--t-end", str(n_steps)))
    rec = spawn.node("recorder", *at, "--prefix", prefix, "--out", str(out))
    ctl = spawn.node("controller", *at, "--prefix", prefix, "--controller", "random")
    ses = zenoh.open(runtime.zenoh_config(connect=[f"tcp/127.0.0.1:{port}"]))
    sent = []
    seen = []

    def intrude(sample):
        seen.append(1)
        if sent or len(seen) < k0 + 20:
            return
        sent.append(1)
        late = k0 + n_steps - 1  # a step the run reaches last: answering it now would be visible
        ses.put(k.potentials, encode(Potentials(late, 0.0, np.full(15, -60.0), run_id="intruder-1")),
                encoding=zenoh_encoding(Potentials))
        ses.put(k.events, encode(Event(late, 0.0, NodeName.PLANT, EventKind.END, "{}", run_id="intruder-1")),
                encoding=zenoh_encoding(Event))
        ses.put(k.currents, encode(Currents(late, np.arange(5, dtype=np.uint32), np.full(5, 40.0), 0.0,
                                            run_id="intruder-1")), encoding=zenoh_encoding(Currents))

    try:
        sub = ses.declare_subscriber(k.potentials, intrude)  # noqa: F841
        assert p.wait(START_S) == 0, p.err
        assert ctl.wait(START_S) == 0, ctl.err
        assert rec.wait(START_S) == 0, rec.err
    finally:
        ses.close()
    assert sent, "the intruder never saw the run"
    summary = json.loads(p.out.strip().splitlines()[-1].split(" ", 1)[1])
    assert summary["counters"]["accepted"] == n_steps
    assert summary["counters"].get("foreign_run", 0) >= 1  # the intruder's currents
    assert "ignoring" in ctl.err and "intruder-1" in ctl.err
    r = open_recording(out)
    run_id = r.run().run_id
    assert run_id and run_id.startswith(summary["fingerprint"])
    assert set(r.run_ids) == {run_id} and r.mixed_runs() is None
    counters = r.counters()
    assert counters["recorder"]["foreign_run"] >= 3  # potentials, event, currents
    assert counters["controller"]["foreign_run"] >= 2  # potentials, event
    answered = [int(m.step) for _, m in r.decoded(k.currents, Currents)]
    assert answered == list(range(k0, k0 + n_steps))  # each step once, in order: the stranger's step too late


def test_replay_refuses_a_prefix_with_a_live_run(spawn, port, prefix):
    """Reproduction 3: a replay onto a live prefix, plain or standing in for the plant, is refused."""
    p = plant(spawn, prefix, 0, "--listen", f"tcp/127.0.0.1:{port}", extra=("--no-recorder",))
    p.wait_for_text("waiting for controller", START_S)
    at = ("--prefix", prefix, "--connect", f"tcp/127.0.0.1:{port}")
    for extra in (("--as-fast-as-possible",), ("--replace", "plant")):
        r = spawn.node("replay", str(LEGACY), *at, *extra, label=f"replay{extra[0]}")
        assert r.wait(START_S) == 2, r.err
        lines = error_lines(r.err)
        assert len(lines) == 1 and "a live run is on prefix" in lines[0], r.err
        assert "Traceback" not in r.err
    assert p.popen.poll() is None  # the live run is left alone


def test_replay_publishes_under_a_run_id_of_its_own(spawn, port, prefix):
    """An old recording (no run ids) replays with a fresh run id on every spikeloop message."""
    ses = zenoh.open(runtime.zenoh_config(listen=[f"tcp/127.0.0.1:{port}"]))
    got = []
    try:
        sub = ses.declare_subscriber(f"{prefix}/plant/potentials", lambda s: got.append(s.payload.to_bytes()))  # noqa: F841
        r = spawn.node("replay", str(LEGACY), "--prefix", prefix, "--connect", f"tcp/127.0.0.1:{port}",
                       "--topics", "plant/potentials", "--as-fast-as-possible")
        assert r.wait(START_S) == 0, r.err
        time.sleep(0.5)
    finally:
        ses.close()
    from spikeloop.messages import decode

    runs = {decode(b, Potentials).run_id for b in got}
    assert len(got) == 41 and len(runs) == 1 and "" not in runs, (len(got), runs)
    assert runs.pop() in r.err  # it says which


def test_a_recording_made_before_run_ids_still_reads(capsys):
    assert cli_main(["info", str(LEGACY), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["mixed_runs"] is None and info["run"]["run_id"] == "" and info["steps"]["control"] == 30
    assert cli_main(["report", str(LEGACY), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    end = open_recording(LEGACY).end_summary()
    assert report["fires"] == end["fires"] and report["objective"] == end["objective"]


def test_a_file_with_samples_of_two_runs_is_flagged(tmp_path, capsys):
    """A recorder writes one run; a file pieced together from two (here: written directly) says so."""
    from spikeloop.messages import RunInfo
    from spikeloop.nodes.recorder import RecordingWriter

    src = open_recording(LEGACY)
    path = tmp_path / "mixed.mcap"
    w = RecordingWriter(path)
    info = None
    for rec in src.iter_records():
        msg = rec.decode()
        if msg is None:
            continue
        if isinstance(msg, RunInfo):
            msg.run_id, info = "run-a", msg
        else:
            msg.run_id = "run-b" if isinstance(msg, Potentials) and msg.step % 2 else "run-a"
        w.add(rec.topic, str(zenoh_encoding(type(msg))), encode(msg), rec.log_time, rec.publish_time)
    w.run_info(info, src.run().prefix)
    assert w.finish(lambda _: None)
    assert cli_main(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "MIXED RUNS: messages of 2 runs" in text and "run-b: 20" in text, text
    assert cli_main(["report", str(path)]) == 0
    assert "MIXED RUNS" in capsys.readouterr().out


def test_a_second_recorder_on_a_prefix_refuses_to_start(spawn, port, prefix, tmp_path):
    at = ("--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix)
    p = plant(spawn, prefix, 0, "--listen", f"tcp/127.0.0.1:{port}", extra=("--t-end", "20000", "--progress", "0"))
    first = spawn.node("recorder", *at, "--out", str(tmp_path / "a.mcap"), label="recorder-a")
    ctl = spawn.node("controller", *at, "--controller", "random")
    p.wait_for_text("stepping:", START_S)
    second = spawn.node("recorder", *at, "--out", str(tmp_path / "b.mcap"), label="recorder-b")
    assert second.wait(START_S) == 1, second.err
    lines = error_lines(second.err)
    assert len(lines) == 1 and "a recorder is already running" in lines[0], second.err
    assert not (tmp_path / "b.mcap").exists() and not (tmp_path / "b.mcap.part").exists()
    assert first.popen.poll() is None and p.popen.poll() is None  # the run goes on
    p.interrupt()
    assert p.wait(START_S) == 130, p.err  # stopped by the signal
    first.wait(START_S)
    assert (tmp_path / "a.mcap").exists(), first.err  # the first recorder finished its file
    ctl.close()
