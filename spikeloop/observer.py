"""Reconstruct the recovery variable u from observed membrane potentials.

The controller observes only v (the paper's assumption).  u's update needs
nothing but v (izhikevich.step_u), and every run starts from the known state
v = c, u = 0 before initialisation, so replaying the u half of the map over
the observed v history recovers u exactly when no step is missed.
"""

from __future__ import annotations

import numpy as np

from . import izhikevich as izh


class UObserver:
    def __init__(self, n: int, p: izh.IzhikevichParams):
        self.p = p
        self.n = n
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
        else:
            for _ in range(max(0, step - self.step)):
                self.u = izh.step_u(self.v_prev, self.u, self.p)
        self.v_prev, self.step = v.copy(), step
        return self.u.copy()
