"""The plant's input validation, and single nodes driven by this test process over Zenoh."""

from __future__ import annotations

import json
import os
import socket
import signal
import time

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from spikeloop.messages import Currents, Diagnostics, Event, Keys, Potentials, RunInfo, decode, encode, zenoh_encoding
from spikeloop import __version__
from spikeloop.nodes import runtime
from spikeloop import config, safety
from spikeloop.network import generate

from .conftest import plant_run_id

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions

CTRL = np.array([0, 1, 2, 3, 4])
SPEC = safety.InputSpec(n=15, ctrl=CTRL, u_min=0.0, u_max=40.0)


def cur(step=7, neurons=(0, 1, 2, 3, 4), amp=(1.0, 2.0, 3.0, 4.0, 5.0)):
    return Currents(step, np.asarray(neurons), np.asarray(amp, dtype=np.float64))


# -- spikeloop.safety ----------------------------------------------------------


def test_valid_input_maps_onto_ctrl_order():
    out = safety.validate(cur(neurons=(4, 0, 2), amp=(4.0, 0.5, 40.0)), SPEC, awaited=7)
    np.testing.assert_array_equal(out, [0.5, 0.0, 40.0, 0.0, 4.0])


def test_bounds_are_inclusive_and_empty_input_means_zero():
    np.testing.assert_array_equal(safety.validate(cur(amp=(0, 40, 0, 40, 0)), SPEC, 7), [0, 40, 0, 40, 0])
    np.testing.assert_array_equal(safety.validate(cur(neurons=(), amp=()), SPEC, 7), np.zeros(5))


@pytest.mark.parametrize(
    "msg, accepted, reason",
    [
        (cur(step=7), {7}, "duplicate_step"),
        (cur(step=3), {3}, "duplicate_step"),
        (cur(step=6), {5}, "past_step"),
        (cur(step=8), set(), "future_step"),
        (cur(step=10**9), set(), "future_step"),
        (Currents(7, np.array([0, 1]), np.array([1.0])), set(), "length_mismatch"),
        (cur(neurons=(0, 1, 2, 3, 15)), set(), "neuron_out_of_range"),
        (cur(neurons=(0, 1, 2, 3, -1)), set(), "neuron_out_of_range"),
        (cur(neurons=(0, 1, 2, 3, 5)), set(), "neuron_not_ctrl"),
        (cur(neurons=(0, 1, 2, 3, 14)), set(), "neuron_not_ctrl"),
        (cur(neurons=(0, 1, 2, 3, 3)), set(), "neuron_repeated"),
        (cur(amp=(1, 2, np.nan, 4, 5)), set(), "non_finite"),
        (cur(amp=(1, 2, np.inf, 4, 5)), set(), "non_finite"),
        (cur(amp=(1, 2, 3, 4, 40.000001)), set(), "out_of_bounds"),
        (cur(amp=(1, 2, 3, -1e-9, 5)), set(), "out_of_bounds"),
    ],
)
def test_every_rejection_reason(msg, accepted, reason):
    assert safety.validate(msg, SPEC, awaited=7, accepted=accepted) == reason
    assert reason in safety.REASONS


def test_reasons_are_counter_names():
    assert all(r.isidentifier() for r in safety.REASONS)
    assert len(set(safety.REASONS)) == len(safety.REASONS)


def test_spec_from_config_and_network():
    cfg = config.load("paper-n15")
    spec = safety.InputSpec.of(cfg, generate(cfg, 0))
    assert spec.n == 15 and spec.ctrl.tolist() == [0, 1, 2, 3, 4] and (spec.u_min, spec.u_max) == (-10.0, 40.0)


# -- nodes against this process ----------------------------------------------


def session_on(port: int) -> zenoh.Session:
    return zenoh.open(runtime.zenoh_config(listen=[f"tcp/127.0.0.1:{port}"]))


def runinfo(cfg, seed: int) -> RunInfo:
    net = generate(cfg, seed)
    return RunInfo(cfg.to_json(), json.dumps(net.to_dict(), sort_keys=True), net.fingerprint(), seed, __version__)


def serve_runinfo(session: zenoh.Session, k: Keys, info: RunInfo):
    data = encode(info)
    return session.declare_queryable(k.runinfo, lambda q: q.reply(k.runinfo, data, encoding=zenoh_encoding(RunInfo)))


def test_plant_rejects_bad_input_and_gives_up_when_no_valid_input_comes(spawn, port, prefix):
    """This process plays the controller: bad messages first, then valid ones, then silence."""
    k = Keys(prefix)
    cfg = config.load("paper-n15")
    init = cfg.init.steps
    ses = session_on(port)
    try:
        inbox = runtime.Inbox()
        subs = [inbox.subscribe(ses, k.potentials, "pot"), inbox.subscribe(ses, k.applied, "applied"),
                inbox.subscribe(ses, k.diagnostics, "diag")]
        plant = spawn.node(
            "plant", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--no-recorder",
            "--set", "clock.step_timeout_s=2", "--wait-timeout", "60",
        )
        run_id = plant_run_id(ses, k)
        out = runtime.Out(ses, k.currents, Currents, run=lambda: run_id)
        token = ses.liveliness().declare_token(k.alive("controller", run_id))
        good = np.full(5, 5.0)
        applied, diag = {}, None
        deadline = time.monotonic() + 90
        while plant.popen.poll() is None and time.monotonic() < deadline:
            m = inbox.get(0.2)
            if m is None:
                continue
            if m.tag == "applied":
                a = decode(m.payload, Currents)
                applied[int(a.step)] = a
                continue
            if m.tag == "diag":
                diag = decode(m.payload, Diagnostics)
                continue
            s = int(decode(m.payload, Potentials).step)
            if s == init:
                bad = [
                    Currents(s, CTRL, np.array([1.0, np.nan, 1, 1, 1])),
                    Currents(s, np.array([0, 1, 2, 3, 5]), good),
                    Currents(s, np.array([0, 1, 2, 3, 999]), good),
                    Currents(s, CTRL, np.array([1.0, 1, 1, 1, 41])),
                    Currents(s + 5, CTRL, good),
                    Currents(3, CTRL, good),  # an initialisation step, long taken
                ]
                for b in bad:
                    out.put(b)
                ses.put(k.currents, b"\x00\x01", encoding=zenoh_encoding(Currents))
                ses.put(k.currents, encode(Currents(s, CTRL, good)), encoding=zenoh_encoding(Potentials))
            if init <= s < init + 3:
                out.put(Currents(s, CTRL, good, 1.5))
                out.put(Currents(s, CTRL, np.zeros(5)))  # a second answer for a step already taken
        assert plant.wait(10) == 1
    finally:
        ses.close()
    err = plant.err
    assert f"no valid currents for step {init + 3}" in err
    assert f"rejected input on {k.currents} at step {init}: non_finite" in err
    for s in range(init, init + 3):
        np.testing.assert_array_equal(applied[s].amplitude, good)
        assert applied[s].neurons.tolist() == CTRL.tolist() and applied[s].solve_ms == 1.5
    assert all(applied[s].neurons.size == 15 for s in range(init))
    counts = dict(zip(diag.names, diag.counts.tolist()))
    for reason in ("non_finite", "neuron_not_ctrl", "neuron_out_of_range", "out_of_bounds", "future_step",
                   "past_step", "decode_truncated", "decode_encoding"):
        assert counts.get(f"rejected.{reason}") == 1, (reason, counts)
    assert counts["rejected.duplicate_step"] == 3 and counts["accepted"] == 3


def test_recorder_keeps_every_sample_unchanged(spawn, port, prefix, tmp_path):
    """This process plays the plant; the recording must hold exactly what was sent."""
    k = Keys(prefix)
    cfg = config.load("paper-n15")
    info = runinfo(cfg, 4)
    path = tmp_path / "rec.mcap"
    ses = session_on(port)
    try:
        qa = serve_runinfo(ses, k, info)
        plant_token = ses.liveliness().declare_token(k.alive("plant"))
        rec = spawn.node("recorder", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--out", str(path),
                         "--wait-for", "none")
        assert not runtime.wait_for_tokens(ses, k, ["recorder"], 60)
        pot = runtime.Out(ses, k.potentials, Potentials)
        stamp = ses.new_timestamp()
        for s in (0, 1, 3):  # step 2 never sent: the recorder must count it lost
            pot.pub.put(encode(Potentials(s, s - 10.0, np.arange(15.0) + s)), timestamp=stamp)
        ses.put(k.potentials, b"\x00\x01\x00\x00garbage", encoding=zenoh_encoding(Potentials))
        ses.put(f"{prefix}/elsewhere", b"hello", encoding="text/plain;odd")
        ses.put(f"{prefix}/raw", b"\xff\xfe")
        stamp_ns = int(stamp.get_time().timestamp() * 1e9)
        runtime.Out(ses, k.events, Event).put(Event(31, 20.0, "plant", "end", "{}"))
        assert rec.wait(30) == 0
    finally:
        ses.close()
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None  # finished, with its footer
        assert r.get_header().library == f"spikeloop {__version__}" and r.get_header().profile == "ros2"
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        assert meta["spikeloop.run"]["fingerprint"] == info.fingerprint
        assert meta["spikeloop.run"]["seed"] == "4" and meta["spikeloop.run"]["prefix"] == prefix
        assert config.from_json(meta["spikeloop.run"]["config_json"]) == cfg
        att = {a.name: a for a in r.iter_attachments()}
        assert att["network.json"].media_type == "application/json"
        assert json.loads(att["network.json"].data) == json.loads(info.network_json)
        rows = [(ch.topic, ch.message_encoding, ch.schema_id, sc.name if sc else None, m)
                for sc, ch, m in r.iter_messages(log_time_order=False)]
        assert all("offered_qos_profiles" in ch.metadata for ch in summary.channels.values())
    by_topic: dict[str, list] = {}
    for row in rows:
        by_topic.setdefault(row[0], []).append(row)
    pots = [row for row in by_topic[k.potentials] if row[1] == "cdr"]
    assert [decode(row[4].data, Potentials).step for row in pots[:3]] == [0, 1, 3]
    assert pots[3][4].data == b"\x00\x01\x00\x00garbage" and pots[3][3] == Potentials.SCHEMA_NAME
    assert [row[4].sequence for row in pots] == [1, 2, 3, 4]
    assert all(row[4].publish_time == stamp_ns for row in pots[:3])
    (odd,) = by_topic[f"{prefix}/elsewhere"]
    assert (odd[1], odd[2], odd[4].data) == ("text/plain;odd", 0, b"hello")
    (raw,) = by_topic[f"{prefix}/raw"]
    assert raw[2] == 0 and raw[4].data == b"\xff\xfe"
    events = [decode(row[4].data, Event) for row in by_topic[k.events]]
    assert [e.kind for e in events] == ["end", "continuity"]
    assert json.loads(events[-1].detail)[k.potentials]["lost"] == 1


def test_controller_refuses_a_network_other_than_the_plants(spawn, port, prefix):
    k = Keys(prefix)
    ses = session_on(port)
    try:
        qa = serve_runinfo(ses, k, runinfo(config.load("paper-n15"), 0))
        ctl = spawn.node("controller", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--seed", "1")
        assert ctl.wait(60) == 1
    finally:
        ses.close()
    assert "network mismatch" in ctl.err and "refusing" in ctl.err


def test_router_serves_until_sigint(spawn, port):
    router = spawn.node("router", "--listen", f"tcp/127.0.0.1:{port}")
    router.wait_for_text("routing on", 30)
    with socket.create_connection(("127.0.0.1", port), timeout=5):
        pass
    router.interrupt()
    assert router.wait(10) == 130  # stopped by Ctrl-C, as a shell tells it


def test_a_client_whose_endpoint_never_answers_says_so_then_gives_up_in_one_line(spawn, port, prefix):
    ctl = spawn.node("controller", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--wait-timeout", "7")
    assert ctl.wait(30) == 1, ctl.err
    lines = ctl.err.strip().splitlines()
    assert len(lines) == 2, ctl.err
    assert lines[0].startswith(f"[controller] warning: nothing answers on tcp/127.0.0.1:{port} yet"), ctl.err
    assert lines[1].startswith(f"[controller] error: nothing answered on tcp/127.0.0.1:{port} within 7 s"), ctl.err


def test_nodes_waiting_behind_a_router_say_how_they_reach_the_bus(spawn, port, prefix):
    """A client of a router with no plant on its prefix, and a peer linked to nothing but the router (what
    every node was before: a router carries no traffic between peers), each say so after a few seconds."""
    router = spawn.node("router", "--listen", f"tcp/127.0.0.1:{port}")
    router.wait_for_text("routing on", 30)
    at = ("--connect", f"tcp/127.0.0.1:{port}", "--wait-timeout", "7")
    ctl = spawn.node("controller", *at, "--prefix", prefix)
    plant = spawn.node("plant", *at, "--prefix", f"{prefix}-elsewhere", "--listen", "tcp/127.0.0.1:0", "--progress", "0")
    assert ctl.wait(30) == 1 and plant.wait(30) == 1, ctl.err + plant.err
    assert (f"no plant has answered on {prefix}/plant/runinfo after 5 s; this node reaches the bus only through "
            f"tcp/127.0.0.1:{port} (a router), prefix {prefix}") in ctl.err, ctl.err
    assert "still waiting for controller, recorder after 5 s; this node listens on tcp/127.0.0.1:0" in plant.err, plant.err
    assert "linked to 1 router(s) and 0 peer(s)" in plant.err and "a router carries no traffic between peers" in plant.err


def test_recent_steps_forgets_old_steps_but_never_lets_them_through():
    recent = safety.RecentSteps(maxlen=3)
    for s in range(10, 15):
        recent.add(s)
    assert len(recent) == 3 and 14 in recent and 12 in recent and 11 not in recent
    msg = Currents(step=11, neurons=np.array([0], dtype=np.uint32), amplitude=np.array([1.0]))
    spec = safety.InputSpec(n=15, ctrl=np.arange(5), u_min=0.0, u_max=40.0)
    # a repeat older than the window is still refused, as a past step
    assert safety.validate(msg, spec, awaited=15, accepted=recent) == "past_step"
    msg.step = 14
    assert safety.validate(msg, spec, awaited=15, accepted=recent) == "duplicate_step"



def test_recorder_counts_steps_lost_before_its_first_sample_and_late_ones_apart(spawn, port, prefix, tmp_path):
    """Potentials 2, 3, 5, 4, 6: steps 0 and 1 never came, 4 came late; the late one must not rewind the count."""
    k = Keys(prefix)
    path = tmp_path / "cont.mcap"
    ses = session_on(port)
    try:
        qa = serve_runinfo(ses, k, runinfo(config.load("paper-n15"), 0))  # noqa: F841  (serving while held)
        plant_token = ses.liveliness().declare_token(k.alive("plant"))  # noqa: F841
        rec = spawn.node("recorder", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--out", str(path),
                         "--wait-for", "none")
        assert not runtime.wait_for_tokens(ses, k, ["recorder"], 60)
        pot = runtime.Out(ses, k.potentials, Potentials)
        for s in (2, 3, 5, 4, 6):
            pot.put(Potentials(s, s - 10.0, np.zeros(15)))
        runtime.Out(ses, k.events, Event).put(Event(7, -3.0, "plant", "end", "{}"))
        assert rec.wait(30) == 0, rec.err[-2000:]
    finally:
        ses.close()
    with open(path, "rb") as f:
        msgs = [(ch.topic, m.data) for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    assert [decode(d, Potentials).step for t, d in msgs if t == k.potentials] == [2, 3, 5, 4, 6]
    (cont,) = [e for e in (decode(d, Event) for t, d in msgs if t == k.events) if e.kind == "continuity"]
    assert json.loads(cont.detail)[k.potentials] == {"received": 5, "first": 2, "last": 6, "lost": 3, "out_of_order": 1}


def test_realtime_hold_stops_at_staleness_and_the_counters_add_up(spawn, port, prefix):
    """This process plays a controller that answers every 8th step on time, one step late, and nothing at the end.

    Every applied current is traced back to the message it came from (its
    solve_ms names the step it was sent for): its own step's, the last
    accepted one held for at most clock.staleness_ms, or zero.
    """
    k = Keys(prefix)
    # the Currents path: this test answers steps itself, as a reactive controller does
    sets = ("clock.mode=realtime", "clock.speed=0.05", "task.t_e=96", "clock.executor=controller")
    cfg = config.load("paper-n15", list(sets))
    init, n, stale = cfg.init.steps, cfg.n_steps, cfg.clock.staleness_ms
    assert cfg.clock.hold and stale == 3.0

    def sent_for(s: int) -> Currents:
        kk = s - init
        return Currents(s, CTRL, np.full(5, 1.0 + kk % 37), kk + 0.5)

    ses = session_on(port)
    on_time, late = set(), 0
    try:
        inbox = runtime.Inbox()
        subs = [inbox.subscribe(ses, k.potentials, "pot"), inbox.subscribe(ses, k.applied, "applied"),  # noqa: F841
                inbox.subscribe(ses, k.events, "events")]
        plant = spawn.node(
            "plant", "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--no-recorder", "--progress", "0",
            *(a for s in sets for a in ("--set", s)),
        )
        run_id = plant_run_id(ses, k)
        out = runtime.Out(ses, k.currents, Currents, run=lambda: run_id)
        token = ses.liveliness().declare_token(k.alive("controller", run_id))  # noqa: F841
        applied, end = {}, None
        deadline = time.monotonic() + 120
        # Applied and events are two publishers: the end event may overtake the last applied.
        while (end is None or len(applied) < init + n) and time.monotonic() < deadline:
            m = inbox.get(0.2)
            if m is None:
                assert plant.popen.poll() is None, plant.err[-3000:]
                continue
            if m.tag == "applied":
                a = decode(m.payload, Currents)
                applied[int(a.step)] = a
            elif m.tag == "events":
                ev = decode(m.payload, Event)
                if ev.kind == "end":
                    end = json.loads(ev.detail)
            else:
                s = int(decode(m.payload, Potentials).step)
                kk = s - init
                if not 0 <= kk < n - 10:  # silence at the end: every message sent is judged before the run ends
                    continue
                if kk % 8 == 0:
                    out.put(sent_for(s))
                    on_time.add(s)
                elif kk % 8 == 5:
                    out.put(sent_for(s - 1))  # for the step just taken without it
                    late += 1
        assert end is not None, plant.err[-3000:]
        assert plant.wait(30) == 0, plant.err[-3000:]
    finally:
        ses.close()
    assert sorted(applied) == list(range(init + n))
    accepted, held, zeroed, stale_zeroed = set(), 0, 0, 0
    last = None
    for s in range(init, init + n):
        a = applied[s]
        assert a.neurons.tolist() == CTRL.tolist()
        own = sent_for(s)
        if s in on_time and a.solve_ms == own.solve_ms:
            np.testing.assert_array_equal(a.amplitude, own.amplitude)
            accepted.add(s)
            last = s
        elif last is not None and (s - last) * cfg.neuron.dt <= stale:
            prev = sent_for(last)
            assert (a.solve_ms, a.amplitude.tolist()) == (prev.solve_ms, prev.amplitude.tolist()), f"step {s} not held"
            held += 1
        else:
            assert not a.amplitude.any() and a.solve_ms == 0.0, f"step {s}: {a.amplitude} applied, {s - last} steps stale"
            zeroed += 1
            stale_zeroed += last is not None
    c = end["counters"]
    assert c["accepted"] == len(accepted) and c["held"] == held and c["zeroed"] == zeroed, (c, len(accepted), held, zeroed)
    assert c["missing"] == held + zeroed == n - len(accepted)
    assert c["late"] == late + len(on_time - accepted), (c, late, len(on_time), len(accepted))
    # The case that matters was exercised: inputs held, then dropped once stale.
    assert len(accepted) >= 3 and held >= 3 and stale_zeroed >= 3, (len(accepted), held, stale_zeroed)


def test_a_plant_stopped_by_ctrl_c_or_a_hangup_says_so_in_its_exit_status(spawn, port, prefix):
    common = ("--listen", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--no-recorder", "--open-loop")
    plant = spawn.node("plant", *common, "--t-end", "600000", "--clock", "realtime")
    plant.wait_for_text("stepping:", 60)
    plant.interrupt()
    assert plant.wait(30) == 130, plant.err[-2000:]  # `plant ... && report ...` must not go on as if it had finished
    assert "stopped by signal" in plant.err
    hung = spawn.node("plant", "--listen", f"tcp/127.0.0.1:{runtime.free_port()}", *common[2:], "--t-end", "600000",
                      "--clock", "realtime")
    hung.wait_for_text("stepping:", 60)
    hung.popen.send_signal(signal.SIGHUP)  # its terminal closed: it still ends its run cleanly
    assert hung.wait(30) == 128 + signal.SIGHUP and "stopped by signal" in hung.err, hung.err[-2000:]


def test_the_stop_event_can_be_set_by_a_handler_that_interrupts_its_own_lock():
    """A second signal landing inside the first one's stop.set() (or a signal inside stop.wait()) sets the
    event from the thread that holds its lock.  A plain Event deadlocks there: 6 of 10 routers given a
    burst of 200 SIGINT/SIGTERM never exited (a script outside the suite: the race is too narrow to
    hit on demand)."""
    import threading

    def set_inside_its_lock(ev):
        with ev._cond:  # where set() or wait() holds it when the signal lands
            ev.set()  # the handler's set, from the same thread

    for ev, should_finish in ((runtime.stop_on_signals(), True), (threading.Event(), False)):
        t = threading.Thread(target=set_inside_its_lock, args=(ev,), daemon=True)
        t.start()
        t.join(timeout=2.0)
        assert (not t.is_alive()) == should_finish  # the plain Event shows what the test guards against
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, signal.SIG_DFL)
