"""Experiment configuration: typed sections loaded from TOML presets or files.

Every parameter of an experiment is a TOML field.  A config is resolved once
(preset or file, then ``--set`` overrides, then validation) and the resolved
form is what the plant publishes and the recorder stores, so a recording alone
says exactly what was run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any


TASK_OBJECTIVES = ("sum", "balanced")


class ConfigError(ValueError):
    """A config file, preset name or override that cannot be used."""


@dataclass(frozen=True)
class NetworkConfig:
    # Explicit module index lists win over module_sizes (neurons are numbered
    # V_ctrl first, then V1, then V2 when only sizes are given).
    ctrl: tuple[int, ...] = ()
    v1: tuple[int, ...] = ()
    v2: tuple[int, ...] = ()
    module_sizes: tuple[int, int, int] = (5, 5, 5)
    # Explicit inhibitory indices win over inhibitory_fraction (drawn per seed).
    inhibitory: tuple[int, ...] | None = None
    inhibitory_fraction: float = 0.2
    p_in: float = 0.5
    p_out: float = 0.125
    # When in_degree > 0 the edge probabilities are derived from a fixed
    # expected in-degree instead (scale presets): a fraction out_fraction of a
    # neuron's expected inputs comes from the other two modules.
    in_degree: float = 0.0
    out_fraction: float = 0.2
    i_ex: float = 15.0
    i_in: float = -3.0


@dataclass(frozen=True)
class NeuronConfig:
    # Named parameter set (see spikeloop.izhikevich.NEURON_TYPES); a, b, c, d
    # override single values of it when set.
    type: str = "fast_spiking"
    a: float | None = None
    b: float | None = None
    c: float | None = None
    d: float | None = None
    v_peak: float = 30.0
    dt: float = 1.0
    # Heterogeneous neurons (the plant's): a, b, c, d of every neuron drawn
    # uniformly within +-jitter of their value, relatively (0.1: +-10 %),
    # seeded by the network seed.  0 is the paper's identical neurons.
    jitter: float = 0.0


@dataclass(frozen=True)
class SynapseConfig:
    # "soft": the paper's sigmoid synapse (the controller's model).
    # "hard": I_ex / I_in while the presynaptic neuron fired within the last
    # tau steps (the continuous problem's synapse; a plant with model mismatch).
    model: str = "soft"
    sigma: float = 0.38
    v_half: float = 20.0
    tau: int = 1


@dataclass(frozen=True)
class InitConfig:
    # v = c, u = 0, then a random current into every neuron for `steps` steps.
    # The paper does not state the distribution: uniform on [0, amplitude) is
    # our default; "normal" draws N(0, amplitude^2).
    steps: int = 10
    distribution: str = "uniform"
    amplitude: float = 10.0


@dataclass(frozen=True)
class TaskConfig:
    # V1 is targeted on [0, t_s), V2 on [t_s, t_e]; runs longer than 2*t_s
    # repeat that schedule with period 2*t_s.
    t_s: float = 10.0
    t_e: float = 20.0
    # What a controller that scores plans maximises (success criterion aside):
    # "sum" is the paper's objective, (V1 - V2 in I1) + (V2 - V1 in I2);
    # "balanced" weighs the I1 margin by i1_weight, so a plan cannot buy its
    # score with I2 alone.  Reported results always use the paper's objective.
    objective: str = "sum"
    i1_weight: float = 3.0


@dataclass(frozen=True)
class ControllerConfig:
    # Registered controller (spikeloop.controllers.REGISTRY): "default" (the
    # exact-model search, also named "search"), "paper" (TDU-MPC as in Aizawa
    # et al.), "tdu" (gradient TDU-MPC), "anytime" (the real-time executor and
    # its planner), or a baseline none/constant/random.
    name: str = "default"
    # Prediction horizon T in steps (the paper's T = 10).  Both MPCs cut it at
    # the end of the episode: the task is only defined on [0, T_e].
    horizon: int = 10
    # "default" plans one schedule period (2 T_s, the whole paper run) ahead,
    # cut at the end of the episode, instead of `horizon`: a fire of V1 late in
    # I1 keeps V1 busy well into I2, which a 10-step window seen from step 0
    # cannot see.
    full_horizon: bool = True
    # Input bounds: the plant refuses currents outside them and the planners
    # ("default", "tdu") project onto them.  A plan holds the V_ctrl
    # neurons it does not drive at u_min below rest, so that the excitatory
    # edges inside V_ctrl (p_in = 1/2) do not fire them too and reach the
    # module that should stay quiet (validation seeds: success 33 -> 34 of 34
    # reachable at N = 15, 24 -> 25 of 25 at N = 30; measured in README.md,
    # "Held below rest").  Not deeper than U_MIN_LIMIT (-25): the Euler map's
    # rest point under a constant current loses stability there, and at -40 a
    # held neuron overshoots upwards and fires (v^2 term).  "paper", "random"
    # and "anytime" use [max(u_min, 0), u_max]: the paper's reading, the
    # exploration recordings behind identify's measured numbers, and the
    # real-time clock, where the hold measured worse.
    u_min: float = -10.0
    u_max: float = 40.0
    # TDU (gradient) part.  iterations ("paper"): Adam steps per
    # incremental-learning stage (stages use horizons 1, 2, .., T).
    # refine_iterations ("default"): Adam steps refining the best sampled plan
    # on the soft model; 0 turns the refinement off (the default, measured in
    # README.md, "Control quality").
    iterations: int = 10
    refine_iterations: int = 0
    lr: float = 2.0
    # Adam's eps: adam_eps for "paper" (torch's default), refine_adam_eps for
    # the refinement of "default", because the sigmoid drive of neurons near
    # rest has gradients ~1e-14 that the usual 1e-8 swallows.
    adam_eps: float = 1e-8
    refine_adam_eps: float = 1e-30
    incremental: bool = True
    warm_start: bool = True
    # First-call initialisation of the "paper" plan, as a fraction of
    # [max(u_min, 0), u_max]: an all-zero plan leaves the control neurons at rest where
    # the cost's gradient vanishes.
    init_fraction: float = 0.5
    # "default" backward pass: the forward drive is the paper's sigmoid
    # (sigma = synapse.sigma), its gradient is taken from a wider sigmoid of
    # slope surrogate_sigma centred at surrogate_v_half, so that neurons far
    # from threshold still tell the optimiser which way to go.
    surrogate_sigma: float = 0.05
    surrogate_v_half: float = -20.0
    # "default" exact-model search: cross-entropy method over input plans with
    # entries in {u_min, u_max} (half of each batch) and continuous values
    # (the other half), `candidates` plans per round, `search_rounds` rounds
    # per re-plan, every plan simulated by the exact plant model in one
    # batched rollout.
    candidates: int = 512
    search_rounds: int = 8
    elite_fraction: float = 0.1
    # Rounds for the first solve of an episode (0: search_rounds).  With the
    # full horizon that solve plans the whole run and every later solve starts
    # from it, so search spent there pays off most; it sets the p99 solve time.
    # One long search, not independent restarts (measured in README.md,
    # "Control quality").
    first_search_rounds: int = 80
    # Rounds the first search goes on for where its plan after
    # first_search_rounds is predicted to fail (it stops at the first plan
    # predicted to succeed), on networks where V_ctrl has an excitatory edge
    # into both modules (network.reachable), where the first solve searches
    # at all, on the lockstep clock only.  On the N = 30 validation seeds the
    # longest such search that succeeded took 1,491 rounds; at N = 30 the
    # full budget is ~25 s.  0: none.
    rescue_rounds: int = 1920
    # Where the plan is still predicted to fail after that, up to
    # rescue_restarts independent searches of restart_rounds each, from the
    # silent plan, under the same conditions; the first plan predicted to
    # succeed is taken.  They end in other local optima than the one long
    # search (measured in README.md, "Control quality"); at N = 30 all of
    # them take ~50 s.  0: none.
    rescue_restarts: int = 16
    restart_rounds: int = 250
    # Where the plan is predicted to fail even then, head_rounds rounds of a
    # search over the inputs that reach V1/V2 inside I1 alone, for plans that
    # meet I1's criterion and leave V1 firing least in I2 without further
    # input; the pulse_keep best of them are followed by the tails of the
    # structured first plans, and the best one predicted to succeed is taken.
    # The long searches fail there by igniting V1 for all of I2 (measured in
    # README.md, "Control quality").  0: none.
    head_rounds: int = 200
    # Where the first search's plan is predicted to fail after its rounds,
    # before the search goes on: up to evolve_rounds generations of an
    # evolutionary search over sparse plans (a few V_ctrl inputs above u_min,
    # graded or at u_max), mutated in one to three entries (or rotated rows)
    # at a time, ranked by success, then I1's criterion, then V2 - 2 V1 in
    # I2.  It stops at the first plan predicted to succeed; where none is
    # found the search goes on as if it had not run.  The cross-entropy
    # searches draw whole plans and miss the rare one that fires V1 without
    # V2: on paper-n15 seed 0 this takes 0.4 s where the stages after it took
    # 20 s and lost; where it finds nothing it costs up to ~8 s at N = 15
    # (measured in README.md, "Control quality").  0: none.
    evolve_rounds: int = 1500
    # Structured first plans, scored before the first search and its start
    # where one beats the silent plan: a pulse of one or two V_ctrl neurons at
    # u_max early in I1 (every start and 1-3 steps), then, after the
    # pulse_keep of them that ignite V1 least in I2, one V_ctrl neuron or all
    # of them driven at u_max from the end of I1.  A random search rarely
    # meets the narrow plans that make V1 fire in I1 without igniting it for
    # I2 (measured in README.md, "Control quality").  0: none.
    pulse_keep: int = 10
    # Plans are scored by the episode's fire counts (observed so far plus
    # predicted): objective - violation_weight * (shortfall from Table I's
    # success criterion, counted in fires), so success comes first.
    violation_weight: float = 30.0
    # The process noise (std of the input current's noise, as
    # noise.current_std) the default controller plans against.  Above 0, a
    # plan's score is a weighted sum over noise_paths sampled noise paths,
    # common to every plan of a solve: its chance of success, its chance of
    # meeting I1's criterion and its mean score (mpc.ROBUST_*), and the first
    # solve neither goes on, restarts nor searches I1 alone (rescue_rounds
    # ...: they rest on an exact prediction).  The mean score alone favours plans that keep V1
    # quiet in I1 (measured in README.md, "The unknown plant").  0: plans are
    # scored on the noiseless prediction.
    noise_std: float = 0.0
    noise_paths: int = 16
    # Event-triggered re-planning ("default"): while the observed v and the
    # reconstructed u stay within event_tolerance of what the current plan
    # predicted, the controller follows that plan and runs only steady_rounds
    # search rounds; a larger deviation (model mismatch, a missed step)
    # triggers a full re-plan with search_rounds.  A negative tolerance
    # re-plans at every step.  On the nominal plant the prediction differs
    # from the plant only by the summation order of the synaptic currents
    # (on dense weights; on CSR weights not at all).  steady_rounds = 8 keeps
    # improving the plan, 0 is the fast variant (measured in README.md,
    # "Control quality").
    event_tolerance: float = 1e-6
    steady_rounds: int = 8
    # "anytime" (spikeloop/anytime.py): every plan searches with
    # anytime_candidates plans a round for at most anytime_rounds rounds, and
    # stops as soon as its period meets Table I's criterion on the model.
    # Smaller than the default's search because a plan must be ready within
    # about a period (2 T_s of wall time) on a real-time clock; the first plan
    # gets no larger search, so lock-step and real time run the same planner.
    anytime_candidates: int = 128
    anytime_rounds: int = 8
    # Real time: a plan's search gets at most anytime_budget x the real time
    # of the steps it commits (a plan must be ready before the one in use
    # runs out, or steps go without input): the planner starts no round that
    # its measured time per round (contention included) says would overrun
    # it.  0 lets every plan search up to anytime_rounds rounds.  0.5 lost
    # the fewest steps of 0, 0.5 and 0.9 in 60 s runs (README.md, "Real-time
    # control").
    anytime_budget: float = 0.5
    # > 0 (lock-step only): every plan after the first is made this many steps
    # ahead, and the first lasts that long: in lock-step (and evaluate) the
    # plan ages and multi-period plans of the real-time clock, deterministic
    # for a seed.
    anytime_delay: int = 0
    # Real time: the increment (0-19) to the planner process's nice value over
    # the controller node's.  Higher leaves the plant, executor and recorder
    # more of a small machine, and the planner less.
    anytime_nice: int = 10
    # "tdu" (spikeloop/tdu.py): tdu_plans plans optimised at once by Adam
    # (step tdu_lr) through the exact map with surrogate gradients (threshold
    # and, with tdu_reset_gradient, the reset: 1 / (1 + tdu_beta |v - v_peak|)^2); tdu_first_iterations Adam
    # steps on the first solve, tdu_iterations after a deviation from the
    # plan's prediction, tdu_steady_iterations while the plant follows it.
    tdu_plans: int = 64
    tdu_first_iterations: int = 30
    tdu_iterations: int = 3
    tdu_steady_iterations: int = 3
    tdu_lr: float = 0.5
    tdu_beta: float = 0.1
    # starts: bang-bang plans, each with an on-probability drawn from
    # [0.02, tdu_start_density]; tdu_reset_gradient lets the surrogate carry
    # gradient through the reset too (off: measured worse, README.md).
    tdu_start_density: float = 0.15
    tdu_reset_gradient: bool = False
    # The combination with the search: tdu_first_search_rounds (first solve)
    # and tdu_search_rounds (later solves) rounds of the "default" search run
    # first, and its best plan joins the batch; 0 is gradient TDU alone.
    tdu_first_search_rounds: int = 0
    tdu_search_rounds: int = 0
    dtype: str = "float64"
    device: str = "cpu"
    seed_offset: int = 1_000_003
    # constant / random baselines
    constant: float = 20.0


# The policies that the anytime controller serves on the real-time clock: they plan ahead.
ANYTIME_POLICIES = ("default", "anytime")


def executor_of(cfg: "Config", policy: str | None = None) -> str:
    """clock.executor with "auto" resolved for `policy` (default: controller.name): "plant" or "controller"."""
    if cfg.clock.executor != "auto":
        return cfg.clock.executor
    return "plant" if (policy or cfg.controller.name) in ANYTIME_POLICIES else "controller"


def unheld_bounds(cfg: "Config") -> tuple[float, float]:
    """[max(u_min, 0), u_max]: the input range of the policies that do not hold V_ctrl below rest
    ("paper", "random", "anytime"; see controller.u_min)."""
    return max(cfg.controller.u_min, 0.0), cfg.controller.u_max


def plant_executes(cfg: "Config", policy: str | None = None) -> bool:
    """The plant applies published Plans itself (clock.executor "plant", or "auto" for a policy that plans
    ahead, on the real-time clock).  `policy`: the policy run (default: the config's controller.name)."""
    return cfg.clock.mode == "realtime" and executor_of(cfg, policy) == "plant"


@dataclass(frozen=True)
class ClockConfig:
    # "lockstep": the plant takes step k only once the currents for step k have
    # arrived (the distributed loop then equals the in-process one exactly).
    # "realtime": the plant takes a step every neuron.dt / speed of wall time
    # whether or not the controller has answered, as a living network would.
    mode: str = "lockstep"
    # Simulated ms per wall-clock ms in realtime mode (2.0 runs twice as fast).
    speed: float = 1.0
    # Realtime, a step without currents of its own: with hold, the last
    # accepted currents are applied again (zero-order hold) while they are at
    # most staleness_ms of simulated time old, zero after that; without hold,
    # zero at once.
    staleness_ms: float = 3.0
    hold: bool = True
    # Lockstep: how long the plant waits for valid currents for one step
    # before it gives up (exit non-zero) rather than hang forever.  The
    # default controller's first solve takes up to ~100 s at N = 30 where it
    # searches on, restarts and searches I1 alone (controller.rescue_rounds,
    # rescue_restarts, head_rounds), more on a loaded machine.
    step_timeout_s: float = 300.0
    # Realtime: where the inputs are taken step by step.  "controller": the
    # controller answers every step's Potentials with Currents for that step.
    # "plant": the controller publishes Plans (inputs for steps ahead) and the
    # plant's own executor applies, at each step, the entry of the newest
    # valid plan covering it, so no step waits for a round trip over the bus.
    # "auto": "plant" for the policies that plan ahead (ANYTIME_POLICIES),
    # "controller" for the reactive ones (executor_of).  The plant resolves it
    # for its own controller.name; a controller node that runs another policy,
    # which auto would resolve otherwise, refuses to start.
    # Lockstep waits for every step's Currents whatever this says.
    executor: str = "auto"
    # executor = "plant": the control phase's clock starts once the first plan
    # is in.  The plant waits at the first control step (at most
    # step_timeout_s) for a plan made for that very step, then steps in real
    # time from there; the experiment starts when its controller is ready,
    # instead of running its first hundreds of steps without input while the
    # first plan is being made.  false: the clock never waits.
    start_on_plan: bool = True


@dataclass(frozen=True)
class NoiseConfig:
    """Noise on the plant (``[noise]``), seeded by the network seed; 0 is off.

    current_std: per-step process noise, N(0, current_std^2) added to the
    input current of every neuron at every step (initialisation included).
    v_std: measurement noise, N(0, v_std^2) added to the potentials the plant
    publishes; the plant's own state stays exact.  Process and measurement
    noise are drawn from separate streams (seed, seed_offset, 1 / 2).
    """

    current_std: float = 0.0
    v_std: float = 0.0
    seed_offset: int = 0x6E015E


@dataclass(frozen=True)
class PlantConfig:
    # private: the plant publishes its RunInfo without the network and its
    # neuron parameters; a controller facing it needs a model it was given.
    private: bool = False


# clock.executor: who applies the inputs step by step on the real-time clock
EXECUTORS = ("auto", "controller", "plant")
CONTROLLER_LOST_POLICIES = ("stop", "open_loop", "wait")
RECORDER_LOST_POLICIES = ("continue", "stop")


@dataclass(frozen=True)
class FaultConfig:
    """What the plant does when another node dies (``[faults]``).

    The controller counts as lost when its liveliness token goes (a killed
    process's link closes at once; a hung one's after Zenoh's lease), or when
    no valid currents came for clock.step_timeout_s (lockstep) or
    controller_timeout_s of wall time (realtime).  From the next step on the
    plant applies zero current, records an Event "controller_lost", and then,
    per on_controller_lost:

    * "stop": ends the run at once with an error (exit status 1);
    * "open_loop": keeps stepping with zero current; a controller that comes
      back (token, or valid currents again) takes over ("controller_back");
    * "wait": lockstep pauses, applying nothing, and realtime keeps stepping
      with zero current, until a controller is back or wait_timeout_s has
      passed (then as "stop").

    A lost recorder is an Event "recorder_lost" and, per on_recorder_lost,
    "continue" (the run goes on unrecorded) or "stop" (error, exit status 1).
    """

    on_controller_lost: str = "stop"
    controller_timeout_s: float = 5.0
    wait_timeout_s: float = 30.0
    on_recorder_lost: str = "continue"

    def __post_init__(self) -> None:
        if self.on_controller_lost not in CONTROLLER_LOST_POLICIES:
            raise ConfigError(f"faults.on_controller_lost must be one of {', '.join(CONTROLLER_LOST_POLICIES)}")
        if self.on_recorder_lost not in RECORDER_LOST_POLICIES:
            raise ConfigError(f"faults.on_recorder_lost must be one of {', '.join(RECORDER_LOST_POLICIES)}")
        if not (self.controller_timeout_s > 0 and self.wait_timeout_s > 0):
            raise ConfigError("faults.controller_timeout_s and faults.wait_timeout_s must be > 0")


@dataclass(frozen=True)
class Config:
    name: str = "custom"
    network: NetworkConfig = field(default_factory=NetworkConfig)
    neuron: NeuronConfig = field(default_factory=NeuronConfig)
    synapse: SynapseConfig = field(default_factory=SynapseConfig)
    init: InitConfig = field(default_factory=InitConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    clock: ClockConfig = field(default_factory=ClockConfig)
    faults: FaultConfig = field(default_factory=FaultConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)

    @property
    def n_steps(self) -> int:
        """Control steps: inputs for k = 0 .. n_steps-1, potentials up to n_steps."""
        return int(round(self.task.t_e / self.neuron.dt))

    @property
    def switch_step(self) -> int:
        return int(round(self.task.t_s / self.neuron.dt))

    def to_dict(self) -> dict[str, Any]:
        return _plain(dataclasses.asdict(self))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def replace(self, **sections: Any) -> "Config":
        return dataclasses.replace(self, **sections)


_SECTIONS = {
    "network": NetworkConfig,
    "neuron": NeuronConfig,
    "synapse": SynapseConfig,
    "init": InitConfig,
    "task": TaskConfig,
    "controller": ControllerConfig,
    "clock": ClockConfig,
    "faults": FaultConfig,
    "noise": NoiseConfig,
    "plant": PlantConfig,
}


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _int(value: Any) -> int:
    # bool is an int to Python, and int(4.5) is 4: neither may pass for an integer.
    if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
        raise TypeError("expected an integer")
    return int(value)


def _coerce(cls: type, key: str, value: Any, where: str) -> Any:
    ftype = {f.name: f.type for f in dataclasses.fields(cls)}[key]
    text = str(ftype)
    try:
        if "tuple" in text:
            if value is None:
                return None
            if not isinstance(value, (list, tuple)):
                raise TypeError("expected a list")
            return tuple(_int(x) for x in value)
        if value is None:
            return None
        if text.startswith("bool"):
            if isinstance(value, str):
                if value.lower() in ("true", "1", "yes"):
                    return True
                if value.lower() in ("false", "0", "no"):
                    return False
            elif isinstance(value, bool) or value in (0, 1):
                return bool(value)
            raise TypeError("expected true/false")
        if text.startswith("int"):
            return _int(value)
        if "float" in text:
            if isinstance(value, bool):
                raise TypeError("expected a number")
            return float(value)
        if text.startswith("str"):
            if not isinstance(value, str):
                raise TypeError("expected a string")
            return value
    except (TypeError, ValueError, OverflowError) as exc:
        raise ConfigError(f"{where}.{key}: {exc} (got {value!r})") from None
    return value


def from_dict(data: dict[str, Any], name: str | None = None) -> Config:
    """Build a validated Config from plain TOML/JSON data."""
    if not isinstance(data, dict):
        raise ConfigError("a config must be a table of sections")
    unknown = set(data) - set(_SECTIONS) - {"name"}
    if unknown:
        raise ConfigError(f"unknown config section(s): {sorted(unknown)}")
    sections = {}
    for sec, cls in _SECTIONS.items():
        raw = data.get(sec, {})
        if not isinstance(raw, dict):
            raise ConfigError(f"[{sec}] must be a table")
        names = {f.name for f in dataclasses.fields(cls)}
        bad = set(raw) - names
        if bad:
            raise ConfigError(f"unknown field(s) in [{sec}]: {sorted(bad)}")
        sections[sec] = cls(**{k: _coerce(cls, k, v, sec) for k, v in raw.items()})
    cfg = Config(name=str(data.get("name", name or "custom")), **sections)
    validate(cfg)
    return cfg


# Field rules: (check, what it must be).  Every float must be finite (NaN
# passes every `<` test and would only show up as silent nonsense in a run).
def _finite(x: float) -> bool:
    return math.isfinite(x)


_POSITIVE = (lambda x: _finite(x) and x > 0, "a finite number > 0")
_NONNEG = (lambda x: _finite(x) and x >= 0, "a finite number >= 0")
_FINITE = (_finite, "a finite number")
# Under a constant current below about -25 the Euler map's rest point of a held
# neuron loses stability (README.md, "Held below rest"): no deeper input bound.
U_MIN_LIMIT = -25.0
_FRACTION = (lambda x: _finite(x) and 0 <= x <= 1, "in [0, 1]")
_COUNT = (lambda x: x >= 0, "an integer >= 0")
_AT_LEAST_1 = (lambda x: x >= 1, "an integer >= 1")


def _one_of(*options: str) -> tuple:
    return (lambda x: x in options, "one of " + ", ".join(repr(o) for o in options))


_RULES: dict[str, dict[str, tuple]] = {
    "network": {
        "inhibitory_fraction": _FRACTION, "p_in": _FRACTION, "p_out": _FRACTION, "out_fraction": _FRACTION,
        "in_degree": _NONNEG, "i_ex": _FINITE, "i_in": _FINITE,
    },
    "neuron": {"a": _FINITE, "b": _FINITE, "c": _FINITE, "d": _FINITE, "v_peak": _FINITE, "dt": _POSITIVE},
    "synapse": {"model": _one_of("soft", "hard"), "sigma": _POSITIVE, "v_half": _FINITE, "tau": _AT_LEAST_1},
    "init": {"steps": _COUNT, "distribution": _one_of("uniform", "normal"), "amplitude": _NONNEG},
    "task": {"t_s": _POSITIVE, "t_e": _POSITIVE, "objective": _one_of(*TASK_OBJECTIVES), "i1_weight": _POSITIVE},
    "controller": {
        "name": (lambda x: bool(x.strip()), "a non-empty name"),
        "horizon": _AT_LEAST_1,
        "u_min": (lambda x: _finite(x) and x >= U_MIN_LIMIT, f"a finite number >= {U_MIN_LIMIT:g} (below it the Euler map's rest point is unstable)"),
        "u_max": (lambda x: _finite(x) and x > 0, "a finite number > 0"),
        "iterations": _COUNT, "refine_iterations": _COUNT, "lr": _POSITIVE,
        "adam_eps": _POSITIVE, "refine_adam_eps": _POSITIVE, "init_fraction": _FRACTION,
        "surrogate_sigma": _POSITIVE, "surrogate_v_half": _FINITE,
        "candidates": _AT_LEAST_1, "search_rounds": _COUNT, "first_search_rounds": _COUNT, "pulse_keep": _COUNT,
        "rescue_rounds": _COUNT, "rescue_restarts": _COUNT, "restart_rounds": _AT_LEAST_1, "head_rounds": _COUNT, "evolve_rounds": _COUNT,
        "elite_fraction": (lambda x: _finite(x) and 0 < x <= 1, "in (0, 1]"),
        "violation_weight": _NONNEG, "noise_std": (lambda x: _finite(x) and 0 <= x <= 100, "a number 0-100"),
        "noise_paths": (lambda x: 1 <= x <= 1024, "an integer 1-1024"), "anytime_budget": _NONNEG, "anytime_delay": _COUNT, "anytime_nice": (lambda x: 0 <= x <= 19, "an integer 0-19"), "event_tolerance": _FINITE, "steady_rounds": _COUNT,
        "dtype": _one_of("float32", "float64"), "device": (lambda x: x == "cpu" or re.fullmatch(r"cuda(:\d+)?", x) is not None, "cpu, cuda or cuda:N"),
        "seed_offset": _COUNT, "constant": _FINITE,
        "tdu_plans": _AT_LEAST_1, "tdu_first_iterations": _COUNT, "tdu_iterations": _COUNT,
        "tdu_steady_iterations": _COUNT, "tdu_first_search_rounds": _COUNT, "tdu_search_rounds": _COUNT, "tdu_lr": _POSITIVE, "tdu_beta": _POSITIVE,
        "tdu_start_density": (lambda x: _finite(x) and 0.02 <= x <= 1, "in [0.02, 1]"),
    },
    "clock": {
        "mode": _one_of("lockstep", "realtime"), "speed": _POSITIVE, "staleness_ms": _NONNEG,
        "step_timeout_s": _POSITIVE, "executor": _one_of(*EXECUTORS),
    },
    "faults": {"controller_timeout_s": _POSITIVE, "wait_timeout_s": _POSITIVE},
    "noise": {"current_std": _NONNEG, "v_std": _NONNEG, "seed_offset": _COUNT},
}
# jitter below 1: at +-100 % a parameter could be drawn as 0 or change sign.
_RULES["neuron"]["jitter"] = (lambda x: _finite(x) and 0 <= x < 1, "in [0, 1)")


# The longest run, in plant steps (init.steps + control steps).  Per-step
# arrays are sized for the whole run up front: the plant keeps three timings
# a step for its summary (24 bytes a step, 240 MB at the bound), `report` and
# `identify` the potentials of every step (8 bytes a neuron a step, 1.2 GB at
# N = 15), and the plant draws init.steps x N init currents at once.  At
# dt = 1 ms the bound is 2.8 hours of run time.
MAX_STEPS = 10_000_000


def whole_steps(t: float, dt: float) -> bool:
    """Whether t is a whole number of dt steps (to a relative 1e-9)."""
    n = t / dt
    return abs(n - round(n)) <= 1e-9 * max(1.0, abs(n))


def validate(cfg: Config) -> None:
    """Every field, with a one-line ConfigError naming the first one that is wrong."""
    for sec, rules in _RULES.items():
        section = getattr(cfg, sec)
        for key, (ok, what) in rules.items():
            value = getattr(section, key)
            if value is not None and not ok(value):
                raise ConfigError(f"{sec}.{key} must be {what} (got {value!r})")
    net, task, neu = cfg.network, cfg.task, cfg.neuron
    for key in ("t_s", "t_e"):
        t = getattr(task, key)
        if t < neu.dt or not whole_steps(t, neu.dt):
            raise ConfigError(f"task.{key} must be a whole number (>= 1) of neuron.dt = {neu.dt:g} ms steps (got {t!r})")
    if not task.t_s < task.t_e:
        raise ConfigError(f"task needs t_s < t_e: task.t_s is {task.t_s!r}, task.t_e {task.t_e!r}")
    total = cfg.init.steps + cfg.n_steps
    if total > MAX_STEPS:
        what = f"init.steps = {cfg.init.steps}" if cfg.init.steps > cfg.n_steps else f"task.t_e = {task.t_e:g} ms"
        raise ConfigError(
            f"{what} makes a run of {total:.4g} steps (init.steps + task.t_e / neuron.dt); at most {MAX_STEPS:,}, "
            f"{MAX_STEPS * neu.dt / 3.6e6:.3g} h at neuron.dt = {neu.dt:g} ms (the plant and report hold arrays of every step)")
    if cfg.controller.u_min > cfg.controller.u_max:
        raise ConfigError("controller.u_min must be <= controller.u_max")
    if net.ctrl or net.v1 or net.v2:
        lists = {"ctrl": net.ctrl, "v1": net.v1, "v2": net.v2}
        for name, m in lists.items():
            if len(set(m)) != len(m):
                twice = sorted({i for i in m if list(m).count(i) > 1})
                raise ConfigError(f"network.ctrl/v1/v2 must partition 0..N-1: network.{name} repeats {twice}")
        if any(not m for m in lists.values()):
            raise ConfigError("network.ctrl, v1 and v2 must all be given (non-empty)")
        seen: dict[int, str] = {}
        for name, m in lists.items():
            for i in m:
                if i in seen:
                    raise ConfigError(f"network.ctrl/v1/v2 must partition 0..N-1: {i} is in both network.{seen[i]} "
                                      f"and network.{name}")
                seen[i] = name
        n_all = len(seen)
        if sorted(seen) != list(range(n_all)):
            outside = sorted(i for i in seen if not 0 <= i < n_all)
            gaps = sorted(set(range(n_all)) - set(seen))
            raise ConfigError(f"network.ctrl/v1/v2 must partition 0..N-1 (N = {n_all}): "
                              + "; ".join(x for x in (f"{outside} outside it" if outside else "",
                                                      f"{gaps} in none" if gaps else "") if x))
    elif len(net.module_sizes) != 3 or any(s < 1 for s in net.module_sizes):
        raise ConfigError("network.module_sizes needs three positive sizes")
    n = len(net.ctrl) + len(net.v1) + len(net.v2) or sum(net.module_sizes)
    if net.inhibitory is not None and any(not 0 <= i < n for i in net.inhibitory):
        raise ConfigError(f"network.inhibitory indices must be in [0, {n})")
    if net.inhibitory is not None and len(set(net.inhibitory)) != len(net.inhibitory):
        raise ConfigError(f"network.inhibitory repeats an index (got {list(net.inhibitory)})")
    from .izhikevich import NEURON_TYPES  # local: izhikevich imports nothing from here

    if neu.type not in NEURON_TYPES:
        raise ConfigError(f"neuron.type must be one of {sorted(NEURON_TYPES)}")


def preset_names() -> list[str]:
    return sorted(
        p.name[:-5] for p in resources.files("spikeloop.presets").iterdir() if p.name.endswith(".toml")
    )


def _load_raw(spec: str) -> tuple[dict[str, Any], str]:
    path = Path(spec)
    if path.suffix == ".toml" or path.exists():
        try:
            return tomllib.loads(path.read_text()), path.stem
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {spec}") from None
        except IsADirectoryError:
            raise ConfigError(f"{spec}: is a directory, not a preset name or TOML file") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{spec}: not a TOML file (not text; a recording? give a preset name or TOML file)") from None
        except OSError as exc:
            raise ConfigError(f"{spec}: cannot read: {exc.strerror or exc}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{spec}: invalid TOML: {exc}") from None
    res = resources.files("spikeloop.presets") / f"{spec}.toml"
    if not res.is_file():
        raise ConfigError(f"unknown preset {spec!r}; presets: {', '.join(preset_names())}")
    return tomllib.loads(res.read_text()), spec


def parse_override(text: str, flag: str = "--set") -> tuple[list[str], Any]:
    """'section.field=value' -> (['section', 'field'], value parsed as TOML); `flag` names the option in errors."""
    if "=" not in text:
        raise ConfigError(f"{flag} expects FIELD=VALUE, got {text!r}")
    key, raw = text.split("=", 1)
    path = [p.strip() for p in key.strip().split(".")]
    if len(path) != 2 or not all(path):
        raise ConfigError(f"{flag} field must be section.field, got {key!r}")
    try:
        value = tomllib.loads(f"x = {raw}")["x"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word such as `hard` or `realtime`
    return path, value


# Sections that --plant-set refuses: they are not the plant's alone.  The
# task is the experiment's (the plant's schedule and the controller's
# objective), and [controller] the controller's (its u_min/u_max bound the
# plant's inputs too).  In `run` the controller takes its config from the
# plant, in `evaluate` it does not, so either would differ between them.
NOT_PLANT_ONLY = {
    "task": "the experiment's, for the plant's schedule and the controller's objective alike",
    "controller": "the controller's (u_min and u_max bound the plant's inputs and the controller's plans alike)",
    "neuron.dt": "the step that the task's intervals and every plan are counted in, shared by plant and controller",
}


def plant_overrides(overrides: list[str] | tuple[str, ...]) -> list[str]:
    """--plant-set's FIELD=VALUE list, refused where a field is not the plant's alone (NOT_PLANT_ONLY)."""
    for text in overrides:
        (sec, key), _ = parse_override(text, "--plant-set")
        for what in (sec, f"{sec}.{key}"):
            if what in NOT_PLANT_ONLY:
                name = f"[{sec}]" if what == sec else what
                raise ConfigError(f"--plant-set {sec}.{key}: {name} is {NOT_PLANT_ONLY[what]}; give it with --set")
    return list(overrides)


def check_override(text: str, flag: str = "--set") -> None:
    """That a FIELD=VALUE names a known field with a value of its type, whatever config it will meet
    (a node that takes its config from the plant checks this before it waits for one)."""
    (sec, key), value = parse_override(text, flag)
    cls = _SECTIONS.get(sec)
    if cls is None:
        raise ConfigError(f"{flag} {text}: unknown config section {sec!r}; sections: {', '.join(_SECTIONS)}")
    if key not in {f.name for f in dataclasses.fields(cls)}:
        raise ConfigError(f"{flag} {text}: unknown field {key!r} in [{sec}]")
    value = _coerce(cls, key, value, sec)
    ok, what = _RULES.get(sec, {}).get(key, (None, None))
    if ok is not None and value is not None and not ok(value):
        raise ConfigError(f"{flag} {text}: {sec}.{key} must be {what}")


def load(spec: str, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load a preset name or TOML path, apply ``--set`` overrides, validate."""
    data, name = _load_raw(spec)
    return from_dict(_overridden(data, overrides), name=name)


def with_overrides(cfg: Config, overrides: list[str] | tuple[str, ...]) -> Config:
    """cfg with ``--set`` overrides applied, coerced and validated as by load."""
    return from_dict(_overridden(cfg.to_dict(), overrides), name=cfg.name)


# An override of the field on the left stands in for the explicit lists on the
# right, which would otherwise win over it (NetworkConfig) and make it a no-op:
# new module sizes make the preset's module and inhibitory indices meaningless.
_REPLACES = {
    ("network", "module_sizes"): ("ctrl", "v1", "v2", "inhibitory"),
    ("network", "inhibitory_fraction"): ("inhibitory",),
}


def _overridden(data: dict[str, Any], overrides) -> dict[str, Any]:
    given = set()
    for text in overrides:
        (sec, key), value = parse_override(text)
        data.setdefault(sec, {})[key] = value
        given.add((sec, key))
    for (sec, key), lists in _REPLACES.items():
        if (sec, key) in given:
            for other in lists:
                if (sec, other) not in given:
                    data[sec].pop(other, None)
    return data


# What a private plant withholds from its RunInfo, and so from the bus and its
# recordings: every field that would tell its network or its neurons.  The
# task's definition (module indices, v_peak, dt, the schedule, the input
# bounds) stays public: a controller cannot work without it.
PRIVATE_FIELDS = {
    "network": ("inhibitory", "inhibitory_fraction", "p_in", "p_out", "in_degree", "out_fraction", "i_ex", "i_in"),
    "neuron": ("type", "a", "b", "c", "d", "jitter"),
    "synapse": ("model", "sigma", "v_half", "tau"),
    "noise": ("current_std", "v_std", "seed_offset"),
}


def public_json(cfg: Config) -> str:
    """The config as a private plant publishes it: PRIVATE_FIELDS left out.

    Read back (from_json) the left-out fields take their defaults, which say
    nothing about the plant; `plant.private` tells a reader so.
    """
    d = cfg.to_dict()
    d["name"] = "private"  # a preset's name would tell what the preset fixes (e.g. its inhibitory neurons)
    for sec, keys in PRIVATE_FIELDS.items():
        for key in keys:
            d.get(sec, {}).pop(key, None)
    return json.dumps(d, sort_keys=True)


def from_json(text: str) -> Config:
    return from_dict(json.loads(text))
