"""Property tests: decode never fails with anything but DecodeError, and valid
messages survive a round trip bit for bit."""

from __future__ import annotations

import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from spikeloop import messages as m
from spikeloop.messages.codec import MAX_ELEMENTS

U64 = st.integers(0, 2**64 - 1)
F64 = st.floats(width=64)  # NaN and infinities included: the codec carries them
TEXT = st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=24)


def f64_arrays(max_size=40):
    return arrays(np.float64, st.integers(0, max_size), elements=F64)


@st.composite
def currents(draw):
    n = draw(st.integers(0, 30))
    return m.Currents(
        step=draw(U64),
        neurons=draw(arrays(np.uint32, n)),
        amplitude=draw(arrays(np.float64, n, elements=F64)),
        solve_ms=draw(F64),
    )


@st.composite
def diagnostics(draw):
    names = draw(st.lists(TEXT, max_size=8))
    return m.Diagnostics(
        step=draw(U64),
        time_ms=draw(F64),
        node=draw(TEXT),
        names=names,
        counts=draw(arrays(np.uint64, len(names))),
    )


@st.composite
def plans(draw):
    steps, n = draw(st.integers(0, 12)), draw(st.integers(0, 6))
    return m.Plan(
        made_at=draw(U64),
        first_step=draw(U64),
        steps=steps,
        neurons=draw(arrays(np.uint32, n)),
        amplitudes=draw(arrays(np.float64, steps * n, elements=F64)),
        solve_ms=draw(F64),
        plan_id=draw(U64),
    )


MESSAGES = {
    m.Potentials: st.builds(m.Potentials, step=U64, time_ms=F64, v=f64_arrays()),
    m.Currents: currents(),
    m.Diagnostics: diagnostics(),
    m.Event: st.builds(m.Event, step=U64, time_ms=F64, node=TEXT, kind=TEXT, detail=TEXT),
    m.RunInfo: st.builds(
        m.RunInfo, config_json=TEXT, network_json=TEXT, fingerprint=TEXT, seed=U64, version=TEXT
    ),
    m.Plan: plans(),
}
ANY_MESSAGE = st.one_of(*MESSAGES.values())
TYPES = st.sampled_from(m.ALL_TYPES)


def decodes_or_rejects(data, cls):
    try:
        msg = m.decode(data, cls)
    except m.DecodeError as exc:
        assert exc.reason in m.DecodeError.REASONS
        return exc.reason
    assert type(msg) is cls
    # Whatever decodes must be a message the encoder can reproduce.
    m.encode(msg)
    return None


@settings(max_examples=600, deadline=None)
@given(msg=ANY_MESSAGE)
def test_round_trip(msg):
    data = m.encode(msg)
    back = m.decode(data, type(msg))
    assert m.encode(back) == data
    assert m.decode_any(type(msg).SCHEMA_NAME, data).__class__ is type(msg)


@settings(max_examples=500, deadline=None)
@given(data=st.binary(max_size=96), cls=TYPES)
def test_random_bytes(data, cls):
    decodes_or_rejects(data, cls)


@settings(max_examples=500, deadline=None)
@given(body=st.binary(max_size=96), cls=TYPES)
def test_random_bytes_behind_a_valid_header(body, cls):
    decodes_or_rejects(b"\x00\x01\x00\x00" + body, cls)


@settings(max_examples=200, deadline=None)
@given(msg=ANY_MESSAGE)
def test_every_truncation_is_rejected(msg):
    data = m.encode(msg)
    for cut in range(len(data)):
        reason = decodes_or_rejects(data[:cut], type(msg))
        assert reason in {"empty", "truncated", "length"}, (cut, reason)


@settings(max_examples=500, deadline=None)
@given(msg=ANY_MESSAGE, flips=st.lists(st.integers(0, 2**20), min_size=1, max_size=4), other=TYPES)
def test_bit_flips(msg, flips, other):
    data = bytearray(m.encode(msg))
    for bit in flips:
        bit %= len(data) * 8
        data[bit // 8] ^= 1 << (bit % 8)
    decodes_or_rejects(bytes(data), type(msg))
    decodes_or_rejects(bytes(data), other)


@settings(max_examples=500, deadline=None)
@given(
    msg=ANY_MESSAGE,
    slot=st.integers(0, 2**16),
    length=st.sampled_from([2**32 - 1, 2**31, MAX_ELEMENTS + 1, MAX_ELEMENTS, 2**24, 255])
    | st.integers(0, 2**32 - 1),
)
def test_huge_declared_lengths(msg, slot, length):
    data = bytearray(m.encode(msg))
    # Every length prefix sits at a 4-aligned offset after the header.
    offsets = range(4, len(data) - 3, 4)
    at = offsets[slot % len(offsets)]
    data[at : at + 4] = struct.pack("<I", length)
    decodes_or_rejects(bytes(data), type(msg))


@settings(max_examples=200, deadline=None)
@given(msg=ANY_MESSAGE, schema=st.sampled_from(sorted(m.BY_SCHEMA_NAME)) | st.text(max_size=30))
def test_decode_any_with_any_schema_name(msg, schema):
    try:
        m.decode_any(schema, m.encode(msg))
    except m.DecodeError as exc:
        assert exc.reason in m.DecodeError.REASONS
        assert schema in m.BY_SCHEMA_NAME or exc.reason == "schema"


def test_every_type_of_the_contract_is_generated():
    assert set(MESSAGES) == set(m.ALL_TYPES)
