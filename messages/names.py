"""The names of the contract that are not keys: nodes, event kinds, metadata and encodings.

Encodings and the profile are mcap's well-known values, so a recording names
them exactly as every MCAP and ROS 2 tool expects.
"""

from __future__ import annotations

import enum

from mcap.well_known import MessageEncoding, Profile, SchemaEncoding


class NodeName(enum.StrEnum):
    """What each process calls itself: its liveliness token, its Event.node, its diagnostics key."""

    PLANT = "plant"
    CONTROLLER = "controller"
    RECORDER = "recorder"
    REPLAY = "replay"
    VIEW = "view"
    ROUTER = "router"


class EventKind(enum.StrEnum):
    """Event.kind values."""

    START = "start"  # plant: the first step is about to be taken (detail: clock, n_steps, init_steps)
    END = "end"  # plant: the run finished (detail: the summary JSON)
    STOPPED = "stopped"  # plant: stopped by a signal
    ERROR = "error"  # plant: the run failed (detail: the one-line reason)
    CONTROLLER_LOST = "controller_lost"
    CONTROLLER_BACK = "controller_back"
    RECORDER_LOST = "recorder_lost"
    RECORDER_BACK = "recorder_back"
    PLANNER_FAILED = "planner_failed"  # controller: its planner process failed; zero current from then on
    CONTINUITY = "continuity"  # recorder: the per-topic step continuity report at its end


# A plant Event of one of these kinds ends the run for every other node.
RUN_OVER = frozenset({EventKind.END, EventKind.STOPPED, EventKind.ERROR})

# MCAP: the run's resolved config and network, written as this metadata record.
RUN_METADATA = "spikeloop.run"
MESSAGE_ENCODING = MessageEncoding.CDR  # "cdr"
SCHEMA_ENCODING = SchemaEncoding.ROS2  # "ros2msg"
MCAP_PROFILE = Profile.ROS2  # "ros2": what rosbags requires in the header

# The plant's last line on stdout: `SPIKELOOP_SUMMARY <json>`, the detail of its "end" Event.
SUMMARY_TAG = "SPIKELOOP_SUMMARY"
