"""The distributed closed loop: plant, controller and recorder as separate processes over Zenoh."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from spikeloop.messages import Currents, Diagnostics, Event, Keys, Potentials, decode, encode
from spikeloop import config, episode
from spikeloop.network import generate
from spikeloop.objective import fire_counts

from .conftest import REPO, launch

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions

CFG = config.load("paper-n15")
INIT, N = CFG.init.steps, CFG.n_steps


def read(path):
    """(summary, metadata, {topic: [(schema name, message)]}) of a recording."""
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        topics: dict[str, list] = {}
        for sc, ch, m in r.iter_messages(log_time_order=False):
            topics.setdefault(ch.topic, []).append((sc.name if sc else None, m))
    return summary, meta, topics


def by_suffix(topics, suffix):
    """The messages of the one topic ending in `suffix` (the launcher picks the prefix)."""
    (key,) = [t for t in topics if t.endswith("/" + suffix)]
    return topics[key]


def decoded(topics, suffix, cls):
    return [decode(m.data, cls) for _, m in by_suffix(topics, suffix)]


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    """One lock-step paper-n15 run with the real default controller, shared by the tests below.

    Seed 1: its first plan is predicted to succeed, so the first solve does not
    search on for half a minute as on seed 0 (each run below would pay it)."""
    d = tmp_path_factory.mktemp("paper")
    rc, out, err = launch(["paper-n15", "--seed", "1", "--out", str(d / "a.mcap")], 150, d)
    return {"rc": rc, "out": out, "err": err, "path": d / "a.mcap", "dir": d}


def test_lockstep_paper_run_exits_0_with_a_finished_recording(paper_run):
    assert paper_run["rc"] == 0, paper_run["err"][-3000:]
    out = paper_run["out"]
    assert "Table I" in out and "V1 fires" in out and "objective" in out and "solve time over 20 steps" in out
    summary, meta, topics = read(paper_run["path"])
    assert summary is not None
    assert {"config_json", "network_json", "fingerprint", "seed", "prefix", "version", "started_at"} <= set(
        meta["spikeloop.run"]
    )
    assert [p.step for p in decoded(topics, "plant/potentials", Potentials)] == list(range(INIT + N + 1))
    assert [c.step for c in decoded(topics, "controller/currents", Currents)] == list(range(INIT, INIT + N))
    assert [c.step for c in decoded(topics, "plant/applied", Currents)] == list(range(INIT + N))
    assert all(sc == "spikeloop_msgs/msg/Potentials" for sc, _ in by_suffix(topics, "plant/potentials"))


def test_distributed_run_equals_the_in_process_episode(paper_run):
    assert paper_run["rc"] == 0
    _, meta, topics = read(paper_run["path"])
    ep = episode.run(config.from_json(meta["spikeloop.run"]["config_json"]), 1)
    v = np.array([p.v for p in decoded(topics, "plant/potentials", Potentials)])[INIT:]
    np.testing.assert_array_equal(v, ep.v)  # bit for bit, not approximately
    applied = np.array([c.amplitude for c in decoded(topics, "plant/applied", Currents)[INIT:]])
    np.testing.assert_array_equal(applied, ep.i_ctrl)
    assert fire_counts(v, CFG, ep.net.v1, ep.net.v2) == ep.fires
    (end,) = [e for e in decoded(topics, "events", Event) if e.kind == "end"]
    assert json.loads(end.detail)["fires"] == ep.fires.as_dict()
    assert f"objective {ep.objective} " in paper_run["out"]


def test_two_lockstep_runs_have_identical_payloads(paper_run):
    assert paper_run["rc"] == 0
    d = paper_run["dir"]
    rc, _, err = launch(["paper-n15", "--seed", "1", "--out", str(d / "b.mcap")], 150, d)
    assert rc == 0, err[-3000:]
    _, _, a = read(paper_run["path"])
    _, _, b = read(d / "b.mcap")
    # Byte for byte but for the run id (each run mints its own) and solve_ms (a wall-clock measurement).
    def payloads(topics, suffix, cls):
        out = []
        for _, m in by_suffix(topics, suffix):
            msg = decode(m.data, cls)
            assert msg.run_id
            msg.run_id = ""
            if cls is Currents:
                msg.solve_ms = 0.0
            out.append(encode(msg))
        return out

    assert payloads(a, "plant/potentials", Potentials) == payloads(b, "plant/potentials", Potentials)
    for suffix in ("controller/currents", "plant/applied"):
        da, db = (payloads(t, suffix, Currents) for t in (a, b))
        assert da == db and len(da) > 0


# Long enough that a controller slowed at its start by a busy machine still answers some steps in time.
RT_STEPS = 200


def test_realtime_run_reports_its_clock_counters(tmp_path):
    path = tmp_path / "rt.mcap"
    rc, out, err = launch(
        ["paper-n15", "--clock", "realtime", "--t-end", str(RT_STEPS), "--controller", "random", "--out", str(path)],
        120, tmp_path,
    )
    assert rc == 0, err[-3000:]
    assert "clock realtime" in out and '"late"' in out and '"missing"' in out
    summary, _, topics = read(path)
    assert summary is not None
    diag = decoded(topics, "plant/diagnostics", Diagnostics)[-1]
    counts = dict(zip(diag.names, diag.counts.tolist()))
    assert {"late", "missing", "held", "zeroed", "overrun", "accepted"} <= set(counts)
    # Every control step either had its own input or is counted as missing.
    assert counts["accepted"] + counts["missing"] == RT_STEPS
    (end,) = [e for e in decoded(topics, "events", Event) if e.kind == "end"]
    assert json.loads(end.detail)["counters"] == counts
    # The counts are those of what was applied: the controller's own currents
    # (its solve_ms identifies the message), the last of them held for at most
    # clock.staleness_ms, or zero.
    sent = {int(c.step): c for c in decoded(topics, "controller/currents", Currents)}
    applied = decoded(topics, "plant/applied", Currents)[INIT:]
    assert [int(a.step) for a in applied] == list(range(INIT, INIT + RT_STEPS))
    accepted, held, zeroed, last = set(), 0, 0, None
    for a in applied:
        s, own = int(a.step), sent.get(int(a.step))
        if own is not None and a.solve_ms == own.solve_ms and np.array_equal(a.amplitude, own.amplitude):
            accepted.add(s)
            last = own
        elif last is not None and (s - last.step) * CFG.neuron.dt <= CFG.clock.staleness_ms:
            assert a.solve_ms == last.solve_ms and np.array_equal(a.amplitude, last.amplitude), f"step {s} not held"
            held += 1
        else:
            assert not a.amplitude.any() and a.solve_ms == 0.0, f"step {s}: stale or missing input applied"
            zeroed += 1
    assert (counts["accepted"], counts["held"], counts["zeroed"]) == (len(accepted), held, zeroed)
    # A message that missed its step is late, unless it came after the plant's last step.
    assert counts["late"] <= len(set(sent) - accepted)


# What each node logs once its session is open and it waits for the others.
READY = {"plant": "waiting for", "recorder": "asking the plant", "controller": "asking the plant"}


@pytest.mark.parametrize("order", list(itertools.permutations(("plant", "recorder", "controller"))), ids="-".join)
def test_nothing_is_lost_whatever_order_the_nodes_start_in(spawn, port, prefix, tmp_path, order):
    """Each node starts only once the ones before it are up and waiting; the first listens, the others connect."""
    path = tmp_path / "order.mcap"
    ep = f"tcp/127.0.0.1:{port}"
    argv = {
        "plant": ["--prefix", prefix, "--set", "controller.name=constant", "--progress", "0"],
        "recorder": ["--prefix", prefix, "--out", str(path)],
        "controller": ["--prefix", prefix],
    }
    procs = {}
    for i, name in enumerate(order):
        procs[name] = spawn.node(name, "--listen" if i == 0 else "--connect", ep, *argv[name])
        procs[name].wait_for_text(READY[name], 60)
    plant, ctl, rec = procs["plant"], procs["controller"], procs["recorder"]
    assert plant.wait(90) == 0, plant.err[-3000:]
    assert ctl.wait(20) == 0 and rec.wait(20) == 0, rec.err[-2000:]
    summary, _, topics = read(path)
    assert summary is not None
    assert set(topics) >= {Keys(prefix).potentials, Keys(prefix).currents}
    assert [p.step for p in decoded(topics, "plant/potentials", Potentials)] == list(range(INIT + N + 1))
    cur = decoded(topics, "controller/currents", Currents)
    assert [c.step for c in cur] == list(range(INIT, INIT + N))
    assert all(np.all(c.amplitude == CFG.controller.constant) for c in cur)
    assert [c.step for c in decoded(topics, "plant/applied", Currents)] == list(range(INIT + N))
    (cont,) = [e for e in decoded(topics, "events", Event) if e.kind == "continuity"]
    assert json.loads(cont.detail)[Keys(prefix).potentials]["lost"] == 0


@pytest.mark.parametrize("group", [False, True], ids=["launcher", "process-group"])
def test_sigint_mid_run_leaves_a_finished_recording(tmp_path, prefix, group):
    # group=True is a terminal's Ctrl-C: every node gets SIGINT at the same moment
    path = tmp_path / "int.mcap"
    log = tmp_path / "run.err"
    with open(tmp_path / "run.out", "w") as fo, open(log, "w") as fe:
        p = subprocess.Popen(
            [sys.executable, "-m", "spikeloop", "run", "paper-n15", "--clock", "realtime", "--t-end", "600000",
             "--controller", "constant", "--progress", "0", "--prefix", prefix, "--out", str(path)],
            stdout=fo, stderr=fe, cwd=REPO, start_new_session=True,
        )
        try:
            deadline = time.monotonic() + 90
            while "stepping:" not in log.read_text():
                assert p.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
                time.sleep(0.1)
            time.sleep(1.5)
            if group:
                os.killpg(p.pid, signal.SIGINT)
            else:
                p.send_signal(signal.SIGINT)
            rc = p.wait(timeout=40)
        finally:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    err = log.read_text()
    assert rc == 130, err[-3000:]
    assert "failed" not in err
    summary, _, topics = read(path)
    assert summary is not None and summary.statistics.message_count > 0
    events = decoded(topics, "events", Event)
    assert any(e.node == "plant" and e.kind == "stopped" for e in events)
    (cont,) = [e for e in events if e.kind == "continuity"]
    report = next(iter(json.loads(cont.detail).values()))
    assert report["lost"] == 0 and report["received"] > INIT


def test_run_names_the_node_that_failed(tmp_path):
    # run passes --device on to the controller, which refuses one that is neither cpu nor cuda when it starts,
    # after the plant and the recorder have.
    rc, _, err = launch(["paper-n15", "--device", "no-such-device", "--out", str(tmp_path / "f.mcap")], 90, tmp_path)
    assert rc == 1
    assert "--device no-such-device: give cpu, cuda or cuda:N" in err
    assert "first to fail: controller" in err
    # the run failed before the plant's first step: no recording, not an empty one
    assert not (tmp_path / "f.mcap").exists() and not (tmp_path / "f.mcap.part").exists()


def table_i(v: np.ndarray, net) -> dict[str, int]:
    """Table I's counts from potentials v[0..T_e], written out here rather than taken from spikeloop.objective."""
    fired = v >= CFG.neuron.v_peak
    i1, i2 = fired[: CFG.switch_step], fired[CFG.switch_step:]
    return {"v1_i1": int(i1[:, net.v1].sum()), "v2_i1": int(i1[:, net.v2].sum()),
            "v1_i2": int(i2[:, net.v1].sum()), "v2_i2": int(i2[:, net.v2].sum())}


def test_default_controller_succeeds_on_seed_1_and_beats_no_control(tmp_path):
    """README: seed 1 of paper-n15 is a success in lock-step; no control makes nothing fire."""
    path = tmp_path / "s1.mcap"
    rc, out, err = launch(["paper-n15", "--seed", "1", "--out", str(path)], 150, tmp_path)
    assert rc == 0, err[-3000:]
    _, meta, topics = read(path)
    assert meta["spikeloop.run"]["seed"] == "1" and json.loads(meta["spikeloop.run"]["config_json"])["controller"]["name"] == "default"
    v = np.array([p.v for p in decoded(topics, "plant/potentials", Potentials)])[INIT:]
    assert v.shape == (N + 1, 15)
    f = table_i(v, generate(CFG, 1))
    assert f["v1_i1"] > 0 and f["v1_i1"] >= 2 * f["v2_i1"], f
    assert f["v2_i2"] > 0 and f["v2_i2"] >= 2 * f["v1_i2"], f
    objective = f["v1_i1"] - f["v2_i1"] + f["v2_i2"] - f["v1_i2"]
    (end,) = [e for e in decoded(topics, "events", Event) if e.kind == "end"]
    summary = json.loads(end.detail)
    assert summary["fires"] == f and summary["success"] is True and summary["objective"] == objective
    assert "success yes" in out and f"objective {objective} " in out
    baseline = episode.run(CFG, 1, "none")
    assert not baseline.success and objective > baseline.objective
