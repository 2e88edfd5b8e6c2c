"""Generated input on every decoder path the nodes use, and on the plant's input validation.

Whatever arrives, a decoder raises only DecodeError, and what spikeloop.safety
lets through is a finite current within [u_min, u_max], for V_ctrl only.
"""

from __future__ import annotations

import json
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spikeloop.messages import ALL_TYPES, Currents, DecodeError, Potentials, RunInfo, decode, decode_any, encode, zenoh_encoding
from spikeloop.nodes import runinfo
from spikeloop import config, safety
from spikeloop.network import generate

CFG = config.load("paper-n15")
NET = generate(CFG, 0)
SPEC = safety.InputSpec.of(CFG, NET)
FAST = settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
edgy_float = st.sampled_from([np.nan, np.inf, -np.inf, 0.0, -0.0, SPEC.u_min, SPEC.u_max, SPEC.u_max + 1e-12,
                              SPEC.u_min - 1e-12, 1e308, -1e308, 5e-324]) | any_float
neuron_id = st.integers(0, SPEC.n + 3) | st.integers(0, 2**32 - 1)
encodings = st.sampled_from([None, *(str(zenoh_encoding(t)) for t in ALL_TYPES), "application/cdr", "text/plain",
                             "application/cdr;spikeloop_msgs/msg/Nope", "", "application/cdr;"])


def expected(msg, awaited: int, accepted) -> list[float] | str:
    """The verdict the wire contract asks for, written out check by check in plain Python.

    Independent of spikeloop.safety: the checks come in the order of
    safety.REASONS, and the first that fails names the rejection.
    """
    step = int(msg.step)
    if step in accepted:
        return "duplicate_step"
    if step != awaited:
        return "past_step" if step < awaited else "future_step"
    neurons = [int(x) for x in np.asarray(msg.neurons).reshape(-1).tolist()]
    amps = [float(x) for x in np.asarray(msg.amplitude, dtype=np.float64).reshape(-1).tolist()]
    ctrl = [int(x) for x in SPEC.ctrl.tolist()]
    if len(neurons) != len(amps):
        return "length_mismatch"
    if any(not 0 <= x < SPEC.n for x in neurons):
        return "neuron_out_of_range"
    if any(x not in ctrl for x in neurons):
        return "neuron_not_ctrl"
    if len(set(neurons)) != len(neurons):
        return "neuron_repeated"
    if any(not math.isfinite(a) for a in amps):
        return "non_finite"
    if any(not SPEC.u_min <= a <= SPEC.u_max for a in amps):
        return "out_of_bounds"
    out = [0.0] * len(ctrl)
    for x, a in zip(neurons, amps):
        out[ctrl.index(x)] = a
    return out


def check_applied(out, msg) -> None:
    """What validate() accepted: the only thing the plant ever applies."""
    assert isinstance(out, np.ndarray) and out.shape == (SPEC.ctrl.size,) and out.dtype == np.float64
    assert np.isfinite(out).all()
    assert ((out >= SPEC.u_min) & (out <= SPEC.u_max)).all()
    # Each listed neuron is in V_ctrl, listed once, and gets exactly its amplitude; the other V_ctrl neurons get zero.
    ids = np.asarray(msg.neurons).tolist()
    assert len(set(ids)) == len(ids), f"neuron listed twice, yet accepted: {ids}"
    listed = dict(zip(ids, np.asarray(msg.amplitude, dtype=np.float64).tolist()))
    assert set(listed) <= set(SPEC.ctrl.tolist())
    for slot, nid in enumerate(SPEC.ctrl.tolist()):
        assert out[slot] == listed.get(nid, 0.0)


def check_verdict(out, msg, awaited: int, accepted) -> None:
    want = expected(msg, awaited, accepted)
    if isinstance(want, str):
        assert out == want, (out, want, msg)
    else:
        assert not isinstance(out, str), (out, want, msg)
        check_applied(out, msg)
        assert out.tolist() == want


def plant_judges(data: bytes, encoding, awaited: int, accepted: set[int]) -> None:
    """The plant's path for one sample on the currents key: decode, then validate."""
    try:
        msg = decode(data, Currents, encoding=encoding)
    except DecodeError as exc:
        assert exc.reason in {"empty", "truncated", "header", "length", "utf8", "oversized", "mismatch", "encoding"}
        return
    out = safety.validate(msg, SPEC, awaited, accepted)
    if isinstance(out, str):
        assert out in safety.REASONS
    else:
        assert int(msg.step) == awaited and awaited not in accepted
    check_verdict(out, msg, awaited, accepted)


@FAST
@given(st.binary(max_size=200), encodings, st.integers(0, 100))
def test_garbage_bytes_on_the_currents_key(data, encoding, awaited):
    plant_judges(data, encoding, awaited, set())


@FAST
@given(
    st.integers(0, 2**64 - 1) | st.integers(0, 40),
    st.lists(neuron_id, max_size=8),
    st.lists(edgy_float, max_size=8),
    st.integers(0, 40),
    st.sets(st.integers(0, 40), max_size=5),
    st.data(),
)
def test_structured_currents_never_apply_an_invalid_value(step, neurons, amps, awaited, accepted, data):
    n = min(len(neurons), len(amps))
    if data.draw(st.booleans()):
        neurons, amps = neurons[:n], amps[:n]  # mostly well-formed, so the value checks get exercised
    if data.draw(st.booleans()):
        step = awaited
    msg = Currents(step, np.asarray(neurons, dtype=np.uint32), np.asarray(amps, dtype=np.float64), 0.0)
    try:
        wire = encode(msg)
    except ValueError:
        # Unequal lengths cannot be encoded; the validator must still refuse them if handed over directly.
        verdict = safety.validate(msg, SPEC, awaited, accepted)
        assert verdict in safety.REASONS
        if step == awaited and awaited not in accepted:
            assert verdict == "length_mismatch"
        check_verdict(verdict, msg, awaited, accepted)
        return
    # Mutate the encoded bytes too: flipped, cut and appended bytes.
    choice = data.draw(st.integers(0, 3))
    if choice == 1 and wire:
        i = data.draw(st.integers(0, len(wire) - 1))
        wire = wire[:i] + bytes([wire[i] ^ data.draw(st.integers(1, 255))]) + wire[i + 1:]
    elif choice == 2:
        wire = wire[: data.draw(st.integers(0, len(wire)))]
    elif choice == 3:
        wire = wire + data.draw(st.binary(min_size=1, max_size=16))
    plant_judges(wire, str(zenoh_encoding(Currents)), awaited, accepted)


ctrl_id = st.sampled_from(SPEC.ctrl.tolist())
near_bounds = st.floats(SPEC.u_min - 1, SPEC.u_max + 1) | st.sampled_from([SPEC.u_min, SPEC.u_max])


@FAST
@given(st.data(), st.integers(0, 40), st.sets(st.integers(0, 40), max_size=3))
def test_messages_close_to_valid_get_exactly_the_contract_s_verdict(data, awaited, accepted):
    """Mostly V_ctrl ids and amplitudes near the bounds: repeats, bound edges and one bad field at a time."""
    n = data.draw(st.integers(0, 7))
    neurons = data.draw(st.lists(ctrl_id | neuron_id, min_size=n, max_size=n))
    amps = data.draw(st.lists(near_bounds | edgy_float, min_size=n, max_size=n))
    step = awaited if data.draw(st.booleans()) else data.draw(st.integers(0, 41))
    msg = Currents(step, np.asarray(neurons, dtype=np.uint32), np.asarray(amps, dtype=np.float64), 0.0)
    check_verdict(safety.validate(msg, SPEC, awaited, accepted), msg, awaited, accepted)
    plant_judges(encode(msg), str(zenoh_encoding(Currents)), awaited, accepted)


@FAST
@given(st.lists(st.integers(-(2**40), 2**40), max_size=6), st.lists(edgy_float, max_size=6), st.integers(0, 40))
def test_validate_on_values_no_decoder_could_produce(neurons, amps, step):
    """Negative and 64-bit ids, as an in-process caller might hand them over."""
    msg = Currents(step, np.asarray(neurons, dtype=np.int64), np.asarray(amps, dtype=np.float64))
    out = safety.validate(msg, SPEC, step)
    if not isinstance(out, str):
        check_applied(out, msg)
    check_verdict(out, msg, step, ())


@FAST
@given(st.binary(max_size=300), encodings, st.sampled_from(ALL_TYPES))
def test_every_decoder_raises_only_decode_error(data, encoding, cls):
    for enc in (None, encoding):
        try:
            decode(data, cls, encoding=enc)
        except DecodeError:
            pass
    try:
        decode_any(cls.SCHEMA_NAME, data)
    except DecodeError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**64 - 1), any_float, st.lists(edgy_float, max_size=20), st.data())
def test_potentials_round_trip_or_reject(step, t, v, data):
    wire = encode(Potentials(step, t, np.asarray(v, dtype=np.float64)))
    cut = data.draw(st.integers(0, len(wire)))
    try:
        p = decode(wire[:cut], Potentials)
    except DecodeError:
        assert cut < len(wire)
        return
    assert int(p.step) == step and p.v.shape == (len(v),)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(json_values, json_values, st.text(max_size=20), st.data())
def test_a_runinfo_reply_is_checked_beyond_its_bytes(cfg_json, net_json, fp, data):
    """A stranger answering the runinfo query cannot hand a node a run that does not hold together."""
    real = json.loads(CFG.to_json()), NET.to_dict()
    # Half the time one half is the real thing, so each check is reached.
    c = real[0] if data.draw(st.booleans()) else cfg_json
    n = real[1] if data.draw(st.booleans()) else net_json
    fp = NET.fingerprint() if data.draw(st.booleans()) else fp
    info = RunInfo(json.dumps(c), json.dumps(n), fp, 0, "x")
    problem = runinfo.runinfo_problem(info)
    genuine = c == real[0] and n == real[1] and fp == NET.fingerprint()
    if genuine:
        assert problem is None
    else:
        assert problem in {"runinfo_config", "runinfo_network", "runinfo_fingerprint", "runinfo_mismatch"}


def test_a_runinfo_whose_config_does_not_give_its_network_is_refused():
    other = config.load("paper-n30")
    info = RunInfo(other.to_json(), json.dumps(NET.to_dict()), NET.fingerprint(), 0, "x")
    assert runinfo.runinfo_problem(info) == "runinfo_mismatch"
    info = RunInfo(CFG.to_json(), json.dumps(NET.to_dict()), NET.fingerprint(), 1, "x")  # another seed
    assert runinfo.runinfo_problem(info) == "runinfo_mismatch"
    assert runinfo.runinfo_problem(RunInfo(CFG.to_json(), json.dumps(NET.to_dict()), NET.fingerprint(), 0, "x")) is None


# -- plans (clock.executor = "plant") -------------------------------------------

LAST = 1000  # the run's last step in these tests


def check_plan_rows(rows, msg) -> None:
    """What validate_plan accepted: rows the executor applies, each as a Currents message would be."""
    steps = int(msg.steps)
    assert isinstance(rows, np.ndarray) and rows.shape == (steps, SPEC.ctrl.size) and rows.dtype == np.float64
    assert np.isfinite(rows).all() and ((rows >= SPEC.u_min) & (rows <= SPEC.u_max)).all()
    amps = np.asarray(msg.amplitudes, dtype=np.float64).reshape(steps, -1) if steps else np.zeros((0, 0))
    for j in range(steps):
        check_applied(rows[j], Currents(0, msg.neurons, amps[j] if amps.size else np.zeros(0)))


@FAST
@given(
    st.integers(0, 60), st.integers(0, 60) | st.integers(0, 2**64 - 1), st.integers(0, 6),
    st.lists(neuron_id, max_size=6), st.lists(edgy_float, max_size=36), st.integers(0, 40), st.data(),
)
def test_structured_plans_never_apply_an_invalid_value(made_at, first, steps, neurons, amps, awaited, data):
    from spikeloop.messages import Plan

    if data.draw(st.booleans()):  # mostly well-formed, so the value checks get exercised
        neurons = list(dict.fromkeys(x % SPEC.n for x in neurons))
        amps = (amps * (steps * len(neurons) + 1))[: steps * len(neurons)]
    msg = Plan(made_at, first, steps, np.array(neurons, dtype=np.uint64), np.array(amps, dtype=np.float64), 0.0, 1)
    out = safety.validate_plan(msg, SPEC, awaited, LAST)
    if isinstance(out, str):
        assert out in safety.PLAN_REASONS
        return
    assert first >= awaited or steps == 0, "a late plan was let through"
    assert first <= LAST and made_at <= min(awaited, first)
    check_plan_rows(out, msg)


@FAST
@given(st.binary(max_size=200), encodings, st.integers(0, 100))
def test_garbage_bytes_on_the_plans_key(data, encoding, awaited):
    from spikeloop.messages import Plan

    try:
        msg = decode(data, Plan, encoding=encoding)
    except DecodeError as exc:
        assert exc.reason in DecodeError.REASONS
        return
    out = safety.validate_plan(msg, SPEC, awaited, LAST)
    if not isinstance(out, str):
        check_plan_rows(out, msg)
