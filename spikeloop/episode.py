"""One closed-loop experiment in-process: initialisation, then control for T_e."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import controllers
from .config import Config
from .network import Network, generate
from .objective import Fires, fire_counts
from .observer import UObserver
from .plant import Plant


@dataclass
class Episode:
    cfg: Config
    net: Network
    seed: int
    v: np.ndarray  # (n_steps + 1, n): potentials from t = 0 to T_e
    i_ctrl: np.ndarray  # (n_steps, n_ctrl)
    solve_ms: np.ndarray  # (n_steps,)
    fires: Fires = field(init=False)

    def __post_init__(self):
        self.fires = fire_counts(self.v, self.cfg, self.net.v1, self.net.v2)

    @property
    def objective(self) -> int:
        return self.fires.objective

    @property
    def success(self) -> bool:
        return self.fires.success


def initialise(cfg: Config, net: Network, seed: int) -> tuple[Plant, UObserver]:
    """The plant after its random-current initialisation, and an observer that watched it."""
    plant = Plant(cfg, net)
    obs = UObserver(net.n, plant.p)
    for s, cur in enumerate(plant.init_currents(seed)):
        obs.observe(s, plant.state.v)
        plant.advance(cur)
    return plant, obs


def run(cfg: Config, seed: int, controller: str | None = None, net: Network | None = None) -> Episode:
    net = net if net is not None else generate(cfg, seed)
    ctl = controllers.make(cfg, net, seed, controller)
    ctl.reset()
    plant, obs = initialise(cfg, net, seed)
    k0 = cfg.init.steps
    vs, cur_log, times = [], [], []
    for k in range(cfg.n_steps):
        v = plant.state.v.copy()
        u_hat = obs.observe(k0 + k, v)
        t0 = time.perf_counter()
        i_ctrl = np.asarray(ctl.act(k, v, u_hat), dtype=np.float64)
        times.append((time.perf_counter() - t0) * 1e3)
        i_ctrl = np.clip(i_ctrl, cfg.controller.u_min, cfg.controller.u_max)
        plant.apply_control(i_ctrl)
        vs.append(v)
        cur_log.append(i_ctrl)
    vs.append(plant.state.v.copy())
    return Episode(cfg, net, seed, np.array(vs), np.array(cur_log), np.array(times))
