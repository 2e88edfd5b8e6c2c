"""Controllers: the protocol every policy follows, the baselines, and the registry.

A controller sees, at control step k (time k*dt after initialisation), the
observed potentials v[k] and the observer's estimate of u[k], and returns one
current per V_ctrl neuron.  It must be deterministic for a given config, network
and seed, so a closed loop over Zenoh reproduces the in-process run exactly.
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from .config import Config
from .network import Network


class Controller(Protocol):
    name: str

    def reset(self) -> None: ...

    def act(self, k: int, v: np.ndarray, u: np.ndarray) -> np.ndarray: ...


class NoControl:
    name = "none"

    def __init__(self, cfg: Config, net: Network, seed: int):
        self.nc = net.ctrl.size

    def reset(self) -> None:
        pass

    def act(self, k: int, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.zeros(self.nc)


class ConstantControl(NoControl):
    """Constant stimulation of every V_ctrl neuron (controller.constant)."""

    name = "constant"

    def __init__(self, cfg: Config, net: Network, seed: int):
        super().__init__(cfg, net, seed)
        c = cfg.controller
        self.value = float(np.clip(c.constant, c.u_min, c.u_max))

    def act(self, k, v, u):
        return np.full(self.nc, self.value)


class RandomControl(NoControl):
    """Uniform random currents within the input bounds, seeded."""

    name = "random"

    def __init__(self, cfg: Config, net: Network, seed: int):
        super().__init__(cfg, net, seed)
        self.lo, self.hi = cfg.controller.u_min, cfg.controller.u_max
        self.seed = [int(seed), cfg.controller.seed_offset]
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def act(self, k, v, u):
        return self.rng.uniform(self.lo, self.hi, size=self.nc)


Factory = Callable[[Config, Network, int], Controller]
REGISTRY: dict[str, Factory] = {
    "none": NoControl,
    "constant": ConstantControl,
    "random": RandomControl,
}


def register(name: str, factory: Factory) -> None:
    REGISTRY[name] = factory


def make(cfg: Config, net: Network, seed: int, name: str | None = None) -> Controller:
    name = name or cfg.controller.name
    if name not in REGISTRY:
        from . import anytime, mpc  # noqa: F401  (register the TDU-MPC and anytime controllers)
    if name not in REGISTRY:
        raise KeyError(f"unknown controller {name!r}; known: {', '.join(sorted(REGISTRY))}")
    return REGISTRY[name](cfg, net, seed)


def names() -> list[str]:
    from . import anytime, mpc  # noqa: F401

    return sorted(REGISTRY)
