"""Message types of the spikeloop wire contract.

Each type carries its ROS 2 schema name and its ``.msg`` definition. The
definition text is the single source of truth: the codec derives its layout
from it and the recorder writes it verbatim into MCAP, so field names, order
and types here are a public contract and must not change silently.

Arrays may be given as anything numpy accepts; decoded messages always hold
writeable numpy arrays that the receiver owns.

Every type ends with ``run_id``, the run the sample belongs to. Fields are only
ever appended: a recording made with an older definition (a leading part of
today's fields) still decodes, the fields it lacks taking their defaults.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import ClassVar

import numpy as np


class _Message:
    SCHEMA_NAME: ClassVar[str]
    MSG_DEFINITION: ClassVar[str]
    # Sequences that must have the same length for the message to make sense
    # at all; a mismatch is a structural error, not a semantic one.
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ()
    # A structural check beyond equal lengths, given the field values by name:
    # a reason (text) when they do not fit together, else None.
    shape_problem: ClassVar = None

    # The generated dataclass __eq__ compares arrays with ==, which is
    # ambiguous for numpy arrays; compare element-wise instead. As with
    # floats, NaN is never equal to itself.
    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, (np.ndarray, list)) or isinstance(b, (np.ndarray, list)):
                if not np.array_equal(np.asarray(a), np.asarray(b)):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None


def _empty_f8() -> np.ndarray:
    return np.zeros(0, dtype=np.float64)


def _empty_u4() -> np.ndarray:
    return np.zeros(0, dtype=np.uint32)


def _empty_u8() -> np.ndarray:
    return np.zeros(0, dtype=np.uint64)


@dataclass(eq=False)
class Potentials(_Message):
    """All N membrane potentials at plant step ``step``, before it is taken."""

    SCHEMA_NAME: ClassVar[str] = "spikeloop_msgs/msg/Potentials"
    MSG_DEFINITION: ClassVar[str] = (
        "# Membrane potentials of all neurons, sampled before plant step `step` is taken.\n"
        "# Simulation steps counted from the start of initialisation.\n"
        "uint64 step\n"
        "# (step - init_steps) * dt: negative during initialisation, 0 when control starts.\n"
        "float64 time_ms\n"
        "# One value per neuron, in mV, indexed by neuron id.\n"
        "float64[] v\n"
        "# The run this sample belongs to (RunInfo.run_id, minted by the plant at start); a node bound to\n"
        "# one run treats any other as a second plant. Empty in recordings made before run ids.\n"
        "string run_id\n"
    )

    step: int
    time_ms: float
    v: np.ndarray
    run_id: str = ""


@dataclass(eq=False)
class Currents(_Message):
    """Input currents for one plant step: requested (controller) or applied (plant)."""

    SCHEMA_NAME: ClassVar[str] = "spikeloop_msgs/msg/Currents"
    MSG_DEFINITION: ClassVar[str] = (
        "# Input currents for a single plant step. Published by the controller as a\n"
        "# request and echoed by the plant with what it actually applied.\n"
        "# The plant step these currents apply to.\n"
        "uint64 step\n"
        "# Stimulated neuron ids; neurons not listed receive no input.\n"
        "uint32[] neurons\n"
        "# Current per listed neuron; same length as neurons.\n"
        "float64[] amplitude\n"
        "# Wall time the controller spent computing this input, in ms.\n"
        "float64 solve_ms\n"
        "# The run this sample belongs to (RunInfo.run_id, minted by the plant at start); a node bound to\n"
        "# one run treats any other as a second plant. Empty in recordings made before run ids.\n"
        "string run_id\n"
    )
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ("neurons", "amplitude")

    step: int
    neurons: np.ndarray = field(default_factory=_empty_u4)
    amplitude: np.ndarray = field(default_factory=_empty_f8)
    solve_ms: float = 0.0
    run_id: str = ""


@dataclass(eq=False)
class Diagnostics(_Message):
    """Named counters of a node, e.g. rejected inputs per reason, late or missing inputs."""

    SCHEMA_NAME: ClassVar[str] = "spikeloop_msgs/msg/Diagnostics"
    MSG_DEFINITION: ClassVar[str] = (
        "# Cumulative counters of one node at plant step `step`.\n"
        "uint64 step\n"
        "float64 time_ms\n"
        "# Name of the reporting node.\n"
        "string node\n"
        "# Counter names and values, pairwise; same length.\n"
        "string[] names\n"
        "uint64[] counts\n"
        "# The run this sample belongs to (RunInfo.run_id, minted by the plant at start); a node bound to\n"
        "# one run treats any other as a second plant. Empty in recordings made before run ids.\n"
        "string run_id\n"
    )
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ("names", "counts")

    step: int
    time_ms: float
    node: str
    names: list[str] = field(default_factory=list)
    counts: np.ndarray = field(default_factory=_empty_u8)
    run_id: str = ""


@dataclass(eq=False)
class Event(_Message):
    """Something that happened once: a node started, a phase changed, a fault."""

    SCHEMA_NAME: ClassVar[str] = "spikeloop_msgs/msg/Event"
    MSG_DEFINITION: ClassVar[str] = (
        "# A discrete occurrence in a node, stamped with the plant step it relates to.\n"
        "uint64 step\n"
        "float64 time_ms\n"
        "# Name of the node the event comes from.\n"
        "string node\n"
        "# Short machine-readable category.\n"
        "string kind\n"
        "# Free-form human-readable description.\n"
        "string detail\n"
        "# The run this sample belongs to (RunInfo.run_id, minted by the plant at start); a node bound to\n"
        "# one run treats any other as a second plant. Empty in recordings made before run ids.\n"
        "string run_id\n"
    )

    step: int
    time_ms: float
    node: str
    kind: str
    detail: str = ""
    run_id: str = ""


@dataclass(eq=False)
class RunInfo(_Message):
    """What a run is: the plant's resolved configuration and network."""

    SCHEMA_NAME: ClassVar[str] = "spikeloop_msgs/msg/RunInfo"
    MSG_DEFINITION: ClassVar[str] = (
        "# Published once by the plant at start and served on request.\n"
        "# Fully resolved configuration, as JSON.\n"
        "string config_json\n"
        "# The network the plant simulates, as JSON.\n"
        "string network_json\n"
        "# Digest identifying config and network together.\n"
        "string fingerprint\n"
        "uint64 seed\n"
        "# spikeloop version that produced the run.\n"
        "string version\n"
        "# The run this sample belongs to (RunInfo.run_id, minted by the plant at start); a node bound to\n"
        "# one run treats any other as a second plant. Empty in recordings made before run ids.\n"
        "string run_id\n"
    )

    config_json: str
    network_json: str
    fingerprint: str
    seed: int
    version: str
    run_id: str = ""


@dataclass(eq=False)
class Plan(_Message):
    """Inputs for a run of consecutive plant steps, for an executor next to the plant to apply step by step."""

    SCHEMA_NAME: ClassVar[str] = "spikeloop_msgs/msg/Plan"
    MSG_DEFINITION: ClassVar[str] = (
        "# A controller's plan: the input currents of plant steps first_step .. first_step + steps - 1.\n"
        "# The plant applies, at every step, the entry of the newest valid plan covering it; a plan that\n"
        "# arrives after first_step was taken is discarded, and one with steps = 0 withdraws every\n"
        "# earlier plan (zero current from then on).\n"
        "# The plant step of the observation (Potentials) the plan was predicted from.\n"
        "uint64 made_at\n"
        "# The plant step of the first entry; steps count from the start of initialisation.\n"
        "uint64 first_step\n"
        "# Number of steps the plan covers (its rows).\n"
        "uint64 steps\n"
        "# Stimulated neuron ids, the columns of amplitudes; neurons not listed receive no input.\n"
        "uint32[] neurons\n"
        "# Current per step and listed neuron, row by row: steps x len(neurons) values.\n"
        "float64[] amplitudes\n"
        "# Wall time the planner spent making this plan, in ms.\n"
        "float64 solve_ms\n"
        "# The sender's plan counter, increasing.\n"
        "uint64 plan_id\n"
        "# The run this sample belongs to (RunInfo.run_id, minted by the plant at start); a node bound to\n"
        "# one run treats any other as a second plant. Empty in recordings made before run ids.\n"
        "string run_id\n"
    )

    made_at: int
    first_step: int
    steps: int = 0
    neurons: np.ndarray = field(default_factory=_empty_u4)
    amplitudes: np.ndarray = field(default_factory=_empty_f8)
    solve_ms: float = 0.0
    plan_id: int = 0
    run_id: str = ""

    @staticmethod
    def shape_problem(values: dict) -> str | None:
        """amplitudes must hold steps x len(neurons) values."""
        steps, n, size = int(values["steps"]), len(values["neurons"]), len(values["amplitudes"])
        if steps * n != size:
            return f"Plan needs steps x len(neurons) = {steps} x {n} amplitudes, got {size}"
        return None

    def rows(self) -> np.ndarray:
        """The amplitudes as (steps, len(neurons))."""
        return np.asarray(self.amplitudes, dtype=np.float64).reshape(int(self.steps), len(self.neurons))


ALL_TYPES: tuple[type[_Message], ...] = (Potentials, Currents, Diagnostics, Event, RunInfo, Plan)
BY_SCHEMA_NAME: dict[str, type[_Message]] = {t.SCHEMA_NAME: t for t in ALL_TYPES}
