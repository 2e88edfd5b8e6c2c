"""Whatever arrives on the bus and whatever dies: real node processes on loopback, bounded runs.

Kill times are drawn from a seeded generator, so a failure names a
reproducible moment (printed in the assertion message).
"""

from __future__ import annotations

import collections
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from spikeloop.tools import cli
from spikeloop.messages import Currents, DecodeError, Diagnostics, Event, Keys, Potentials, RunInfo, decode, encode, zenoh_encoding
from spikeloop.nodes import runtime
from spikeloop.nodes import recorder
from spikeloop import config

from .conftest import REPO
from .test_closed_loop import by_suffix, decoded, read

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions

CFG = config.load("paper-n15")
INIT, CTRL = CFG.init.steps, list(CFG.network.ctrl)
RNG = random.Random(20240611)


def test_default_session_listens_on_loopback_only_without_multicast():
    conf = runtime.zenoh_config()
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    # of two peers that learn of each other by gossip only one dials (both dialling can leave them unlinked)
    assert json.loads(conf.get_json("scouting/gossip/autoconnect_strategy"))["to_peer"] == "greater-zid"
    # --connect adds a peer but never widens what a node listens on
    conf = runtime.zenoh_config(connect=["tcp/127.0.0.1:1"])
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]


def test_a_node_with_one_connect_and_no_listen_is_a_client_listening_on_nothing():
    assert runtime.node_mode([], ["tcp/127.0.0.1:1"]) == "client"
    # a --listen, or several --connect (each linked to itself): a peer
    assert runtime.node_mode(["tcp/127.0.0.1:0"], ["tcp/127.0.0.1:1"]) == "peer"
    assert runtime.node_mode([], ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]) == "peer"
    assert runtime.node_mode([], []) == "peer"
    conf = runtime.zenoh_config(connect=["tcp/127.0.0.1:1"], mode="client")
    assert runtime.mode_of(conf) == "client" and runtime.endpoints(conf, "listen") == []
    assert runtime.endpoints(conf, "connect") == ["tcp/127.0.0.1:1"]


# -- helpers ---------------------------------------------------------------------


class Launch:
    """`spikeloop run` in its own process group, with the node pids it started."""

    def __init__(self, tmp: Path, *args: str):
        self.err_path, self.out_path = tmp / "run.err", tmp / "run.out"
        self._o, self._e = open(self.out_path, "w"), open(self.err_path, "w")
        self.p = subprocess.Popen(
            [sys.executable, "-m", "spikeloop", "run", *args], stdout=self._o, stderr=self._e, cwd=REPO, start_new_session=True
        )

    @property
    def err(self) -> str:
        return self.err_path.read_text()

    @property
    def out(self) -> str:
        return self.out_path.read_text()

    def wait_for(self, text: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while text not in self.err:
            assert self.p.poll() is None and time.monotonic() < deadline, f"{text!r} not seen\n{self.err[-3000:]}"
            time.sleep(0.05)

    def pid(self, node: str) -> int:
        kids = Path(f"/proc/{self.p.pid}/task/{self.p.pid}/children").read_text().split()
        for k in kids:
            if f"spikeloop.nodes.{node}" in Path(f"/proc/{k}/cmdline").read_bytes().replace(b"\0", b" ").decode():
                return int(k)
        raise AssertionError(f"no {node} process under the launcher")

    def wait(self, timeout: float) -> int:
        try:
            return self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"launcher still running after {timeout} s\n{self.err[-3000:]}") from None

    def close(self) -> None:
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGKILL)
            self.p.wait()
        self._o.close()
        self._e.close()


@pytest.fixture
def run(tmp_path, prefix):
    made = []

    def start(*args: str) -> Launch:
        la = Launch(tmp_path, *args, "--prefix", prefix, "--progress", "0")
        made.append(la)
        return la

    yield start
    for la in made:
        la.close()


def counters(topics, suffix):
    diag = decoded(topics, suffix, Diagnostics)
    assert diag, f"no diagnostics on {suffix}"
    return dict(zip(diag[-1].names, diag[-1].counts.tolist()))


def events(topics):
    return decoded(topics, "events", Event)


# -- bad input during a run --------------------------------------------------------


def garbage(k: Keys) -> list[tuple[str, bytes, str]]:
    """(key, payload, encoding): one of each kind of bad input, on every key the nodes read."""
    cur_enc, pot_enc, ev_enc = (str(zenoh_encoding(t)) for t in (Currents, Potentials, Event))
    good = encode(Currents(INIT, np.array(CTRL, dtype=np.uint32), np.full(5, 1.0)))
    hdr = b"\x00\x01\x00\x00"
    items = [
        (good[:9], cur_enc),  # truncated
        (good + b"\x01" * 9, cur_enc),  # oversized
        (b"\x00\x00\x00\x00" + good[4:], cur_enc),  # big-endian header
        # 2 neurons, 1 amplitude, solve_ms, an empty run_id
        (hdr + b"\x07" + b"\x00" * 7 + b"\x02\x00\x00\x00" + b"\x00" * 8 + b"\x01\x00\x00\x00" + b"\x00" * 20, cur_enc),
        (good, "text/plain"),  # wrong encoding
        (good, pot_enc),  # claims another type
        (b"\xde\xad\xbe\xef" * 5, cur_enc),
        (b"", cur_enc),
    ]
    ctrl = np.array(CTRL, dtype=np.uint32)
    # Built at send time for the step the plant awaits and under its run id (RunInfo tells anyone), so
    # the value checks (not the step or the run check) refuse them.
    bad_values = [
        lambda s, r: Currents(s, ctrl, np.array([1, 2, np.nan, 4, 5.0]), run_id=r),
        lambda s, r: Currents(s, ctrl, np.array([1, 2, np.inf, 4, 5.0]), run_id=r),
        lambda s, r: Currents(s, np.array([0, 1, 2, 3, 99], dtype=np.uint32), np.ones(5), run_id=r),
        lambda s, r: Currents(s, np.array([0, 1, 2, 3, 7], dtype=np.uint32), np.ones(5), run_id=r),
        lambda s, r: Currents(s, ctrl, np.full(5, CFG.controller.u_max * 10), run_id=r),
        lambda s, r: Currents(s, ctrl, np.full(5, CFG.controller.u_min - 1.0), run_id=r),
        lambda s, r: Currents(s, np.array([0, 1], dtype=np.uint32), np.ones(2) * np.nan, run_id=r),
        lambda s, r: Currents(2**62, ctrl, np.ones(5), run_id=r),  # far future
        # a step already gone (always in the past: a valid message for the awaited step from a stranger
        # would be applied, which only the secure profile prevents)
        lambda s, r: Currents(max(s - 1, 0), ctrl, np.ones(5), run_id=r),
        # another run's: never applied, whatever its values
        lambda s, r: Currents(s, ctrl, np.ones(5), run_id="another-run"),
    ]
    out = [(k.currents, d, e) for d, e in items] + [(k.currents, m, cur_enc) for m in bad_values]
    out += [
        (k.potentials, b"\x00\x01\x00\x00garbage", pot_enc),
        (k.potentials, lambda s, r: Potentials(0, 0.0, np.zeros(3), run_id=r), pot_enc),  # wrong size
        (k.potentials, lambda s, r: Potentials(0, 0.0, np.full(15, np.nan), run_id=r), pot_enc),
        (k.potentials, b"\x01\x02", "application/octet-stream"),
        (k.events, b"\x00\x01\x00\x00\xff\xff\xff\xff", ev_enc),
        (k.events, b"not cdr at all", ev_enc),
    ]
    return out


def watch_plant(awaited: list, sample) -> None:
    """The step the plant awaits and its run id, from its potentials (this session's own junk aside)."""
    try:
        pot = decode(sample.payload.to_bytes(), Potentials)
    except DecodeError:
        return
    if pot.run_id:
        awaited[:] = [int(pot.step), pot.run_id]


def test_garbage_from_an_independent_session_is_counted_recorded_and_never_applied(spawn, tmp_path, prefix, port):
    """This process is the peer every node connects to, and a stranger answering the runinfo query with junk."""
    k = Keys(prefix)
    started = time.monotonic()
    ep = f"tcp/127.0.0.1:{port}"
    path = tmp_path / "g.mcap"
    items = garbage(k)
    sent: dict[str, list[bytes]] = {}
    stop, sent_n = threading.Event(), [0]
    awaited = [0, ""]
    # Undecodable bytes, or a RunInfo that decodes but holds no config.
    junk = [b"\x00\x01\x00\x00junk", encode(RunInfo("{not json", "{}", "0", 0, "x"))]
    pick = random.Random(RNG.random())

    def inject():
        i = 0
        while not stop.is_set() and sent_n[0] < 3000:
            key, data, enc = items[i % len(items)]
            if callable(data):
                data = encode(data(*awaited))
            ses.put(key, data, encoding=enc)
            sent.setdefault(key, []).append(data)
            sent_n[0] += 1
            i += 1
            time.sleep(0.002)

    ses = zenoh.open(runtime.zenoh_config(listen=[ep]))
    t = threading.Thread(target=inject, daemon=True)
    junk_q = ses.declare_queryable(k.runinfo, lambda q: q.reply(k.runinfo, pick.choice(junk), encoding=zenoh_encoding(RunInfo)))
    # The plant answers the query as well, and its potentials tell which step it awaits.
    watch = ses.declare_subscriber(k.potentials, lambda smp: watch_plant(awaited, smp))
    try:
        rec = spawn.node("recorder", "--connect", ep, "--prefix", prefix, "--out", str(path))
        ctl = spawn.node("controller", "--connect", ep, "--prefix", prefix)
        # No plant yet: every reply they get is the stranger's, and both kinds must be refused.
        for node in (rec, ctl):
            for reason in ("decode_length", "runinfo_config"):
                node.wait_for_text(f": {reason}", 60)
        # a fifth of the speed: the value checks see the bad currents only while their step is awaited
        plant = spawn.node("plant", "--connect", ep, "--prefix", prefix, "--set", "controller.name=constant",
                           "--t-end", "1000", "--clock", "realtime", "--set", "clock.speed=0.2", "--progress", "0")
        plant.wait_for_text("waiting for", 60)
        t.start()
        rc = plant.wait(120)
        assert ctl.wait(20) == 0 and rec.wait(20) == 0, rec.err[-2000:] + ctl.err[-2000:]
    finally:
        stop.set()
        if t.is_alive():
            t.join(5)
        junk_q.undeclare()
        watch.undeclare()
        ses.close()
    assert rc == 0, plant.err[-3000:]
    assert sent_n[0] > 2 * len(items)
    summary, _, topics = read(path)
    assert summary is not None
    plant_c = counters(topics, "plant/diagnostics")
    for reason in ("decode_truncated", "decode_oversized", "decode_header", "decode_mismatch", "decode_encoding",
                   "decode_empty", "non_finite", "neuron_out_of_range", "neuron_not_ctrl", "out_of_bounds",
                   "future_step"):
        assert plant_c.get(f"rejected.{reason}", 0) > 0, (reason, plant_c)
    assert plant_c["accepted"] > 0 and plant_c["foreign_run"] > 0
    ctl_c = counters(topics, "controller/diagnostics")
    for reason in ("decode_header", "wrong_size", "non_finite", "decode_encoding", "decode_length", "runinfo_config"):
        assert ctl_c.get(f"rejected.{reason}", 0) > 0, (reason, ctl_c)
    rec_c = counters(topics, "recorder/diagnostics")
    for reason in ("encoding", "decode_header", "decode_length", "runinfo_config"):
        assert rec_c.get(f"rejected.{reason}", 0) > 0, (reason, rec_c)
    # Every value applied is the constant controller's (or zero when its input missed the clock).
    applied = decoded(topics, "plant/applied", Currents)[INIT:]
    assert applied and all(set(a.amplitude.tolist()) <= {0.0, CFG.controller.constant} for a in applied)
    assert all(a.neurons.tolist() == CTRL for a in applied)
    # The raw garbage is in the file, byte for byte.
    recorded = {t: {m.data for _, m in by_suffix(topics, t)} for t in ("controller/currents", "plant/potentials")}
    assert b"\xde\xad\xbe\xef" * 5 in recorded["controller/currents"]
    assert b"\x00\x01\x00\x00garbage" in recorded["plant/potentials"]
    # Per node and reason a burst of lines, then at most one every `every_s`: not one per message.
    limit = runtime.RejectLog(None)
    per_reason = collections.Counter(
        (name, m.group(1)) for name, p in (("plant", plant), ("controller", ctl), ("recorder", rec))
        for m in re.finditer(r"rejected input on \S+(?: at step \d+)?: (\w+)", p.err)
    )
    assert per_reason and sum(per_reason.values()) < sent_n[0], per_reason
    allowed = limit.burst + 1 + int((time.monotonic() - started) / limit.every_s)
    assert max(per_reason.values()) <= allowed, (allowed, per_reason.most_common(3))
    # ... and some reason was seen more often than it was logged
    assert any(plant_c[f"rejected.{r}"] > n for (name, r), n in per_reason.items() if name == "plant"), per_reason


# -- nodes that die ------------------------------------------------------------------


def test_controller_killed_stops_the_plant_with_a_clear_error(run, tmp_path):
    path = tmp_path / "c.mcap"
    # The input watchdog is set far beyond the run: only the liveliness token going can tell the plant.
    la = run("paper-n15", "--controller", "constant", "--clock", "realtime", "--t-end", "8000", "--out", str(path),
             "--set", "faults.on_controller_lost=stop", "--set", "faults.controller_timeout_s=600")
    la.wait_for("stepping:", 60)
    time.sleep(RNG.uniform(0.3, 1.5))
    os.kill(la.pid("controller"), signal.SIGKILL)
    rc = la.wait(60)
    err = la.err
    assert rc == 1, err[-3000:]
    assert "controller died (killed by SIGKILL)" in err and "first to fail: controller" in err, err[-3000:]
    assert "controller lost at step" in err and "faults.on_controller_lost=stop" in err
    summary, _, topics = read(path)
    assert summary is not None
    ev = events(topics)
    (lost,) = [e for e in ev if e.kind == "controller_lost"]
    assert any(e.kind == "error" and e.node == "plant" for e in ev)
    # noticed by the link closing at once, not by a timer
    assert json.loads(lost.detail)["why"] == "its liveliness token went away", lost.detail
    applied = decoded(topics, "plant/applied", Currents)
    assert all(not a.amplitude.any() for a in applied if a.step > lost.step), "non-zero current after the loss"


def spawn_loop(spawn, port, prefix, path, *plant_args):
    ep = f"tcp/127.0.0.1:{port}"
    plant = spawn.node("plant", "--listen", ep, "--prefix", prefix, "--progress", "0", *plant_args)
    rec = spawn.node("recorder", "--connect", ep, "--prefix", prefix, "--out", str(path))
    ctl = spawn.node("controller", "--connect", ep, "--prefix", prefix, label="controller-1")
    return plant, rec, ctl, ep


@pytest.mark.parametrize("policy, clock", [("wait", "lockstep"), ("open_loop", "realtime")])
def test_a_restarted_controller_resumes_control(spawn, port, prefix, tmp_path, policy, clock):
    path = tmp_path / "r.mcap"
    t_end = "8000" if clock == "lockstep" else "3000"
    # Real time at a fifth of the speed: a loaded machine keeps up, and only the
    # liveliness token (not the input watchdog) can tell the plant its controller went.
    slow = ["--set", "clock.speed=0.2", "--set", "faults.controller_timeout_s=600"] if clock == "realtime" else []
    plant, rec, ctl, ep = spawn_loop(
        spawn, port, prefix, path, "--clock", clock, "--t-end", t_end, "--set", "controller.name=constant",
        "--set", f"faults.on_controller_lost={policy}", *slow,
    )
    plant.wait_for_text("stepping:", 60)
    time.sleep(RNG.uniform(0.3, 1.0))
    ctl.popen.kill()
    plant.wait_for_text("controller lost at step", 10)
    time.sleep(0.5)
    ctl2 = spawn.node("controller", "--connect", ep, "--prefix", prefix, label="controller-2")
    plant.wait_for_text("controller back at step", 60)
    assert plant.wait(150) == 0, plant.err[-3000:]
    assert ctl2.wait(20) == 0 and rec.wait(20) == 0, rec.err[-2000:]
    summary, _, topics = read(path)
    assert summary is not None
    ev = events(topics)
    (lost,) = [e for e in ev if e.kind == "controller_lost"]
    (back,) = [e for e in ev if e.kind == "controller_back"]
    assert json.loads(lost.detail)["policy"] == policy and back.step >= lost.step
    applied = {int(a.step): a for a in decoded(topics, "plant/applied", Currents)}
    n = CFG.init.steps + int(float(t_end) / CFG.neuron.dt)
    assert sorted(applied) == list(range(n)), "every step applied once"
    between = [applied[s] for s in range(lost.step + 1, back.step)]
    assert all(not a.amplitude.any() for a in between), "only zero current while the controller was lost"
    after = [applied[s] for s in range(back.step + 1, n)]
    assert any(a.amplitude.any() for a in after), "the new controller took over"
    if clock == "lockstep":
        # paused, not stepping open loop: the restarted controller answered every step from its return on
        assert all(np.all(applied[s].amplitude == CFG.controller.constant) for s in range(back.step, n))
    (cont,) = [e for e in ev if e.kind == "continuity"]
    assert next(iter(json.loads(cont.detail).values()))["lost"] == 0


def test_recorder_killed_leaves_a_file_recoverable_up_to_its_last_chunk(run, tmp_path):
    path = tmp_path / "k.mcap"
    # the watchdog set beyond the run: a starved machine's late answers must not end it before Table I
    la = run("paper-n15", "--controller", "constant", "--clock", "realtime", "--t-end", "5000", "--out", str(path),
             "--set", "faults.controller_timeout_s=600")
    la.wait_for("stepping:", 60)
    time.sleep(RNG.uniform(1.2, 2.5))
    killed_at = time.time_ns()
    os.kill(la.pid("recorder"), signal.SIGKILL)
    rc = la.wait(60)
    err = la.err
    assert rc == 1 and "recorder died (killed by SIGKILL)" in err and "first to fail: recorder" in err, err[-3000:]
    assert "recorder lost at step" in err
    assert "Table I" in la.out, "the run went on to its end (faults.on_recorder_lost=continue)"
    # an unfinished recording never takes the final name; the launcher says where it is
    assert not path.exists() and (tmp_path / "k.mcap.part").is_file()
    assert f"unfinished in {path}.part" in la.out
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(path), str(fixed)]) == 0
    summary, meta, topics = read(fixed)
    assert "spikeloop.run" in meta
    last = max(m.log_time for msgs in topics.values() for _, m in msgs)
    # The recorder closes a chunk every CHUNK_SECONDS; the slack is for a recorder starved of CPU on shared cores.
    # Without the periodic close the first chunk (1 MiB, several seconds here) would not be written at all.
    bound = recorder.CHUNK_SECONDS + 2.5
    assert last >= killed_at - bound * 1e9, f"recovered up to {(killed_at - last) / 1e9:.2f} s before the kill"
    steps = [p.step for p in decoded(topics, "plant/potentials", Potentials)]
    assert steps == list(range(len(steps))) and len(steps) > INIT


def test_plant_killed_the_others_finish_and_the_launcher_names_it(run, tmp_path):
    path = tmp_path / "p.mcap"
    la = run("paper-n15", "--controller", "constant", "--clock", "realtime", "--t-end", "8000", "--out", str(path))
    la.wait_for("stepping:", 60)
    time.sleep(RNG.uniform(0.3, 1.5))
    os.kill(la.pid("plant"), signal.SIGKILL)
    t0 = time.monotonic()
    rc = la.wait(40)
    err = la.err
    assert rc == 1 and "plant died (killed by SIGKILL)" in err and "first to fail: plant" in err, err[-3000:]
    for node in ("controller", "recorder"):
        said = [ln for ln in err.splitlines() if ln.startswith(f"{node:<10} |") and "the plant went away" in ln]
        assert said, f"{node} did not report the plant's loss\n{err[-3000:]}"
        assert f"{node} (exit 1)" in err, err[-3000:]
    assert "did not stop, killing it" not in err, "a node hung"
    assert time.monotonic() - t0 < 30
    summary, _, topics = read(path)
    assert summary is not None, "the recorder finished its file"
    assert any(e.kind == "continuity" for e in events(topics))


def test_recorder_killed_with_on_recorder_lost_stop_ends_the_run(run, tmp_path):
    # A run far longer than the test waits: only the stop policy can end it in time.
    la = run("paper-n15", "--controller", "constant", "--clock", "realtime", "--t-end", "600000",
             "--out", str(tmp_path / "s.mcap"), "--set", "faults.on_recorder_lost=stop")
    la.wait_for("stepping:", 60)
    time.sleep(RNG.uniform(0.3, 1.0))
    os.kill(la.pid("recorder"), signal.SIGKILL)
    rc = la.wait(60)
    err = la.err
    assert rc == 1 and "recorder died (killed by SIGKILL)" in err and "first to fail: recorder" in err, err[-3000:]
    assert "recorder lost at step" in err and "(faults.on_recorder_lost=stop)" in err, err[-3000:]
    assert "plant (exit 1)" in err and "Traceback" not in err, err[-3000:]
    assert "Table I" not in la.out


def test_plant_gives_up_waiting_for_peers_that_never_come(spawn, port, prefix):
    plant = spawn.node("plant", "--listen", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--wait-timeout", "2")
    assert plant.wait(60) == 1
    assert (f"error: gave up after 2 s waiting for controller, recorder (no node is alive under another prefix "
            f"either: are they started, connected here, with --prefix {prefix}?)") in plant.err, plant.err[-2000:]
    assert "Traceback" not in plant.err and "stepping:" not in plant.err


def test_a_plant_whose_controller_is_on_another_prefix_names_it_and_not_the_waiting_recorder(spawn, port, prefix, tmp_path):
    ep = f"tcp/127.0.0.1:{port}"
    plant = spawn.node("plant", "--listen", ep, "--prefix", prefix, "--wait-timeout", "8")
    rec = spawn.node("recorder", "--connect", ep, "--prefix", prefix, "--out", str(tmp_path / "r.mcap"))
    with zenoh.open(runtime.zenoh_config(connect=[ep])) as s:
        token = s.liveliness().declare_token(Keys(f"{prefix}-b").alive("controller"))  # noqa: F841 - dropped, it is undeclared
        rec.wait_for_text("waiting for controller", 60)  # subscribed; no token until it sees the controller
        assert plant.wait(60) == 1
    said = [ln for ln in plant.err.splitlines() if "error:" in ln]
    assert said == [f"[plant] error: gave up after 8 s waiting for controller (alive under other prefixes: controller "
                    f"under {prefix}-b; the nodes of one run need one --prefix, here {prefix})"], plant.err[-2000:]


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_plant_gives_up_when_a_lost_controller_does_not_come_back(spawn, port, prefix, clock):
    ep = f"tcp/127.0.0.1:{port}"
    plant = spawn.node("plant", "--listen", ep, "--prefix", prefix, "--no-recorder", "--progress", "0",
                       "--clock", clock, "--t-end", "600000", "--set", "controller.name=constant",
                       "--set", "faults.on_controller_lost=wait", "--set", "faults.wait_timeout_s=2")
    ctl = spawn.node("controller", "--connect", ep, "--prefix", prefix)
    plant.wait_for_text("stepping:", 60)
    ctl.popen.kill()
    plant.wait_for_text("controller lost at step", 30)
    assert plant.wait(60) == 1
    err = plant.err
    assert "error: no controller came back within faults.wait_timeout_s=2 s" in err, err[-2000:]
    assert "Traceback" not in err


def _nodes_of(prefix: str) -> list[str]:
    ps = subprocess.run(["ps", "-eww", "-o", "pid,args"], capture_output=True, text=True).stdout.splitlines()
    return [line for line in ps if f"--prefix {prefix}" in line and "spikeloop.nodes." in line]


def _until_gone(prefix: str, seconds: float) -> list[str]:
    deadline = time.monotonic() + seconds
    while (left := _nodes_of(prefix)) and time.monotonic() < deadline:
        time.sleep(0.2)
    return left


def test_a_launcher_whose_output_pipe_closes_on_a_failure_leaves_no_node_running(tmp_path):
    """`spikeloop run ... 2>&1 | head -1` where a node fails: the launcher must not die writing the error."""
    prefix = f"test/pipe-{os.getpid()}"
    p = subprocess.Popen([sys.executable, "-m", "spikeloop", "run", "paper-n15", "--device", "no-such-device",
                          "--prefix", prefix, "--out", str(tmp_path / "p.mcap")],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
    try:
        assert p.stdout.readline().startswith(b"run paper-n15")
        p.stdout.close()  # the reader goes away, as head does
        assert p.wait(timeout=120) == 1  # the controller failed, and the launcher said so (into the void)
        assert _until_gone(prefix, 5.0) == []
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the nodes follow a killed launcher through prctl")
def test_a_killed_launcher_takes_its_nodes_with_it_and_the_recording_is_kept(tmp_path):
    prefix = f"test/orphan-{os.getpid()}"
    out = tmp_path / "k.mcap"
    p = subprocess.Popen([sys.executable, "-m", "spikeloop", "run", "paper-n15", "--controller", "random",
                          "--t-end", "60000", "--prefix", prefix, "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO, start_new_session=True,
                         env=dict(os.environ, TMPDIR=str(tmp_path)))  # the scratch folder a killed launcher leaves
    try:
        for line in p.stdout:  # until the plant steps
            if "stepping" in line:
                break
        time.sleep(2.0)  # a recording of some steps, not one the recorder removes as empty
        p.kill()  # SIGKILL: the launcher cannot wind its nodes down
        p.wait(timeout=10)
        assert _until_gone(prefix, 20.0) == []
        assert out.exists() and cli.main(["info", str(out)]) == 0, sorted(tmp_path.iterdir())  # the recorder finished it
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        for line in _nodes_of(prefix):
            os.kill(int(line.split()[0]), signal.SIGKILL)


def test_a_plant_killed_during_a_long_first_solve_ends_the_controller_at_once(spawn, port, prefix):
    """paper-n30 seed 35: nothing wins it, so the first solve runs every stage (over a minute here)."""
    plant = spawn.node("plant", "--listen", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--config", "paper-n30",
                       "--seed", "35", "--no-recorder")
    ctl = spawn.node("controller", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix)
    plant.wait_for_text("stepping:", 90)
    ctl.wait_for_text("controlling network", 90)
    time.sleep(2.0)  # inside the first solve
    plant.popen.kill()
    assert ctl.wait(20) == 1, ctl.err[-2000:]  # without giving way, the solve would run on for a minute
    assert "the plant went away" in ctl.err and "cut short" in ctl.err, ctl.err[-2000:]
