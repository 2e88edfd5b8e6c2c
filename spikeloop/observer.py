"""Reconstruct the recovery variable u from observed membrane potentials.

The controller observes only v (the paper's assumption).  u's update needs
nothing but v (izhikevich.step_u), and every run starts from the known state
v = c, u = 0 before initialisation, so replaying the u half of the map over
the observed v history recovers u exactly when no step is missed.

Under measurement noise (v_std > 0) the replay is an estimate, not exact: it
filters the noise of v (u follows b v through a low-pass of gain a, so the
noise of the estimate is about a b v_std / sqrt(2 a), 0.02 for the paper's
neurons at v_std = 0.5), and what it cannot filter is a fire decided wrongly
from a noisy v near v_peak (an error of d that decays with (1 - a)^k).  So a
noisy observer decides a fire of step k from both v[k] and v[k+1]: a fire
resets v by v_peak - c, while a neuron just below v_peak jumps upwards.
"""

from __future__ import annotations

import numpy as np

from . import izhikevich as izh


class UObserver:
    def __init__(self, n: int, p: izh.IzhikevichParams, v_std: float = 0.0):
        """v_std: the standard deviation of the measurement noise on v (0: exact observations)."""
        self.p = p
        self.n = n
        self.v_std = float(v_std)
        self.reset()

    def reset(self) -> None:
        self.u = np.zeros(self.n)
        self.v_prev: np.ndarray | None = None
        self.step: int | None = None

    def observe(self, step: int, v: np.ndarray) -> np.ndarray:
        """Feed v[step]; returns the estimate of u[step].

        A gap in the steps is bridged by holding the last observed v, which is
        an approximation; consecutive observations are exact.
        """
        v = np.asarray(v, dtype=np.float64)
        if self.step is None:
            if step != 0:
                # joined late: assume the resting relation u = b v
                self.u = self.p.b * v
        elif self.v_std and step == self.step + 1:
            self.u = self._noisy_step(self.v_prev, v)
        else:
            for _ in range(max(0, step - self.step)):
                self.u = izh.step_u(self.v_prev, self.u, self.p)
        self.v_prev, self.step = v.copy(), step
        return self.u.copy()

    def _noisy_step(self, v_prev: np.ndarray, v: np.ndarray) -> np.ndarray:
        """u[k+1] from a noisy v[k] and v[k+1]: v[k] fired if it was near v_peak and v then dropped by
        more than half the reset (v_peak - c), or if it was clearly above v_peak."""
        p, margin = self.p, 4.0 * self.v_std
        dropped = v - v_prev < -0.5 * (p.v_peak - p.c)
        fired = (v_prev >= p.v_peak + margin) | ((v_prev >= p.v_peak - margin) & dropped)
        return np.where(fired, self.u + p.d, self.u + (p.a * (p.b * v_prev - self.u)) * p.dt)
