"""The simulated plant: a network of Izhikevich neurons stepped with numpy float64."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import izhikevich as izh
from .config import Config
from .network import Network


def neuron_params(cfg: Config) -> izh.IzhikevichParams:
    n = cfg.neuron
    return izh.params_for(n.type, v_peak=n.v_peak, dt=n.dt, a=n.a, b=n.b, c=n.c, d=n.d)


def soft_synapse(cfg: Config) -> izh.SoftSynapse:
    return izh.SoftSynapse(sigma=cfg.synapse.sigma, v_half=cfg.synapse.v_half)


@dataclass
class PlantState:
    k: int  # simulation step index, counted from the start of initialisation
    v: np.ndarray
    u: np.ndarray
    last_fire: np.ndarray  # step of each neuron's latest fire (hard synapse), -inf-like if none


class Plant:
    """Steps the network; the control input is only ever applied to V_ctrl."""

    def __init__(self, cfg: Config, net: Network):
        self.cfg, self.net = cfg, net
        self.p = neuron_params(cfg)
        self.syn = soft_synapse(cfg)
        self.hard = cfg.synapse.model == "hard"
        self.tau = cfg.synapse.tau
        self.w = net.weights
        self.ctrl_mask = np.zeros(net.n, dtype=bool)
        self.ctrl_mask[net.ctrl] = True
        self.state = self.reset()

    def reset(self) -> PlantState:
        n = self.net.n
        self.state = PlantState(0, np.full(n, self.p.c), np.zeros(n), np.full(n, -(10**9), dtype=np.int64))
        return self.state

    def internal_current(self) -> np.ndarray:
        s = self.state
        if self.hard:
            drive = (s.k - s.last_fire < self.tau).astype(np.float64)
        else:
            drive = izh.sigmoid_drive(s.v, self.syn)
        return self.w @ drive

    def advance(self, external: np.ndarray) -> None:
        """Take step k with `external` current into every neuron (length n)."""
        s = self.state
        fired = izh.fired(s.v, self.p)
        s.last_fire = np.where(fired, s.k, s.last_fire)
        current = self.internal_current() + external
        s.v, s.u = izh.step(s.v, s.u, current, self.p)
        s.k += 1

    def init_currents(self, seed: int) -> np.ndarray:
        """The random initialisation current, shape (init.steps, n), drawn from `seed`."""
        ic = self.cfg.init
        rng = np.random.default_rng([int(seed), 0x1A17])
        if ic.distribution == "uniform":
            return rng.uniform(0.0, ic.amplitude, size=(ic.steps, self.net.n))
        return rng.normal(0.0, ic.amplitude, size=(ic.steps, self.net.n))

    def apply_control(self, i_ctrl: np.ndarray) -> None:
        """Take a control step; i_ctrl has one value per V_ctrl neuron."""
        ext = np.zeros(self.net.n)
        ext[self.net.ctrl] = i_ctrl
        self.advance(ext)
