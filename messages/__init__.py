"""The spikeloop wire contract: key expressions, message types and their codec.

Every channel's publisher and subscriber import this package, and nothing else
defines a message.

Channels (see :class:`Keys`, prefix ``spikeloop`` by default)::

    <prefix>/plant/potentials     Potentials   plant -> controller, every step
    <prefix>/controller/currents  Currents     controller -> plant
    <prefix>/controller/plans     Plan         controller -> the plant's executor
    <prefix>/plant/applied        Currents     what the plant applied
    <prefix>/plant/diagnostics    Diagnostics  plant counters
    <prefix>/<node>/diagnostics   Diagnostics  any other node's counters
    <prefix>/events               Event        any node
    <prefix>/plant/runinfo        RunInfo      once at start, and a queryable
    <prefix>/alive/<node>/<run_id>             liveliness tokens (``<prefix>/alive/<node>``
                                               for a node bound to no run: view, replay)

Steps count simulation steps from the start of initialisation;
``time_ms = (step - init_steps) * dt`` is negative during initialisation and
0 when control starts. Messages carry no sequence number: the recorder detects
loss from ``step`` continuity.

Every message ends with ``run_id``: the plant mints one when it starts
(:func:`new_run_id`: the network fingerprint and a random part), serves it in
RunInfo and stamps it on all it publishes; the controller and the recorder
bind to the first run they accept, stamp it on theirs, and treat a sample of
any other run as a second plant's: counted, never applied or written.

Payloads are ROS 2 CDR (little endian, header ``00 01 00 00``), so MCAP files
record them with message encoding ``cdr`` and ``ros2msg`` schemas that any ROS 2
tool can read, under the MCAP ``ros2`` profile (:data:`MCAP_PROFILE`, channel
metadata :data:`MCAP_CHANNEL_METADATA`). Over zenoh a sample's encoding is
``application/cdr;<schema name>``, e.g.
``application/cdr;spikeloop_msgs/msg/Potentials``; receivers pass it to
:func:`decode` to reject samples that claim another type.

:func:`decode` is safe on untrusted bytes: it returns a message or raises
:class:`DecodeError`, whose ``reason`` is a short code suitable as a counter
name. Decoded arrays are writeable copies owned by the receiver. The codec
checks structure only; whether values are finite or in range is for the
receiver to judge (NaN and Inf decode fine).

Node names, event kinds, the recording's metadata name and the encodings are
in :mod:`.names` (:class:`NodeName`, :class:`EventKind`, :data:`RUN_METADATA`).

Importing this package does not import zenoh; only :func:`zenoh_encoding` does.
"""

from .codec import (
    ENCODING,
    MAX_ELEMENTS,
    MCAP_CHANNEL_METADATA,
    MCAP_PROFILE,
    SCHEMA_ENCODING,
    DecodeError,
    decode,
    decode_any,
    encode,
    schema_from_encoding,
    schema_record,
    schema_text,
    zenoh_encoding,
)
from .keys import DEFAULT_PREFIX, Keys, new_run_id
from .names import MESSAGE_ENCODING, RUN_METADATA, RUN_OVER, SUMMARY_TAG, EventKind, NodeName
from .types import ALL_TYPES, BY_SCHEMA_NAME, Currents, Diagnostics, Event, Plan, Potentials, RunInfo

__all__ = [
    "ALL_TYPES",
    "BY_SCHEMA_NAME",
    "DEFAULT_PREFIX",
    "ENCODING",
    "MAX_ELEMENTS",
    "MCAP_CHANNEL_METADATA",
    "MCAP_PROFILE",
    "MESSAGE_ENCODING",
    "RUN_METADATA",
    "RUN_OVER",
    "SUMMARY_TAG",
    "EventKind",
    "NodeName",
    "SCHEMA_ENCODING",
    "Currents",
    "DecodeError",
    "Diagnostics",
    "Event",
    "Keys",
    "Plan",
    "Potentials",
    "RunInfo",
    "decode",
    "decode_any",
    "encode",
    "new_run_id",
    "schema_from_encoding",
    "schema_record",
    "schema_text",
    "zenoh_encoding",
]
