"""ROS 2 CDR codec for the spikeloop message types.

Wire format: plain CDR (XCDR1), little endian, as rmw implementations and
``mcap_ros2`` produce it. A 4-byte encapsulation header ``00 01 00 00`` is
followed by the fields in definition order; every primitive is aligned to its
own size counted from the first byte after the header; sequences are a uint32
element count followed by the elements; strings are a uint32 length that
includes a trailing NUL, then the UTF-8 bytes and the NUL.

The layout of every type is derived once, at import, from its ``.msg``
definition, so all types share the same code path. Numeric sequences go
through numpy in one piece.

Decoding is meant for untrusted input: for any bytes it either returns a
message or raises :class:`DecodeError`, and no declared length can make it
allocate more than the payload itself. Decoded arrays are writeable copies
that do not alias the input buffer, so receivers may keep or modify them.
"""

from __future__ import annotations

import functools
import struct
from dataclasses import fields
from typing import TYPE_CHECKING, Any, Callable, NamedTuple

import numpy as np

from .names import MCAP_PROFILE, SCHEMA_ENCODING  # noqa: F401  (re-exported by the package)
from .names import MESSAGE_ENCODING as ENCODING  # noqa: F401  (the codec's name for it)
from .types import ALL_TYPES, BY_SCHEMA_NAME

if TYPE_CHECKING:
    import zenoh

ZENOH_ENCODING_PREFIX = "application/cdr"
MAX_ELEMENTS = 10_000_000

# Under the MCAP ROS 2 profile (MCAP_PROFILE) readers such as rosbags take
# each channel's QoS from its "offered_qos_profiles" metadata.  What a spikeloop publisher offers, in rosbag2's integer form: reliable
# (BLOCK, nothing dropped, hence keep-all), volatile, automatic liveliness,
# no deadline or lifespan (0 = unspecified).
OFFERED_QOS_PROFILES = """\
- history: 2
  depth: 0
  reliability: 1
  durability: 2
  deadline:
    sec: 0
    nsec: 0
  lifespan:
    sec: 0
    nsec: 0
  liveliness: 1
  liveliness_lease_duration:
    sec: 0
    nsec: 0
  avoid_ros_namespace_conventions: false"""
MCAP_CHANNEL_METADATA = {"offered_qos_profiles": OFFERED_QOS_PROFILES}

_HEADER = b"\x00\x01\x00\x00"
# Encoders may pad the payload up to an 8-byte boundary; anything beyond that,
# or any non-zero trailing byte, means the payload is not what it claims.
_MAX_TRAILING_PADDING = 7
_PAD = tuple(b"\x00" * n for n in range(8))
_U32 = struct.Struct("<I")


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type.

    ``reason`` is one of: ``empty`` (no bytes), ``truncated`` (ends inside a
    field), ``header`` (encapsulation other than little-endian plain CDR),
    ``length`` (a sequence or string length beyond the remaining bytes or
    above MAX_ELEMENTS), ``utf8`` (a string that is not NUL-terminated UTF-8
    without interior NULs), ``oversized`` (bytes after the last field other
    than up to 7 zero padding bytes), ``mismatch`` (paired sequences of
    different lengths, or a Plan whose amplitudes are not steps x neurons), ``schema`` (unknown schema name), ``encoding`` (the
    transport encoding names another type or is not CDR).
    """

    REASONS = frozenset(
        {"empty", "truncated", "header", "length", "utf8", "oversized", "mismatch", "schema", "encoding"}
    )

    def __init__(self, reason: str, message: str):
        assert reason in self.REASONS, reason
        super().__init__(f"{message} [{reason}]")
        self.reason = reason


class _Primitive(NamedTuple):
    size: int
    scalar: struct.Struct | None
    dtype: np.dtype | None


# Only what the definitions use; an unknown type fails at import.
_PRIMITIVES = {
    "uint32": _Primitive(4, struct.Struct("<I"), np.dtype("<u4")),
    "uint64": _Primitive(8, struct.Struct("<Q"), np.dtype("<u8")),
    "float64": _Primitive(8, struct.Struct("<d"), np.dtype("<f8")),
    "string": _Primitive(4, None, None),
}


class _Field(NamedTuple):
    name: str
    kind: str
    is_sequence: bool


def _parse_definition(text: str) -> tuple[_Field, ...]:
    parsed = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        kind, name = line.split()
        is_sequence = kind.endswith("[]")
        kind = kind.removesuffix("[]")
        if kind not in _PRIMITIVES:
            raise TypeError(f"unsupported field type {kind!r} in definition")
        parsed.append(_Field(name, kind, is_sequence))
    return tuple(parsed)


# --- encoding -----------------------------------------------------------------

# A writer appends the field's bytes to `out` at relative offset `pos` and
# returns the new offset.
_Writer = Callable[[list, int, Any], int]


def _scalar_writer(f: _Field) -> _Writer:
    prim = _PRIMITIVES[f.kind]
    size, pack = prim.size, prim.scalar.pack

    def write(out: list, pos: int, value: Any) -> int:
        pad = -pos % size
        if pad:
            out.append(_PAD[pad])
        try:
            out.append(pack(value))
        except struct.error as exc:
            raise ValueError(f"field {f.name!r} ({f.kind}): {exc}") from None
        return pos + pad + size

    return write


@functools.cache
def _int_range_check(src: np.dtype, dst: np.dtype) -> tuple[np.dtype, int] | None:
    """How to check that integers of ``src`` fit ``dst``: the unsigned view to
    take and the largest value allowed through it; None when all values fit.

    Through the unsigned view negative values become larger than any valid
    one, so a single max() checks both ends of the range.
    """
    if np.can_cast(src, dst, "safe"):
        return None
    unsigned = np.dtype(src.str.replace("i", "u"))
    return unsigned, min(int(np.iinfo(dst).max), int(np.iinfo(src).max))


def _as_wire_array(f: _Field, value: Any) -> np.ndarray:
    dtype = _PRIMITIVES[f.kind].dtype
    arr = np.asarray(value)
    if arr.ndim != 1:
        raise ValueError(f"field {f.name!r} must be one-dimensional, got shape {arr.shape}")
    if arr.size == 0:
        return arr.astype(dtype)
    if dtype.kind == "f":
        if arr.dtype.kind not in "fiu":
            raise TypeError(f"field {f.name!r} ({f.kind}[]) cannot hold {arr.dtype} values")
    else:
        if arr.dtype.kind not in "iu":
            raise TypeError(f"field {f.name!r} ({f.kind}[]) needs integers, got {arr.dtype}")
        # A plain cast would wrap negative or too large values around silently.
        check = _int_range_check(arr.dtype, dtype)
        if check is not None and arr.view(check[0]).max() > check[1]:
            raise ValueError(
                f"field {f.name!r} ({f.kind}[]) has values in [{arr.min()}, {arr.max()}], "
                f"outside the range of {f.kind}"
            )
    return np.ascontiguousarray(arr, dtype=dtype)


def _array_writer(f: _Field) -> _Writer:
    size = _PRIMITIVES[f.kind].size

    def write(out: list, pos: int, value: Any) -> int:
        arr = _as_wire_array(f, value)
        n = arr.size
        if n > MAX_ELEMENTS:
            raise ValueError(f"field {f.name!r} has {n} elements, more than {MAX_ELEMENTS}")
        pad = -pos % 4
        if pad:
            out.append(_PAD[pad])
        out.append(_U32.pack(n))
        pos += pad + 4
        if n:
            pad = -pos % size
            if pad:
                out.append(_PAD[pad])
            out.append(memoryview(arr))
            pos += pad + n * size
        return pos

    return write


def _encode_string(f: _Field, value: Any) -> bytes:
    if not isinstance(value, str):
        raise TypeError(f"field {f.name!r} must be str, got {type(value).__name__}")
    if "\x00" in value:
        # C readers would cut the string at the NUL.
        raise ValueError(f"field {f.name!r} contains a NUL character")
    raw = value.encode("utf-8")
    return _U32.pack(len(raw) + 1) + raw + b"\x00"


def _string_writer(f: _Field) -> _Writer:
    def write(out: list, pos: int, value: Any) -> int:
        pad = -pos % 4
        if pad:
            out.append(_PAD[pad])
        chunk = _encode_string(f, value)
        out.append(chunk)
        return pos + pad + len(chunk)

    return write


def _string_array_writer(f: _Field) -> _Writer:
    def write(out: list, pos: int, value: Any) -> int:
        if isinstance(value, str):
            raise TypeError(f"field {f.name!r} must be a sequence of str, not a str")
        items = list(value)
        if len(items) > MAX_ELEMENTS:
            raise ValueError(f"field {f.name!r} has {len(items)} elements, more than {MAX_ELEMENTS}")
        pad = -pos % 4
        if pad:
            out.append(_PAD[pad])
        out.append(_U32.pack(len(items)))
        pos += pad + 4
        for item in items:
            pad = -pos % 4
            if pad:
                out.append(_PAD[pad])
            chunk = _encode_string(f, item)
            out.append(chunk)
            pos += pad + len(chunk)
        return pos

    return write


# --- decoding -----------------------------------------------------------------

# A reader takes the buffer, the absolute read position and the end, and
# returns the value and the new absolute position. Alignment counts from the
# byte after the 4-byte header.
_Reader = Callable[[memoryview, int, int], tuple[Any, int]]


def _align(pos: int, size: int) -> int:
    return pos + (-(pos - 4) % size)


def _read_u32(f: _Field, buf: memoryview, pos: int, end: int, what: str) -> tuple[int, int]:
    pos = _align(pos, 4)
    if pos + 4 > end:
        raise DecodeError("truncated", f"payload ends inside {what} of field {f.name!r}")
    return _U32.unpack_from(buf, pos)[0], pos + 4


def _scalar_reader(f: _Field) -> _Reader:
    prim = _PRIMITIVES[f.kind]
    size, unpack = prim.size, prim.scalar.unpack_from

    def read(buf: memoryview, pos: int, end: int) -> tuple[Any, int]:
        pos = _align(pos, size)
        if pos + size > end:
            raise DecodeError("truncated", f"payload ends inside field {f.name!r}")
        return unpack(buf, pos)[0], pos + size

    return read


def _array_reader(f: _Field) -> _Reader:
    prim = _PRIMITIVES[f.kind]
    size, dtype = prim.size, prim.dtype

    def read(buf: memoryview, pos: int, end: int) -> tuple[Any, int]:
        n, pos = _read_u32(f, buf, pos, end, "the length")
        if n == 0:
            # Empty sequences carry no element alignment padding.
            return np.zeros(0, dtype=dtype), pos
        if n > MAX_ELEMENTS:
            raise DecodeError("length", f"field {f.name!r} declares {n} elements, more than {MAX_ELEMENTS}")
        pos = _align(pos, size)
        stop = pos + n * size
        if stop > end:
            raise DecodeError("length", f"field {f.name!r} declares {n} elements, beyond the payload end")
        return np.frombuffer(buf, dtype=dtype, count=n, offset=pos).copy(), stop

    return read


def _read_string(f: _Field, buf: memoryview, pos: int, end: int) -> tuple[str, int]:
    n, pos = _read_u32(f, buf, pos, end, "a string length")
    if n > end - pos:
        raise DecodeError("length", f"string in field {f.name!r} declares {n} bytes, beyond the payload end")
    if n == 0:
        # Some serializers write an empty string as length 0, without the NUL.
        return "", pos
    raw = bytes(buf[pos : pos + n - 1])
    if buf[pos + n - 1] != 0 or b"\x00" in raw:
        raise DecodeError("utf8", f"string in field {f.name!r} is not a single NUL-terminated string")
    try:
        return raw.decode("utf-8"), pos + n
    except UnicodeDecodeError as exc:
        raise DecodeError("utf8", f"string in field {f.name!r} is not UTF-8: {exc.reason}") from None


def _string_reader(f: _Field) -> _Reader:
    return lambda buf, pos, end: _read_string(f, buf, pos, end)


def _string_array_reader(f: _Field) -> _Reader:
    def read(buf: memoryview, pos: int, end: int) -> tuple[Any, int]:
        n, pos = _read_u32(f, buf, pos, end, "the length")
        # Every string takes at least its 4-byte length.
        if n > MAX_ELEMENTS or n > (end - pos) // 4:
            raise DecodeError(
                "length", f"field {f.name!r} declares {n} strings, more than the payload can hold"
            )
        items = []
        for _ in range(n):
            item, pos = _read_string(f, buf, pos, end)
            items.append(item)
        return items, pos

    return read


# --- layouts ------------------------------------------------------------------


class _Layout(NamedTuple):
    fields: tuple[_Field, ...]
    writers: tuple[_Writer, ...]
    readers: tuple[_Reader, ...]
    same_length: tuple[str, ...]
    shape_problem: Callable[[dict[str, Any]], str | None] | None


def _layout_of(parsed: tuple[_Field, ...], same_length: tuple[str, ...], shape_problem) -> _Layout:
    writers, readers = [], []
    for f in parsed:
        if f.kind == "string":
            writers.append(_string_array_writer(f) if f.is_sequence else _string_writer(f))
            readers.append(_string_array_reader(f) if f.is_sequence else _string_reader(f))
        else:
            writers.append(_array_writer(f) if f.is_sequence else _scalar_writer(f))
            readers.append(_array_reader(f) if f.is_sequence else _scalar_reader(f))
    return _Layout(parsed, tuple(writers), tuple(readers), same_length, shape_problem)


def _build_layout(cls: type) -> _Layout:
    parsed = _parse_definition(cls.MSG_DEFINITION)
    declared = tuple(f.name for f in fields(cls))
    if tuple(f.name for f in parsed) != declared:
        raise TypeError(f"{cls.__name__}: fields {declared} do not match its definition")
    return _layout_of(parsed, cls.SAME_LENGTH, cls.shape_problem)


@functools.cache
def _older_layout(cls: type, definition: str) -> _Layout | None:
    """The layout of an older definition of ``cls`` (a recording's schema text), or None when it is not
    one: fields are only appended, so an older definition's fields are a leading part of today's."""
    try:
        parsed = _parse_definition(definition)
    except (TypeError, ValueError):
        return None
    current = _LAYOUTS[cls].fields
    if not parsed or parsed != current[: len(parsed)]:
        return None
    names = {f.name for f in parsed}
    if not set(cls.SAME_LENGTH) <= names:
        return None
    return _layout_of(parsed, cls.SAME_LENGTH, cls.shape_problem)


_LAYOUTS = {cls: _build_layout(cls) for cls in ALL_TYPES}


def _layout(cls: type) -> _Layout:
    try:
        return _LAYOUTS[cls]
    except (KeyError, TypeError):
        raise TypeError(f"{cls!r} is not a spikeloop message type") from None


def _same_length_problem(cls: type, layout: _Layout, values: dict[str, Any]) -> str | None:
    lengths = {name: len(values[name]) for name in layout.same_length}
    if len(set(lengths.values())) > 1:
        return f"{cls.__name__} needs equal lengths, got {lengths}"
    if layout.shape_problem is not None:
        return layout.shape_problem(values)
    return None


# --- public API -----------------------------------------------------------------


def encode(msg: Any) -> bytes:
    """Serialize a message to CDR bytes, header included.

    Raises TypeError or ValueError for values the schema cannot carry
    (negative or too large integers, non-numeric arrays, strings with NUL,
    paired sequences of different lengths).
    """
    layout = _layout(type(msg))
    values = {f.name: getattr(msg, f.name) for f in layout.fields}
    out: list[bytes] = [_HEADER]
    pos = 0
    for f, write in zip(layout.fields, layout.writers):
        pos = write(out, pos, values[f.name])
    # After the writers, so every sequence is known to be one-dimensional.
    if layout.same_length or layout.shape_problem is not None:
        problem = _same_length_problem(type(msg), layout, values)
        if problem:
            raise ValueError(problem)
    return b"".join(out)


def decode(data: bytes | bytearray | memoryview, cls: type, *, encoding: Any = None, definition: str | None = None) -> Any:
    """Deserialize CDR bytes into a message of type ``cls``.

    ``encoding`` is the transport's claim about the payload (a zenoh
    Encoding or its string form); when given it must name ``cls``, else
    DecodeError reason "encoding". ``definition`` is the schema text the bytes
    were written with (a recording's), when it may be an older one of ``cls``:
    the fields it lacks take their defaults; one that is no older form of
    ``cls`` is DecodeError reason "schema". Raises only DecodeError for bad bytes.
    """
    layout = _layout(cls)
    if definition is not None and definition != cls.MSG_DEFINITION:
        older = _older_layout(cls, definition)
        if older is None:
            raise DecodeError("schema", f"the recorded definition of {cls.SCHEMA_NAME} is no older form of today's")
        layout = older
    if encoding is not None:
        claimed = schema_from_encoding(encoding)
        if claimed != cls.SCHEMA_NAME:
            raise DecodeError(
                "encoding", f"expected {ZENOH_ENCODING_PREFIX};{cls.SCHEMA_NAME}, got {str(encoding)!r}"
            )
    buf = memoryview(data).cast("B")
    end = len(buf)
    if end == 0:
        raise DecodeError("empty", "empty payload")
    if end < 4:
        raise DecodeError("truncated", f"{end} bytes, shorter than the encapsulation header")
    # The low two option bits may carry the trailing padding count (RTPS 2.3+).
    if buf[0] != 0 or buf[1] != 1 or buf[2] != 0 or buf[3] & ~0x03:
        raise DecodeError("header", f"encapsulation {bytes(buf[:4]).hex(' ')} is not little-endian plain CDR")
    pos = 4
    values = []
    for read in layout.readers:
        value, pos = read(buf, pos, end)
        values.append(value)
    trailing = buf[pos:end]
    if len(trailing) > _MAX_TRAILING_PADDING or any(trailing):
        raise DecodeError("oversized", f"{len(trailing)} unexpected bytes after the last field")
    if layout.same_length or layout.shape_problem is not None:
        problem = _same_length_problem(cls, layout, dict(zip((f.name for f in layout.fields), values)))
        if problem:
            raise DecodeError("mismatch", problem)
    if len(values) == len(_LAYOUTS[cls].fields):
        return cls(*values)
    return cls(**{f.name: v for f, v in zip(layout.fields, values)})


def decode_any(schema_name: str, data: bytes | bytearray | memoryview, definition: str | None = None) -> Any:
    """Deserialize a payload whose schema is known by name (and maybe its text), e.g. from MCAP."""
    cls = BY_SCHEMA_NAME.get(schema_name)
    if cls is None:
        raise DecodeError("schema", f"unknown schema {schema_name!r}")
    return decode(data, cls, definition=definition)


def schema_text(cls: type) -> str:
    """The ros2msg definition of ``cls``, as recorded into MCAP."""
    _layout(cls)
    return cls.MSG_DEFINITION


def schema_record(cls: type) -> tuple[str, str, bytes]:
    """(name, encoding, data) for ``mcap.writer.Writer.register_schema``."""
    return cls.SCHEMA_NAME, SCHEMA_ENCODING, schema_text(cls).encode("utf-8")


@functools.cache
def zenoh_encoding(cls: type) -> "zenoh.Encoding":
    """The zenoh Encoding of a sample of type ``cls``: CDR tagged with the schema name."""
    import zenoh

    _layout(cls)
    return zenoh.Encoding.APPLICATION_CDR.with_schema(cls.SCHEMA_NAME)


def schema_from_encoding(encoding: Any) -> str | None:
    """The schema name a zenoh Encoding (or its string form) claims, or None.

    None when the encoding is not CDR or carries no schema.
    """
    text = str(encoding)
    mime, _, schema = text.partition(";")
    if mime != ZENOH_ENCODING_PREFIX or not schema:
        return None
    return schema
