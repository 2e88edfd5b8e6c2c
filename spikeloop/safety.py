"""What the plant accepts as control input.

Anything on the bus may publish on the currents key, so the plant judges every
Currents message before a single value of it reaches the network: the current
may only go into V_ctrl, must be finite and within the configured bounds, and
must be meant for the step the plant is about to take.  A rejection is a short
reason string that the plant uses directly as a counter name.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Container
from dataclasses import dataclass
from functools import cached_property

import numpy as np

# Every reason validate() can return, in the order the checks are made.
REASONS = (
    "duplicate_step",  # a message for a step that already had accepted currents
    "past_step",  # for a step the plant has already taken without it
    "future_step",  # for a step the plant has not reached yet
    "length_mismatch",  # neurons and amplitude of different lengths
    "neuron_out_of_range",  # an id outside [0, N)
    "neuron_not_ctrl",  # an id of V1 or V2: the controller may not touch them
    "neuron_repeated",  # the same neuron listed twice (which value would count?)
    "non_finite",  # NaN or +-Inf
    "out_of_bounds",  # outside [u_min, u_max]
)


@dataclass(frozen=True)
class InputSpec:
    n: int
    ctrl: np.ndarray  # V_ctrl neuron ids, in the order of the returned vector
    u_min: float
    u_max: float

    @cached_property
    def slot_of(self) -> np.ndarray:
        """Position of each neuron in the returned vector, -1 outside V_ctrl (built once, not per message)."""
        pos = np.full(self.n, -1, dtype=np.int64)
        pos[self.ctrl] = np.arange(self.ctrl.size)
        return pos

    @classmethod
    def of(cls, cfg, net) -> "InputSpec":
        return cls(net.n, np.asarray(net.ctrl, dtype=np.int64), cfg.controller.u_min, cfg.controller.u_max)


def validate(msg, spec: InputSpec, awaited: int, accepted: Container[int] = ()) -> np.ndarray | str:
    """The per-V_ctrl current vector `msg` asks for at step `awaited`, or why it is refused.

    `accepted` holds the steps that already had currents accepted.  V_ctrl
    neurons the message does not list get zero, as the wire contract says.
    """
    step = int(msg.step)
    if step in accepted:
        return "duplicate_step"
    if step < awaited:
        return "past_step"
    if step > awaited:
        return "future_step"
    neurons = np.asarray(msg.neurons).reshape(-1)
    amp = np.asarray(msg.amplitude, dtype=np.float64).reshape(-1)
    if neurons.size != amp.size:
        return "length_mismatch"
    slot = _judge(neurons, amp, spec)
    if isinstance(slot, str):
        return slot
    out = np.zeros(spec.ctrl.size)
    out[slot] = amp
    return out


def _judge(neurons: np.ndarray, amp: np.ndarray, spec: InputSpec) -> np.ndarray | str:
    """The V_ctrl slot of each listed neuron, or why the neurons or the values are refused."""
    ids = neurons.astype(np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= spec.n):
        return "neuron_out_of_range"
    slot = spec.slot_of[ids]
    if (slot < 0).any():
        return "neuron_not_ctrl"
    if np.unique(ids).size != ids.size:
        return "neuron_repeated"
    if not np.isfinite(amp).all():
        return "non_finite"
    if ((amp < spec.u_min) | (amp > spec.u_max)).any():
        return "out_of_bounds"
    return slot


class RecentSteps:
    """The last `maxlen` steps that had currents accepted, for duplicate detection.

    A plant runs for hours; remembering every accepted step would grow without
    bound.  A repeat of a step older than the window is still refused, as
    "past_step" instead of "duplicate_step".
    """

    def __init__(self, maxlen: int = 4096):
        self._order: deque[int] = deque()
        self._set: set[int] = set()
        self.maxlen = maxlen

    def add(self, step: int) -> None:
        if step in self._set:
            return
        self._order.append(step)
        self._set.add(step)
        if len(self._order) > self.maxlen:
            self._set.discard(self._order.popleft())

    def __contains__(self, step: object) -> bool:
        return step in self._set

    def __len__(self) -> int:
        return len(self._order)



# -- plans (clock.executor = "plant") ------------------------------------------

# The longest plan the plant takes (steps): a plan is held whole until its
# steps are taken, so its size is bounded by this, not by the payload.
MAX_PLAN_STEPS = 100_000

# Every reason validate_plan() can return, in the order the checks are made.
PLAN_REASONS = (
    "past_step",  # its first step was already taken: discarded, never shifted (a late plan)
    "future_step",  # it starts past the run's last step
    "future_observation",  # made from an observation the plant has not published, or after its first step
    "too_long",  # more than MAX_PLAN_STEPS steps
    "length_mismatch",  # amplitudes are not steps x len(neurons)
    "neuron_out_of_range",
    "neuron_not_ctrl",
    "neuron_repeated",
    "non_finite",
    "out_of_bounds",
)


def validate_plan(msg, spec: InputSpec, awaited: int, last_step: int) -> np.ndarray | str:
    """The (steps, len(V_ctrl)) inputs a Plan asks for from its first_step on, or why it is refused.

    `awaited` is the step the plant takes next, `last_step` the run's last
    step.  The checks of a plan's values are those of a Currents message
    (validate), on every row at once: one plan is judged once, not per step.
    A plan with steps = 0 is valid (it withdraws the plans before it) and so
    is one without neurons (zero current).
    """
    first, steps = int(msg.first_step), int(msg.steps)
    if first < awaited and steps > 0:
        return "past_step"
    if first > last_step:
        return "future_step"
    if int(msg.made_at) > awaited or int(msg.made_at) > first:
        return "future_observation"
    if steps > MAX_PLAN_STEPS:
        return "too_long"
    neurons = np.asarray(msg.neurons).reshape(-1)
    amp = np.asarray(msg.amplitudes, dtype=np.float64).reshape(-1)
    if amp.size != steps * neurons.size:
        return "length_mismatch"
    slot = _judge(neurons, amp, spec)
    if isinstance(slot, str):
        return slot
    out = np.zeros((steps, spec.ctrl.size))
    if neurons.size:
        out[:, slot] = amp.reshape(steps, neurons.size)
    return out
