"""Controllers: the protocol every policy follows, the baselines, and the registry.

The registry maps a name to a factory, or to the factory's place written as
``"module:attr"``, which is imported only when a controller of that name is
made.  The TDU-MPC and anytime controllers are registered that way, so this
module imports neither ``mpc`` nor ``anytime`` and neither of them imports it.

A controller sees, at control step k (time k*dt after initialisation), the
observed potentials v[k] and the observer's estimate of u[k], and returns one
current per V_ctrl neuron.  It must be deterministic for a given config, network
and seed, so a closed loop over Zenoh reproduces the in-process run exactly.
"""

from __future__ import annotations

import importlib
from typing import Callable, Protocol

import numpy as np

from .config import Config, unheld_bounds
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
    """Uniform random currents within [max(u_min, 0), u_max], seeded."""

    name = "random"

    def __init__(self, cfg: Config, net: Network, seed: int):
        super().__init__(cfg, net, seed)
        # excitatory only, as the exploration recordings behind identify's measured numbers
        self.lo, self.hi = unheld_bounds(cfg)
        self.seed = [int(seed), cfg.controller.seed_offset]
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def act(self, k, v, u):
        return self.rng.uniform(self.lo, self.hi, size=self.nc)


Factory = Callable[[Config, Network, int], Controller]
# name -> factory, or "module:attr" of a factory, imported when first made
REGISTRY: dict[str, Factory | str] = {
    "none": NoControl,
    "constant": ConstantControl,
    "random": RandomControl,
    "paper": "spikeloop.mpc:PaperTDUMPC",
    "default": "spikeloop.mpc:DefaultMPC",
    # the exact-model search under its own name; "default" is it while it measures best
    "search": "spikeloop.mpc:DefaultMPC",
    "tdu": "spikeloop.tdu:TDUMPC",
    "anytime": "spikeloop.anytime:AnytimeController",
}


def register(name: str, factory: Factory | str) -> None:
    """Add (or replace) a controller: a factory, or its place as "module:attr"."""
    if isinstance(factory, str) and ":" not in factory:
        raise ValueError(f"a controller given by its place must read 'module:attr', not {factory!r}")
    REGISTRY[name] = factory


def factory(name: str) -> Factory:
    """The factory registered as `name`, imported now if it was registered by its place."""
    if name not in REGISTRY:
        raise KeyError(f"unknown controller {name!r}; known: {', '.join(names())}")
    f = REGISTRY[name]
    if isinstance(f, str):
        module, _, attr = f.partition(":")
        f = getattr(importlib.import_module(module), attr)
    return f


def make(cfg: Config, net: Network, seed: int, name: str | None = None) -> Controller:
    return factory(name or cfg.controller.name)(cfg, net, seed)


def names() -> list[str]:
    return sorted(REGISTRY)
