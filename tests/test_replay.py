"""`spikeloop replay`: timing, completeness, prefix rewriting and --replace plant.

Every check listens with its own Zenoh session, independent of the replay
process it starts, so what is measured is what a subscriber on the network
gets.

Timing at --rate 1 is checked against the recorded log-time spacing after
removing the constant start offset, with bounds meant for two CPU cores
shared with other test processes (a process can stall for tens of ms): a
median |jitter| under 25 ms, 90 % of samples within 100 ms, and the whole
span within 0.25 s. A replay that ignores the spacing, or bunches samples,
misses them by far more.
"""

from __future__ import annotations

import json
import os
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

from spikeloop.messages import ALL_TYPES, BY_SCHEMA_NAME, Currents, DecodeError, Plan, decode, encode, schema_from_encoding
from spikeloop.nodes.runtime import free_port, zenoh_config
from spikeloop.tools.recording import open_recording
from tests.test_recordings import spikeloop_run, write_recording

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions

MEDIAN_JITTER_MS = 25.0
P90_JITTER_MS = 100.0
SPAN_S = 0.25
ROOT = Path(__file__).resolve().parent.parent


class Listener:
    """A subscriber session of its own, listening on a fresh loopback port."""

    def __init__(self, key: str = "**"):
        self.port = free_port()
        self.session = zenoh.open(zenoh_config([f"tcp/127.0.0.1:{self.port}"]))
        self.got: list[tuple[str, bytes, str, int]] = []
        self.lock = threading.Lock()
        self.sub = self.session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        t = time.monotonic_ns()
        with self.lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes(), str(sample.encoding), t))

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def wait_for(self, count: int, timeout: float = 30.0) -> list[tuple[str, bytes, str, int]]:
        """What arrived, once `count` samples have (or the timeout passed: the caller's comparison then fails)."""
        deadline = time.monotonic() + timeout
        while len(self.got) < count and time.monotonic() < deadline:
            time.sleep(0.02)
        with self.lock:
            return list(self.got)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@pytest.fixture
def listener():
    lst = Listener()
    yield lst
    lst.close()


def unstamped(data: bytes, encoding: str | None = None) -> bytes:
    """A spikeloop message without its run id (anything else as it is): what a replay keeps of a sample."""
    for cls in ALL_TYPES:
        if encoding is not None and schema_from_encoding(encoding) != cls.SCHEMA_NAME:
            continue
        try:
            msg = decode(data, cls)
        except DecodeError:
            continue
        msg.run_id = ""
        return encode(msg)
    return data


def as_replayed(got) -> list[tuple[str, bytes]]:
    """(key, bytes without the run id) of what a listener got, after checking that every spikeloop
    message came under one run id of the replay's own (not the recording's, which has none)."""
    runs = set()
    for _, d, enc, _ in got:
        try:
            runs.add(decode(d, BY_SCHEMA_NAME[schema_from_encoding(enc)]).run_id)
        except (KeyError, DecodeError):
            continue  # not a spikeloop message: byte for byte
    assert len(runs) <= 1 and "" not in runs, runs
    return [(k, unstamped(d, e)) for k, d, e, _ in got]


def spikeloop(*argv: str, timeout: float = 90) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "spikeloop", *argv], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env)


def test_rate_one_keeps_the_recorded_spacing(tmp_path, listener):
    path = tmp_path / "timed.mcap"
    write_recording(path, overrides=("task.t_e=200", "task.t_s=100"), step_ns=8_000_000)
    rec = open_recording(path)
    out = spikeloop("replay", str(path), "--rate", "1", "--connect", listener.endpoint, "--listen", "tcp/127.0.0.1:0")
    assert out.returncode == 0, out.stderr
    got = listener.wait_for(len(rec.records))
    assert as_replayed(got) == [(r.topic, unstamped(r.data)) for r in rec.records]
    expected = np.array([r.log_time for r in rec.records], dtype=np.float64)
    arrived = np.array([t for *_, t in got], dtype=np.float64)
    lag = (arrived - arrived[0]) - (expected - expected[0])
    jitter_ms = np.abs(lag - np.median(lag)) / 1e6
    p90 = np.percentile(jitter_ms, 90)
    print(f"replay jitter over {len(got)} samples: median {np.median(jitter_ms):.3f} ms, "
          f"p90 {p90:.3f} ms, max {jitter_ms.max():.3f} ms")
    assert np.median(jitter_ms) < MEDIAN_JITTER_MS
    assert p90 < P90_JITTER_MS
    # the spacing really is the recorded one, not just the order
    span = (expected[-1] - expected[0]) / 1e9
    assert span > 1.0 and abs((arrived[-1] - arrived[0]) / 1e9 - span) < SPAN_S


def test_rate_scales_the_spacing(tmp_path, listener):
    path = tmp_path / "rate.mcap"
    write_recording(path, overrides=("task.t_e=400", "task.t_s=200"), step_ns=8_000_000)
    rec = open_recording(path)
    span = (rec.records[-1].log_time - rec.records[0].log_time) / 1e9
    out = spikeloop("replay", str(path), "--rate", "4", "--connect", listener.endpoint)
    assert out.returncode == 0, out.stderr
    t = [x[-1] for x in listener.wait_for(len(rec.records))]
    assert len(t) == len(rec.records)
    # A quarter of the recorded span (~0.7 s here): far from both 1x and as fast as possible.
    assert span / 4 > 2 * SPAN_S and abs((t[-1] - t[0]) / 1e9 - span / 4) < SPAN_S


def test_as_fast_as_possible_loses_nothing(tmp_path, listener):
    path = tmp_path / "big.mcap"
    write_recording(path, preset="paper-n30", overrides=("task.t_e=1000", "task.t_s=500"))
    rec = open_recording(path)
    assert len(rec.records) > 3000
    t0 = time.monotonic()
    out = spikeloop("replay", str(path), "--as-fast-as-possible", "--connect", listener.endpoint)
    assert out.returncode == 0, out.stderr
    got = listener.wait_for(len(rec.records))
    assert time.monotonic() - t0 < 30
    assert as_replayed(got) == [(r.topic, unstamped(r.data)) for r in rec.records]


def test_encodings_prefix_rewrite_and_topic_filter(tmp_path, listener):
    path = tmp_path / "small.mcap"
    made = write_recording(path, prefix="lab/run1")
    rec = open_recording(path)
    out = spikeloop("replay", str(path), "--as-fast-as-possible", "--prefix", "lab/run2",
                    "--topics", "plant/potentials", "lab/run1/notes", "--connect", listener.endpoint)
    assert out.returncode == 0, out.stderr
    want = [r for r in rec.records if r.topic in ("lab/run1/plant/potentials", "lab/run1/notes")]
    listener.wait_for(len(want))
    time.sleep(0.2)  # nothing beyond the selection may follow
    assert as_replayed(listener.got) == [(r.topic.replace("lab/run1", "lab/run2"), unstamped(r.data)) for r in want]
    encodings = {k: e for k, _, e, _ in listener.got}
    assert encodings["lab/run2/plant/potentials"] == "application/cdr;spikeloop_msgs/msg/Potentials"
    assert encodings["lab/run2/notes"] == "text/plain;charset=utf-8"
    assert made["counts"]["lab/run1/plant/potentials"] == sum(1 for k, *_ in listener.got if k.endswith("potentials"))


def test_start_end_window(tmp_path, listener):
    path = tmp_path / "win.mcap"
    write_recording(path, step_ns=4_000_000)
    rec = open_recording(path)
    base = rec.records[0].log_time
    want = [r for r in rec.records if 20 <= (r.log_time - base) / 1e6 < 60]
    out = spikeloop("replay", str(path), "--as-fast-as-possible", "--start", "20", "--end", "60",
                    "--connect", listener.endpoint)
    assert out.returncode == 0, out.stderr
    listener.wait_for(len(want))
    time.sleep(0.2)  # nothing beyond the window may follow
    assert 0 < len(want) < len(rec.records)
    assert [d for _, d in as_replayed(listener.got)] == [unstamped(r.data) for r in want]


def test_a_selection_that_cannot_select_is_named_before_anything_is_sent(tmp_path):
    path = tmp_path / "sel.mcap"
    write_recording(path, step_ns=4_000_000)
    for argv, named in ((["--start", "60", "--end", "20"], "--start 60 must be before --end 20"),
                        (["--topics", "plant/nothing"], "--topics plant/nothing: not in"),
                        (["--start", "100000"], "no samples selected between --start 100000"),
                        (["--replace", "plant", "--controller", "nosuch"], "--controller nosuch: unknown"),
                        (["--replace", "plant", "--rate", "2", "--loop"], "--rate, --loop: not with --replace plant")):
        out = spikeloop("replay", str(path), *([] if "--replace" in argv else ["--no-wait"]), "--prefix", "never/used", *argv)
        err = out.stderr.strip()
        assert out.returncode == 2 and named in err and len(err.splitlines()) == 1, (argv, err)


def test_loop_starts_over_until_interrupted(tmp_path, listener):
    path = tmp_path / "loop.mcap"
    write_recording(path, overrides=("task.t_e=10", "task.t_s=5"))
    want = [(r.topic, unstamped(r.data)) for r in open_recording(path).records]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "spikeloop", "replay", str(path), "--as-fast-as-possible",
                          "--loop", "--connect", listener.endpoint], cwd=ROOT, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        listener.wait_for(3 * len(want), timeout=60)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, err  # a loop ends only by Ctrl-C
    (sent, rounds), = re.findall(r"replayed (\d+) samples .* \((\d+) round\(s\)", err)
    got = listener.wait_for(int(sent))
    assert len(got) == int(sent) and int(rounds) >= 3 and len(got) >= 3 * len(want), (len(got), err)
    # Round after round, the whole recording in its order; the last round may be cut by the interrupt.
    assert as_replayed(got) == (want * (len(got) // len(want) + 1))[: len(got)]


def _replace_plant(path: Path, *extra: str, controller_args: tuple[str, ...] = ()) -> tuple[subprocess.CompletedProcess, int]:
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    ctl = subprocess.Popen([sys.executable, "-m", "spikeloop.nodes.controller", "--connect", f"tcp/127.0.0.1:{port}",
                            "--wait-timeout", "60", *controller_args],
                           cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        out = spikeloop("replay", str(path), "--replace", "plant", "--listen", f"tcp/127.0.0.1:{port}",
                        "--wait-timeout", "60", "--json", *extra, timeout=180)
        rc = ctl.wait(timeout=60)
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.wait()
    return out, rc


def test_replace_plant_reproduces_a_deterministic_controller(tmp_path):
    path = tmp_path / "random.mcap"
    made = write_recording(path, controller="random", overrides=("controller.name=random",))
    out, ctl_rc = _replace_plant(path)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    n = made["cfg"].n_steps
    assert r["steps_compared"] == n and r["identical"] == n and r["differing"] == 0
    assert not r["cut_short"] and r["absent_steps"] == [] and r["unrecorded_steps"] == []
    assert r["max_abs_diff"] == 0.0 and r["first_differing_step"] is None and r["failure"] is None
    assert ctl_rc == 0


def test_replace_plant_replays_a_real_time_run_whose_controller_published_plans(tmp_path):
    path = tmp_path / "rt.mcap"
    run = spikeloop("run", "paper-n15", "--clock", "realtime", "--t-end", "300", "--seed", "1", "--out", str(path),
                    "--progress", "0", "--set", "faults.on_controller_lost=open_loop", timeout=180)
    assert run.returncode == 0, run.stderr[-3000:]
    rec = open_recording(path)
    assert not rec.decoded(rec.keys().currents, Currents) and rec.decoded(rec.keys().plans, Plan)
    out = spikeloop("replay", str(path), "--replace", "plant", "--spawn-controller", "--json", "--step-timeout", "60", "--wait-timeout", "60",
                    timeout=240)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout)
    # the replaying plant waits for Currents: the controller answered on the Currents path, every step
    assert r["failure"] is None and r["controller_exit"] == 0 and r["compared_with"] == "applied"
    assert r["steps_compared"] == 300 and not r["missing_steps"]


def test_replace_plant_reports_a_different_controller(tmp_path):
    path = tmp_path / "random.mcap"
    made = write_recording(path, controller="random", overrides=("controller.name=random",))
    out, _ = _replace_plant(path, "--controller", "constant", "--strict")
    assert out.returncode == 1, out.stderr
    r = json.loads(out.stdout)
    assert r["controller"] == "constant" and r["failure"] is None
    assert r["steps_compared"] == made["cfg"].n_steps
    assert r["differing"] > 0 and r["first_differing_step"] == 0 and r["max_abs_diff"] > 0


def test_replace_plant_reproduces_a_real_run_with_the_default_controller(tmp_path):
    path = tmp_path / "real.mcap"
    spikeloop_run(path, seed=3, controller="default")
    out = spikeloop("replay", str(path), "--replace", "plant", "--spawn-controller", "--json", "--wait-timeout", "60", timeout=180)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    n = open_recording(path).run().config.n_steps
    assert r["controller"] == "default" and r["controller_exit"] == 0
    assert r["steps_compared"] == n and r["identical"] == n and r["max_abs_diff"] == 0.0, r


def test_replace_plant_on_a_recording_cut_short_ends_the_controller_where_it_ends(tmp_path):
    whole = tmp_path / "whole.mcap"
    made = write_recording(whole, controller="random", overrides=("controller.name=random",), chunk_size=2048)
    cut, fixed = tmp_path / "cut.mcap", tmp_path / "fixed.mcap"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size * 2 // 3])  # a killed recorder's file
    assert spikeloop("recover", str(cut), str(fixed)).returncode == 0
    out, ctl_rc = _replace_plant(fixed)
    assert out.returncode == 0, out.stderr
    assert ctl_rc == 0  # the controller was told the run is over (left waiting, it would have been killed)
    r = json.loads(out.stdout)
    n = made["cfg"].n_steps
    assert 0 < r["steps_recorded"] < n and not r["missing_steps"] and r["differing"] == 0
    assert r["identical"] == r["steps_compared"] == r["steps_recorded"] - len(r["unrecorded_steps"]) > 0
    assert r["cut_short"] and r["absent_steps"] == list(range(r["steps_recorded"], n))
    assert "cut short" in out.stderr
    strict, _ = _replace_plant(fixed, "--strict")  # what it could not compare fails a strict check
    assert strict.returncode == 1 and json.loads(strict.stdout)["failure"] is None


def test_replace_plant_interrupted_while_waiting_for_a_controller_exits_130(tmp_path):
    path = tmp_path / "random.mcap"
    write_recording(path, controller="random", overrides=("controller.name=random",))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "spikeloop", "replay", str(path), "--replace", "plant",
                          "--listen", f"tcp/127.0.0.1:{free_port()}", "--wait-timeout", "60"],
                         cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    seen = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # its signal handler is in place once it says it waits
        line = p.stderr.readline()
        seen.append(line)
        if not line or "waiting for a controller" in line:
            break
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=30)
    err = "".join(seen) + err
    assert p.returncode == 130 and "stopped by signal" in err and "no controller within" not in err, err
