"""Costs, fire counts, the objective (eq. obj) and the success criterion."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import Config


def targets_v1(k, switch_step: int, n_steps: int | None = None):
    """True where module V1 is the target at step k.

    V1 is targeted on [0, T_s), V2 on [T_s, 2 T_s), and so on with period
    2 T_s.  The interval closing a run is closed (Table I's 10 <= t <= 20): the
    last potential v[n_steps] belongs to the phase of step n_steps - 1.
    """
    k = np.asarray(k)
    if n_steps is not None:
        k = np.minimum(k, n_steps - 1)
    return (k // switch_step) % 2 == 0


@dataclass(frozen=True)
class Fires:
    v1_i1: int
    v2_i1: int
    v1_i2: int
    v2_i2: int

    @property
    def objective(self) -> int:
        return (self.v1_i1 - self.v2_i1) + (self.v2_i2 - self.v1_i2)

    @property
    def margins(self) -> tuple[int, int]:
        """Each phase's share of the objective: V1 - V2 in I1, V2 - V1 in I2."""
        return self.v1_i1 - self.v2_i1, self.v2_i2 - self.v1_i2

    @property
    def success(self) -> bool:
        """Table I's criterion: the targeted module fires, at least twice as often as the other."""
        return bool(phase_met(self.v1_i1, self.v2_i1) and phase_met(self.v2_i2, self.v1_i2))

    def as_dict(self) -> dict[str, int]:
        return {"v1_i1": self.v1_i1, "v2_i1": self.v2_i1, "v1_i2": self.v1_i2, "v2_i2": self.v2_i2}


def fire_counts(v_traj: np.ndarray, cfg: Config, v1, v2) -> Fires:
    """Fires of V1, V2 in the V1-targeted steps (I1) and the V2-targeted steps (I2).

    `v_traj` holds v[0..n_steps], shape (n_steps + 1, n).  For the paper's run
    (T_e = 2 T_s) I1 = [0, T_s) and I2 = [T_s, T_e]; longer runs pool the
    repeated phases of the schedule.
    """
    ke = cfg.n_steps
    f = np.asarray(v_traj)[: ke + 1] >= cfg.neuron.v_peak
    t1 = targets_v1(np.arange(f.shape[0]), cfg.switch_step, ke)
    i1, i2 = f[t1], f[~t1]
    return Fires(
        int(i1[:, v1].sum()), int(i1[:, v2].sum()), int(i2[:, v1].sum()), int(i2[:, v2].sum())
    )


def phase_met(target, other):
    """One phase of Table I's criterion: the targeted module fires, at least twice as often as the other."""
    return (target > 0) & (target >= 2 * other)


def meets_criterion(counts: np.ndarray) -> np.ndarray:
    """Table I's criterion on whole-run fire counts (B, 4), columns as Fires: a bool per row."""
    f = np.asarray(counts)
    return phase_met(f[:, 0], f[:, 1]) & phase_met(f[:, 3], f[:, 2])


def plan_score(counts: np.ndarray, cfg: Config, violation_weight: float) -> np.ndarray:
    """What a plan-scoring controller maximises, from whole-run fire counts (B, 4).

    Columns as Fires: V1 and V2 in I1, V1 and V2 in I2.  The task's objective
    (``task.objective``) minus `violation_weight` times the shortfall from
    Table I's criterion (how far each phase is from "the target fires, at
    least twice as often as the other").
    """
    f = np.asarray(counts, dtype=np.float64)
    m1, m2 = f[:, 0] - f[:, 1], f[:, 3] - f[:, 2]
    w1 = cfg.task.i1_weight if cfg.task.objective == "balanced" else 1.0
    shortfall = (
        np.maximum(0.0, 2 * f[:, 1] - f[:, 0])
        + np.maximum(0.0, 2 * f[:, 2] - f[:, 3])
        + (f[:, 0] == 0)
        + (f[:, 3] == 0)
    )
    return w1 * m1 + m2 - violation_weight * shortfall


def stage_cost(v, v_next, target_v1, v1, v2, v_peak: float, c: float):
    """One term of eq. (cost_first) (target_v1 True) or (cost_last) (False).

    Works on numpy arrays and torch tensors with a leading batch axis; the fire
    indicator delta is a constant (no gradient), as in the paper.
    """
    dv = v_next - v
    amp = v_peak - c
    if hasattr(v, "detach") and isinstance(amp, np.ndarray):  # per-neuron c (a model's) against torch v
        amp = v.new_tensor(amp)
    fired = (v >= v_peak).to(v.dtype) if hasattr(v, "detach") else (v >= v_peak).astype(v.dtype)
    drive = ((1 - fired) * (amp - dv))
    quiet = abs(dv)
    if target_v1:
        return drive[..., v1].sum(-1) + quiet[..., v2].sum(-1)
    return quiet[..., v1].sum(-1) + drive[..., v2].sum(-1)


class FireCounter:
    """fire_counts, one potential at a time: constant memory for runs of any length."""

    def __init__(self, cfg: Config, v1, v2):
        self.vp, self.ks, self.ke = cfg.neuron.v_peak, cfg.switch_step, cfg.n_steps
        self.v1, self.v2 = np.asarray(v1), np.asarray(v2)
        self.counts = np.zeros(4, dtype=np.int64)  # v1_i1, v2_i1, v1_i2, v2_i2

    def add(self, k: int, v: np.ndarray) -> None:
        """v[k], for k = 0 .. n_steps in order; later potentials are ignored as fire_counts ignores them."""
        if k > self.ke:
            return
        f = np.asarray(v) >= self.vp
        off = 0 if targets_v1(k, self.ks, self.ke) else 2
        self.counts[off] += int(f[self.v1].sum())
        self.counts[off + 1] += int(f[self.v2].sum())

    @property
    def fires(self) -> Fires:
        return Fires(*(int(c) for c in self.counts))



class PeriodCounter:
    """Fire counts per schedule period (2 T_s), for the period success rate of long runs.

    Period p holds v[2 p T_s .. 2 (p + 1) T_s - 1]; v[n_steps] closes the last
    one, as Table I's I2 is closed.  A run shorter than one period has none.
    """

    def __init__(self, cfg: Config, v1, v2):
        self.vp, self.ks, self.ke = cfg.neuron.v_peak, cfg.switch_step, cfg.n_steps
        self.per = 2 * self.ks
        self.v1, self.v2 = np.asarray(v1), np.asarray(v2)
        self.counts = np.zeros((max(1, self.ke // self.per), 4), dtype=np.int64)
        self.last_k = -1  # the latest step added: a run stopped early has only the periods it completed

    def add(self, k: int, v: np.ndarray) -> None:
        self.last_k = max(self.last_k, k)
        p = min(k, self.ke - 1) // self.per
        if k > self.ke or p >= self.counts.shape[0]:
            return  # past the end, or the tail of a run that is not a whole number of periods
        f = np.asarray(v) >= self.vp
        off = 0 if targets_v1(k, self.ks, self.ke) else 2
        self.counts[p, off] += int(f[self.v1].sum())
        self.counts[p, off + 1] += int(f[self.v2].sum())

    def successes(self) -> np.ndarray:
        return meets_criterion(self.counts)

    def summary(self) -> dict:
        ok = self.successes() if self.ke >= self.per else np.zeros(0, bool)
        ok = ok[: (self.last_k + 1) // self.per]  # the periods the run got through
        return {"n": int(ok.size), "success": int(ok.sum()), "rate": float(ok.mean()) if ok.size else None}


def period_success(v_traj: np.ndarray, cfg: Config, v1, v2) -> dict:
    """PeriodCounter's summary over a whole trajectory v[0..n_steps]."""
    pc = PeriodCounter(cfg, v1, v2)
    for k, v in enumerate(np.asarray(v_traj)[: cfg.n_steps + 1]):
        pc.add(k, v)
    return pc.summary()


# Aizawa et al., Table I and the per-step computation times in Sec. IV.
PAPER = {
    "paper-n15": {"fires": {"v1_i1": 8, "v2_i1": 2, "v1_i2": 4, "v2_i2": 16}, "objective": 18, "solve_s": 106.0},
    "paper-n30": {"fires": {"v1_i1": 12, "v2_i1": 6, "v1_i2": 2, "v2_i2": 23}, "objective": 27, "solve_s": 353.0},
}
for _p in PAPER.values():
    _f = _p["fires"]
    _p["margins"] = {"i1": _f["v1_i1"] - _f["v2_i1"], "i2": _f["v2_i2"] - _f["v1_i2"]}


def margins_text(fires: dict, preset: str | None = None) -> str:
    """The per-phase margins of a run's fire counts, beside the paper's for its preset."""
    m1, m2 = fires["v1_i1"] - fires["v2_i1"], fires["v2_i2"] - fires["v1_i2"]
    text = f"margins: I1 (V1 - V2) {m1:g}, I2 (V2 - V1) {m2:g}"
    ref = PAPER.get(preset or "")
    if ref:
        text += f"  (the paper's: {ref['margins']['i1']}, {ref['margins']['i2']})"
    return text
