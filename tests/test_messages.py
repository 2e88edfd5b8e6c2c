"""The wire contract: round trips, interoperability with the reference ROS 2
CDR implementation (mcap_ros2), error reasons, keys and encodings."""

from __future__ import annotations

import io
import math
import struct
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from spikeloop import messages as m
from spikeloop.messages.codec import MAX_ELEMENTS

rng = np.random.default_rng(1234)

SAMPLES = {
    m.Potentials: [
        m.Potentials(step=0, time_ms=-250.0, v=np.zeros(0)),
        m.Potentials(step=1, time_ms=0.0, v=np.array([-65.0])),
        m.Potentials(step=2**64 - 1, time_ms=1e300, v=rng.normal(-60.0, 10.0, 1000)),
        m.Potentials(step=7, time_ms=-0.0, v=np.array([np.nan, np.inf, -np.inf, 5e-324])),
    ],
    m.Currents: [
        m.Currents(step=0),
        m.Currents(step=3, neurons=np.array([1, 2, 3]), amplitude=np.array([0.1, 0.2, 0.3]), solve_ms=0.5),
        m.Currents(step=4, neurons=np.array([2**32 - 1], dtype=np.uint32), amplitude=[np.nan], solve_ms=-1.0),
        m.Currents(
            step=5,
            neurons=rng.integers(0, 2**32, 777, dtype=np.uint64),
            amplitude=rng.normal(size=777),
            solve_ms=12.25,
        ),
    ],
    m.Diagnostics: [
        m.Diagnostics(step=0, time_ms=0.0, node=""),
        m.Diagnostics(
            step=9,
            time_ms=-1.5,
            node="plant",
            names=["late", "nan"],
            counts=np.array([3, 2**64 - 1], dtype=np.uint64),
        ),
        m.Diagnostics(
            step=1, time_ms=2.0, node="ctl", names=["", "a", "ab", "abc", "abcd"], counts=np.arange(5)
        ),
    ],
    m.Event: [
        m.Event(step=0, time_ms=0.0, node="", kind=""),
        m.Event(step=10, time_ms=0.1, node="plant", kind="phase", detail="control started"),
        m.Event(step=11, time_ms=0.2, node="контроллер", kind="fault", detail="Δt ≠ 0.1 ms — 💥 日本語"),
    ],
    m.RunInfo: [
        m.RunInfo(config_json="", network_json="", fingerprint="", seed=0, version=""),
        m.RunInfo(
            config_json='{"dt": 0.1, "name": "µ-network"}',
            network_json='{"n": 3, "edges": [[0, 1]]}' * 100,
            fingerprint="sha256:" + "ab" * 32,
            seed=2**64 - 1,
            version="0.1.0",
        ),
    ],
    m.Plan: [
        m.Plan(made_at=0, first_step=0),
        m.Plan(made_at=300, first_step=310, steps=2, neurons=np.array([0, 4]), amplitudes=np.array([1.0, 2.0, 3.0, 40.0]),
               solve_ms=12.5, plan_id=3),
        m.Plan(made_at=2**64 - 1, first_step=2**64 - 1, steps=3, neurons=np.zeros(0, dtype=np.uint32),
               amplitudes=np.zeros(0), solve_ms=np.nan, plan_id=2**64 - 1),
        m.Plan(made_at=1, first_step=2, steps=120, neurons=np.arange(5), amplitudes=rng.normal(size=600), plan_id=1),
    ],
}
ALL_SAMPLES = [(cls, msg) for cls, msgs in SAMPLES.items() for msg in msgs]
SAMPLE_IDS = [f"{cls.__name__}-{i}" for cls, msgs in SAMPLES.items() for i in range(len(msgs))]


def as_plain(msg) -> dict:
    """The message as mcap_ros2 takes it: lists, not numpy arrays."""
    return {
        k: (v.tolist() if isinstance(v, np.ndarray) else list(v) if isinstance(v, list) else v)
        for k, v in vars(msg).items()
    }


def same_value(a, b) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return struct.pack("<d", a) == struct.pack("<d", b)
    if isinstance(a, (list, np.ndarray)) or isinstance(b, (list, np.ndarray)):
        a, b = list(a), list(b)
        return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b))
    return a == b


def reference(cls):
    text = m.schema_text(cls)
    return (
        generate_dynamic(cls.SCHEMA_NAME, text)[cls.SCHEMA_NAME],
        serialize_dynamic(cls.SCHEMA_NAME, text)[cls.SCHEMA_NAME],
    )


REFERENCE = {cls: reference(cls) for cls in m.ALL_TYPES}


# --- round trips and interoperability ----------------------------------------


@pytest.mark.parametrize(("cls", "msg"), ALL_SAMPLES, ids=SAMPLE_IDS)
def test_round_trip(cls, msg):
    data = m.encode(msg)
    assert data[:4] == b"\x00\x01\x00\x00"
    back = m.decode(data, cls)
    assert type(back) is cls
    for name, value in vars(msg).items():
        assert same_value(getattr(back, name), value), name
    assert m.encode(back) == data


@pytest.mark.parametrize(("cls", "msg"), ALL_SAMPLES, ids=SAMPLE_IDS)
def test_reference_reads_our_bytes(cls, msg):
    ref_decode, _ = REFERENCE[cls]
    theirs = ref_decode(m.encode(msg))
    for name, value in vars(msg).items():
        assert same_value(getattr(theirs, name), value), name


@pytest.mark.parametrize(("cls", "msg"), ALL_SAMPLES, ids=SAMPLE_IDS)
def test_we_read_reference_bytes_and_match_them(cls, msg):
    _, ref_encode = REFERENCE[cls]
    theirs = ref_encode(as_plain(msg))
    ours = m.decode(theirs, cls)
    for name, value in vars(msg).items():
        assert same_value(getattr(ours, name), value), name
    assert m.encode(msg) == theirs


def test_decode_any_and_registry():
    assert set(m.BY_SCHEMA_NAME) == {cls.SCHEMA_NAME for cls in m.ALL_TYPES}
    assert all(m.BY_SCHEMA_NAME[cls.SCHEMA_NAME] is cls for cls in m.ALL_TYPES)
    for cls, msg in ALL_SAMPLES:
        assert m.encode(m.decode_any(cls.SCHEMA_NAME, m.encode(msg))) == m.encode(msg)
    with pytest.raises(m.DecodeError) as info:
        m.decode_any("std_msgs/msg/String", m.encode(SAMPLES[m.Event][1]))
    assert info.value.reason == "schema"


def test_schema_texts_match_the_contract():
    expected = {
        m.Potentials: [("uint64", "step"), ("float64", "time_ms"), ("float64[]", "v")],
        m.Currents: [
            ("uint64", "step"),
            ("uint32[]", "neurons"),
            ("float64[]", "amplitude"),
            ("float64", "solve_ms"),
        ],
        m.Diagnostics: [
            ("uint64", "step"),
            ("float64", "time_ms"),
            ("string", "node"),
            ("string[]", "names"),
            ("uint64[]", "counts"),
        ],
        m.Event: [
            ("uint64", "step"),
            ("float64", "time_ms"),
            ("string", "node"),
            ("string", "kind"),
            ("string", "detail"),
        ],
        m.RunInfo: [
            ("string", "config_json"),
            ("string", "network_json"),
            ("string", "fingerprint"),
            ("uint64", "seed"),
            ("string", "version"),
        ],
        m.Plan: [
            ("uint64", "made_at"),
            ("uint64", "first_step"),
            ("uint64", "steps"),
            ("uint32[]", "neurons"),
            ("float64[]", "amplitudes"),
            ("float64", "solve_ms"),
            ("uint64", "plan_id"),
        ],
    }
    for cls, field_list in expected.items():
        lines = [ln.split("#")[0].split() for ln in m.schema_text(cls).splitlines()]
        # every message says which run it belongs to, as its last field
        assert [tuple(ln) for ln in lines if ln] == field_list + [("string", "run_id")]
        assert cls.SCHEMA_NAME == f"spikeloop_msgs/msg/{cls.__name__}"
        name, encoding, data = m.schema_record(cls)
        assert (name, encoding, data.decode()) == (cls.SCHEMA_NAME, "ros2msg", m.schema_text(cls))
    assert (m.ENCODING, m.SCHEMA_ENCODING) == ("cdr", "ros2msg")


def test_mcap_file_readable_by_reference_decoder():
    buf = io.BytesIO()
    writer = Writer(buf)
    writer.start()
    channels = {}
    for cls in m.ALL_TYPES:
        name, encoding, data = m.schema_record(cls)
        schema_id = writer.register_schema(name=name, encoding=encoding, data=data)
        channels[cls] = writer.register_channel(topic=cls.__name__, message_encoding=m.ENCODING, schema_id=schema_id)
    for i, (cls, msg) in enumerate(ALL_SAMPLES):
        writer.add_message(channel_id=channels[cls], log_time=i, data=m.encode(msg), publish_time=i)
    writer.finish()
    buf.seek(0)
    decoded = list(make_reader(buf, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert len(decoded) == len(ALL_SAMPLES)
    for (cls, msg), item in zip(ALL_SAMPLES, decoded):
        assert item.schema.name == cls.SCHEMA_NAME
        assert m.encode(m.decode_any(item.schema.name, item.message.data)) == m.encode(msg)
        for name, value in vars(msg).items():
            assert same_value(getattr(item.decoded_message, name), value)


def test_long_arrays():
    n = 200_000
    msg = m.Currents(step=1, neurons=np.arange(n), amplitude=np.linspace(0, 1, n), solve_ms=1.0)
    back = m.decode(m.encode(msg), m.Currents)
    assert back.neurons.dtype == np.uint32 and back.amplitude.dtype == np.float64
    assert np.array_equal(back.neurons, np.arange(n)) and np.array_equal(back.amplitude, msg.amplitude)


def test_decoded_arrays_are_writeable_copies():
    data = bytearray(m.encode(SAMPLES[m.Potentials][2]))
    msg = m.decode(memoryview(data), m.Potentials)
    before = msg.v.copy()
    data[-8:] = b"\xff" * 8
    assert np.array_equal(msg.v, before)
    msg.v[0] = 1.0
    assert msg.v.flags.writeable and msg.v.flags.owndata


def test_equality():
    a = SAMPLES[m.Currents][1]
    b = m.decode(m.encode(a), m.Currents)
    assert a == b and not (a != b)
    assert b != m.Currents(step=3, neurons=[1, 2, 4], amplitude=[0.1, 0.2, 0.3], solve_ms=0.5)
    assert a != SAMPLES[m.Potentials][0]


# --- what the decoder accepts from other encoders ----------------------------


def test_trailing_zero_padding_is_accepted():
    data = m.encode(SAMPLES[m.Event][1])
    for pad in range(8):
        assert m.decode(data + b"\x00" * pad, m.Event) == SAMPLES[m.Event][1]


def test_padding_count_in_header_options_is_accepted():
    data = m.encode(SAMPLES[m.Event][1])
    for options in (1, 2, 3):
        padded = data[:3] + bytes([options]) + data[4:] + b"\x00" * options
        assert m.decode(padded, m.Event) == SAMPLES[m.Event][1]


def test_empty_string_with_length_zero_is_accepted():
    # step, time_ms, then node/kind/detail/run_id with length 0 and no NUL.
    data = b"\x00\x01\x00\x00" + struct.pack("<Qd", 1, 2.0) + struct.pack("<IIII", 0, 0, 0, 0)
    assert m.decode(data, m.Event) == m.Event(step=1, time_ms=2.0, node="", kind="", detail="")


# --- error reasons ------------------------------------------------------------


def reason_of(data, cls, **kw) -> str:
    with pytest.raises(m.DecodeError) as info:
        m.decode(data, cls, **kw)
    assert isinstance(info.value, ValueError) and str(info.value)
    return info.value.reason


def potentials_with_length(n: int, payload: bytes = b"") -> bytes:
    return b"\x00\x01\x00\x00" + struct.pack("<QdI", 1, 0.0, n) + b"\x00" * 4 + payload


def test_reason_empty_and_truncated():
    assert reason_of(b"", m.Potentials) == "empty"
    assert reason_of(b"\x00\x01", m.Potentials) == "truncated"
    assert reason_of(b"\x00\x01\x00\x00", m.Potentials) == "truncated"
    assert reason_of(m.encode(SAMPLES[m.Potentials][1])[:-1], m.Potentials) == "length"
    assert reason_of(m.encode(SAMPLES[m.Potentials][1])[:15], m.Potentials) == "truncated"


@pytest.mark.parametrize(
    "header",
    [
        b"\x00\x00\x00\x00",
        b"\x00\x07\x00\x00",
        b"\x00\x09\x00\x00",
        b"\x00\x03\x00\x00",
        b"\x01\x01\x00\x00",
        b"\x00\x01\x01\x00",
        b"\x00\x01\x00\x04",
        b"\xff\xff\xff\xff",
    ],
)
def test_reason_header(header):
    data = m.encode(SAMPLES[m.Event][1])
    assert reason_of(header + data[4:], m.Event) == "header"


def test_reason_length():
    assert reason_of(potentials_with_length(2**32 - 1), m.Potentials) == "length"
    assert reason_of(potentials_with_length(MAX_ELEMENTS + 1, b"\x00" * 64), m.Potentials) == "length"
    assert reason_of(potentials_with_length(3, b"\x00" * 16), m.Potentials) == "length"
    assert m.decode(potentials_with_length(3, b"\x00" * 24 + b"\x00" * 4), m.Potentials).v.shape == (3,)  # then run_id ""
    huge_string = b"\x00\x01\x00\x00" + struct.pack("<QdI", 1, 0.0, 2**32 - 1) + b"abc\x00"
    assert reason_of(huge_string, m.Event) == "length"
    many_strings = (
        b"\x00\x01\x00\x00"
        + struct.pack("<QdI", 1, 0.0, 1)
        + b"\x00"
        + b"\x00" * 3
        + struct.pack("<I", 2**31)
    )
    assert reason_of(many_strings, m.Diagnostics) == "length"


def test_reason_oversized():
    data = m.encode(SAMPLES[m.Event][1])
    assert reason_of(data + b"\x00" * 8, m.Event) == "oversized"
    assert reason_of(data + b"\x01", m.Event) == "oversized"
    assert (
        reason_of(m.encode(SAMPLES[m.Potentials][2]) + m.encode(SAMPLES[m.Potentials][2]), m.Potentials)
        == "oversized"
    )


def test_reason_utf8():
    prefix = b"\x00\x01\x00\x00" + struct.pack("<Qd", 1, 0.0)
    tail = struct.pack("<I", 1) + b"\x00" + b"\x00" * 3 + struct.pack("<I", 1) + b"\x00"
    tail += b"\x00" * 3 + struct.pack("<I", 1) + b"\x00"  # run_id ""
    assert reason_of(prefix + struct.pack("<I", 3) + b"\xff\xfe\x00" + b"\x00" + tail, m.Event) == "utf8"
    assert reason_of(prefix + struct.pack("<I", 3) + b"abc" + b"\x00" + tail, m.Event) == "utf8"
    assert reason_of(prefix + struct.pack("<I", 3) + b"a\x00\x00" + b"\x00" + tail, m.Event) == "utf8"
    assert m.decode(prefix + struct.pack("<I", 3) + b"ab\x00" + b"\x00" + tail, m.Event).node == "ab"


def test_reason_mismatch():
    _, ref_encode = REFERENCE[m.Currents]
    data = ref_encode({"step": 1, "neurons": [1, 2], "amplitude": [1.0], "solve_ms": 0.0})
    assert reason_of(data, m.Currents) == "mismatch"
    _, ref_encode = REFERENCE[m.Diagnostics]
    data = ref_encode({"step": 1, "time_ms": 0.0, "node": "p", "names": ["a"], "counts": []})
    assert reason_of(data, m.Diagnostics) == "mismatch"
    # a Plan's amplitudes are steps x len(neurons), or nothing fits together
    _, ref_encode = REFERENCE[m.Plan]
    plan = {"made_at": 1, "first_step": 2, "steps": 3, "neurons": [0, 1], "amplitudes": [1.0] * 5, "solve_ms": 0.0,
            "plan_id": 1}
    assert reason_of(ref_encode(plan), m.Plan) == "mismatch"
    assert reason_of(ref_encode(dict(plan, steps=2**63)), m.Plan) == "mismatch"
    assert m.decode(ref_encode(dict(plan, amplitudes=[1.0] * 6)), m.Plan).rows().shape == (3, 2)
    with pytest.raises(ValueError, match="steps x len"):
        m.encode(m.Plan(1, 2, 3, np.array([0, 1]), np.ones(5)))


def test_reason_encoding():
    data = m.encode(SAMPLES[m.Currents][1])
    assert m.decode(data, m.Currents, encoding=m.zenoh_encoding(m.Currents)) == SAMPLES[m.Currents][1]
    assert m.decode(data, m.Currents, encoding="application/cdr;spikeloop_msgs/msg/Currents").step == 3
    for wrong in (
        m.zenoh_encoding(m.Potentials),
        "application/cdr",
        "application/json;spikeloop_msgs/msg/Currents",
        "zenoh/bytes",
        "",
    ):
        assert reason_of(data, m.Currents, encoding=wrong) == "encoding"


def test_reason_codes_are_documented():
    assert m.DecodeError.REASONS == {
        "empty",
        "truncated",
        "header",
        "length",
        "utf8",
        "oversized",
        "mismatch",
        "schema",
        "encoding",
    }


def test_decode_rejects_non_bytes_and_non_message_types():
    with pytest.raises(TypeError):
        m.decode("not bytes", m.Event)
    with pytest.raises(TypeError):
        m.decode(b"\x00\x01\x00\x00", dict)
    with pytest.raises(TypeError):
        m.encode({"step": 1})


# --- what the encoder refuses -----------------------------------------------


@pytest.mark.parametrize(
    ("msg", "error"),
    [
        (m.Currents(step=1, neurons=[1, 2], amplitude=[1.0]), ValueError),
        (m.Diagnostics(step=1, time_ms=0.0, node="p", names=["a", "b"], counts=[1]), ValueError),
        (m.Currents(step=1, neurons=[-1], amplitude=[1.0]), ValueError),
        (m.Currents(step=1, neurons=np.array([-1]), amplitude=[1.0]), ValueError),
        (m.Currents(step=1, neurons=np.array([2**32]), amplitude=[1.0]), ValueError),
        (m.Currents(step=1, neurons=np.array([1.0]), amplitude=[1.0]), TypeError),
        (m.Currents(step=1, neurons=[1], amplitude=["x"]), TypeError),
        (
            m.Diagnostics(step=1, time_ms=0.0, node="p", names=["a"], counts=np.array([-1], dtype=np.int8)),
            ValueError,
        ),
        (m.Potentials(step=-1, time_ms=0.0, v=[]), ValueError),
        (m.Potentials(step=2**64, time_ms=0.0, v=[]), ValueError),
        (m.Potentials(step=1, time_ms="0", v=[]), ValueError),
        (m.Potentials(step=1, time_ms=0.0, v=np.zeros((2, 2))), ValueError),
        (m.Event(step=1, time_ms=0.0, node="a\x00b", kind="k"), ValueError),
        (m.Event(step=1, time_ms=0.0, node=b"plant", kind="k"), TypeError),
        (m.Diagnostics(step=1, time_ms=0.0, node="p", names="ab", counts=[1, 2]), TypeError),
    ],
)
def test_encode_refuses_what_the_schema_cannot_carry(msg, error):
    with pytest.raises(error):
        m.encode(msg)


def test_encode_accepts_numpy_scalars_and_safe_integer_arrays():
    msg = m.Currents(
        step=np.uint64(2**64 - 1),
        neurons=np.array([0, 2**32 - 1], dtype=np.int64),
        amplitude=np.array([1, 2], dtype=np.float32),
        solve_ms=np.float64(0.25),
    )
    back = m.decode(m.encode(msg), m.Currents)
    assert (
        back.step == 2**64 - 1
        and back.neurons.tolist() == [0, 2**32 - 1]
        and back.amplitude.tolist() == [1.0, 2.0]
    )


# --- keys ---------------------------------------------------------------------


def test_default_keys():
    k = m.Keys()
    assert m.DEFAULT_PREFIX == "spikeloop" and k.prefix == "spikeloop"
    assert k.potentials == "spikeloop/plant/potentials"
    assert k.currents == "spikeloop/controller/currents"
    assert k.plans == "spikeloop/controller/plans"
    assert k.applied == "spikeloop/plant/applied"
    assert k.diagnostics == "spikeloop/plant/diagnostics"
    assert k.events == "spikeloop/events"
    assert k.runinfo == "spikeloop/plant/runinfo"
    assert k.all == "spikeloop/**"
    assert k.alive("plant") == "spikeloop/alive/plant"
    assert k.alive("plant", "abc-01") == "spikeloop/alive/plant/abc-01"
    assert k.alive_any("plant") == "spikeloop/alive/plant/**"
    assert k.alive_all == "spikeloop/alive/**"
    assert k.parse_alive("spikeloop/alive/plant/abc-01") == ("plant", "abc-01")
    assert k.parse_alive("spikeloop/alive/view") == ("view", "")
    assert k.parse_alive("spikeloop/alive/a/b/c") is None and k.parse_alive("other/alive/plant") is None
    assert m.Keys("spikeloop") == k and hash(m.Keys("spikeloop")) == hash(k)


def test_custom_prefix():
    k = m.Keys(prefix="lab/run-7")
    assert k.potentials == "lab/run-7/plant/potentials" and k.all == "lab/run-7/**"
    assert k.alive("controller") == "lab/run-7/alive/controller"


@pytest.mark.parametrize(
    "prefix", ["", "/spikeloop", "spikeloop/", "a//b", "a/*", "a/**", "a$b", "a?x=1", "a#b", "/"]
)
def test_invalid_prefix(prefix):
    with pytest.raises(ValueError, match="prefix"):
        m.Keys(prefix)


@pytest.mark.parametrize("node", ["", "a/b", "*", "x$", "q?", "#"])
def test_invalid_node_name(node):
    with pytest.raises(ValueError, match="node name"):
        m.Keys().alive(node)


def test_keys_are_valid_zenoh_key_expressions():
    zenoh = pytest.importorskip("zenoh")
    k = m.Keys("lab/run7")
    literal = [k.potentials, k.currents, k.plans, k.applied, k.diagnostics, k.events, k.runinfo, k.alive("plant")]
    for key in literal + [k.all, k.alive_all]:
        assert str(zenoh.KeyExpr(key)) == key
    assert zenoh.KeyExpr(k.all).intersects(zenoh.KeyExpr(k.alive("plant")))
    assert zenoh.KeyExpr(k.alive_all).includes(zenoh.KeyExpr(k.alive("plant")))


# --- zenoh encodings ------------------------------------------------------------


def test_zenoh_encoding_round_trip():
    zenoh = pytest.importorskip("zenoh")
    for cls in m.ALL_TYPES:
        enc = m.zenoh_encoding(cls)
        assert isinstance(enc, zenoh.Encoding)
        assert str(enc) == f"application/cdr;{cls.SCHEMA_NAME}"
        assert enc == zenoh.Encoding(f"application/cdr;{cls.SCHEMA_NAME}")
        assert m.schema_from_encoding(enc) == cls.SCHEMA_NAME
        assert m.schema_from_encoding(str(enc)) == cls.SCHEMA_NAME
    assert m.schema_from_encoding(zenoh.Encoding.APPLICATION_CDR) is None
    assert m.schema_from_encoding(zenoh.Encoding.APPLICATION_JSON.with_schema("x")) is None
    assert m.schema_from_encoding(zenoh.Encoding.ZENOH_BYTES) is None


@pytest.mark.slow  # starts a process
def test_importing_messages_does_not_import_zenoh():
    code = (
        "import sys\nfrom spikeloop import messages as m\n"
        "m.decode(m.encode(m.Event(1, 0.0, 'p', 'k')), m.Event)\n"
        "assert 'zenoh' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# --- a random sample of messages against the reference ----------------------


def _float64s():
    return st.floats(allow_nan=False, width=64)


@settings(max_examples=150, deadline=None)
@given(
    step=st.integers(0, 2**64 - 1),
    pairs=st.lists(st.tuples(st.integers(0, 2**32 - 1), _float64s()), max_size=20),
    solve_ms=_float64s(),
)
def test_currents_match_reference(step, pairs, solve_ms):
    msg = m.Currents(
        step=step, neurons=[n for n, _ in pairs], amplitude=[a for _, a in pairs], solve_ms=solve_ms
    )
    ref_decode, ref_encode = REFERENCE[m.Currents]
    data = m.encode(msg)
    assert data == ref_encode(as_plain(msg))
    theirs = ref_decode(data)
    assert theirs.neurons == [n for n, _ in pairs] and same_value(theirs.amplitude, msg.amplitude)


@settings(max_examples=150, deadline=None)
@given(
    node=st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=12),
    names=st.lists(st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=9), max_size=6),
    time_ms=_float64s(),
)
def test_diagnostics_match_reference(node, names, time_ms):
    msg = m.Diagnostics(step=1, time_ms=time_ms, node=node, names=names, counts=list(range(len(names))))
    ref_decode, ref_encode = REFERENCE[m.Diagnostics]
    data = m.encode(msg)
    assert data == ref_encode(as_plain(msg))
    theirs = ref_decode(data)
    assert (theirs.node, theirs.names, theirs.counts) == (node, names, list(range(len(names))))
    assert not math.isnan(theirs.time_ms)


def test_run_ids_are_single_chunks_and_differ():
    a, b = m.new_run_id("3ded34b3ce98129b"), m.new_run_id("3ded34b3ce98129b")
    assert a != b and a.startswith("3ded34b3ce98129b-")
    assert m.Keys().alive("plant", a).count("/") == 3
    with pytest.raises(ValueError, match="run id"):
        m.Keys().alive("plant", "a/b")


# The definitions before run ids were appended (main at 4e6d44e): what recordings of then hold.
OLD_DEFINITIONS = {
    cls: "".join(ln + "\n" for ln in cls.MSG_DEFINITION.splitlines() if "run_id" not in ln and "run this sample" not in ln
                 and "one run treats" not in ln)
    for cls in m.ALL_TYPES
}


@pytest.mark.parametrize(("cls", "msg"), ALL_SAMPLES, ids=SAMPLE_IDS)
def test_an_older_definition_still_decodes(cls, msg):
    """A payload written with the definition of before run ids (by the ROS 2 reference serializer)
    decodes by that recorded definition, run_id empty; today's layout alone refuses it."""
    old = OLD_DEFINITIONS[cls]
    assert "run_id" not in old and old.strip()
    plain = {k: v for k, v in as_plain(msg).items() if k != "run_id"}
    legacy = serialize_dynamic(cls.SCHEMA_NAME, old)[cls.SCHEMA_NAME](plain)
    got = m.decode(legacy, cls, definition=old)
    assert got.run_id == ""
    for name, value in plain.items():
        assert same_value(getattr(got, name), value), name
    with pytest.raises(m.DecodeError):
        m.decode(legacy, cls)
    # a definition that is no older form of today's (a field renamed) is refused, not guessed at
    first = next(ln for ln in old.splitlines() if ln and not ln.startswith("#"))
    renamed = old.replace(first, first + "x", 1)
    with pytest.raises(m.DecodeError) as info:
        m.decode(legacy, cls, definition=renamed)
    assert info.value.reason == "schema"
