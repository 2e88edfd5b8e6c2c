"""The simulated plant: a network of Izhikevich neurons stepped with numpy float64.

The synaptic current comes from the CSR matrix at every size, every row
summed sequentially in ascending presynaptic order: the order the controller's
exact model sums in, so that its prediction is the plant's bit for bit at any
horizon (a dense matvec sums otherwise, and the ulps grow through the spikes
into other spike trains within tens of steps).  The step avoids the generic
sparse API: the soft drive is formed in preallocated buffers and multiplied
with scipy's compiled CSR kernel in place, and the hard synapse is event
driven (only the out-edges of neurons inside their tau window are summed).
``Plant(sparse=False)`` is the generic reference, dense ``W @ drive``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from . import izhikevich as izh
from .config import Config
from .network import Network


# Stream tags: the jitter draw, and the process / measurement noise streams.
JITTER_TAG = 0x717E5
PROCESS_NOISE, MEASUREMENT_NOISE = 1, 2


def jittered_params(cfg: Config, n: int, seed: int) -> izh.IzhikevichParams:
    """The plant's neuron parameters: per-neuron a, b, c, d within +-neuron.jitter (relative) of
    cfg's, drawn from the network seed; with jitter 0 exactly izhikevich.params_from(cfg)."""
    p = izh.params_from(cfg)
    j = cfg.neuron.jitter
    if not j:
        return p
    rng = np.random.default_rng([int(seed), JITTER_TAG])
    f = 1.0 + j * rng.uniform(-1.0, 1.0, size=(4, n))
    return p._replace(a=p.a * f[0], b=p.b * f[1], c=p.c * f[2], d=p.d * f[3])


def process_noise_rng(cfg: Config, seed: int) -> np.random.Generator:
    """The stream a plant of network seed `seed` draws its process noise from, one (n,) draw a step."""
    return np.random.default_rng([int(seed), cfg.noise.seed_offset, PROCESS_NOISE])


@dataclass
class PlantState:
    k: int  # simulation step index, counted from the start of initialisation
    v: np.ndarray
    u: np.ndarray
    last_fire: np.ndarray  # step of each neuron's latest fire (hard synapse), -inf-like if none


class Plant:
    """Steps the network; the control input is only ever applied to V_ctrl."""

    def __init__(self, cfg: Config, net: Network, sparse: bool = True, seed: int | None = None):
        """seed: the network seed, which draws the jitter and the noise; needed only when they are on."""
        self.cfg, self.net = cfg, net
        self.p = izh.params_from(cfg)
        self.seed = seed
        noise = cfg.noise
        self._current_std, self._v_std = float(noise.current_std), float(noise.v_std)
        if seed is None and (cfg.neuron.jitter or self._current_std or self._v_std):
            raise ValueError("a plant with neuron.jitter or [noise] needs the network seed (Plant(..., seed=))")
        if cfg.neuron.jitter:
            self.p = jittered_params(cfg, net.n, seed)
        self.syn = izh.synapse_from(cfg)
        self.hard = cfg.synapse.model == "hard"
        self.tau = cfg.synapse.tau
        self.sparse = bool(sparse)
        if self.sparse:
            w = net.weights
            self.w = w if sp.issparse(w) else sp.csr_matrix(w)
            self.w.sort_indices()
            # out-edges by presynaptic neuron, each column in ascending target order
            csc = self.w.tocsc()
            csc.sort_indices()
            self._out_ptr, self._out_dst, self._out_w = csc.indptr, csc.indices, csc.data
            self._drive = np.empty(net.n)
            self._current = np.empty(net.n)
        else:
            self.w = net.weights
        self.ctrl_mask = np.zeros(net.n, dtype=bool)
        self.ctrl_mask[net.ctrl] = True
        self._ext = np.zeros(net.n)
        self.state = self.reset()

    def reset(self) -> PlantState:
        n = self.net.n
        if self._current_std:
            self._process_rng = process_noise_rng(self.cfg, self.seed)
        self.state = PlantState(0, np.full(n, self.p.c), np.zeros(n), np.full(n, -(10**9), dtype=np.int64))
        return self.state

    def internal_current(self) -> np.ndarray:
        return self._internal().copy() if self.sparse else self._internal()

    def _internal(self) -> np.ndarray:
        """The synaptic current; on the sparse path a buffer that the next call overwrites."""
        s = self.state
        if not self.sparse:
            if self.hard:
                drive = (s.k - s.last_fire < self.tau).astype(np.float64)
            else:
                drive = izh.sigmoid_drive(s.v, self.syn)
            return izh.synaptic_current(self.w, drive)
        out = self._current
        if self.hard:
            active = np.flatnonzero(s.k - s.last_fire < self.tau)
            if active.size == 0:
                out.fill(0.0)
                return out
            starts, ends = self._out_ptr[active], self._out_ptr[active + 1]
            lens = ends - starts
            # edge ids of the active columns, columns in ascending order, so that
            # bincount adds into each row in the same order as the CSR matvec
            edges = np.repeat(ends - np.cumsum(lens), lens) + np.arange(lens.sum())
            out[:] = np.bincount(self._out_dst[edges], weights=self._out_w[edges], minlength=self.net.n)
            return out
        return izh.synaptic_current(self.w, izh.sigmoid_drive(s.v, self.syn, out=self._drive), out=out)

    def advance(self, external: np.ndarray) -> None:
        """Take step k with `external` current into every neuron (length n)."""
        s = self.state
        np.putmask(s.last_fire, izh.fired(s.v, self.p), s.k)
        current = self._internal()
        current += external
        if self._current_std:
            current += self._process_rng.normal(0.0, self._current_std, current.shape)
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
        ext = self._ext
        ext[self.net.ctrl] = i_ctrl
        self.advance(ext)

    def measured_v(self) -> np.ndarray:
        """The potentials v[k] as the plant publishes them: the true v plus N(0, noise.v_std^2).

        The noise of step k is drawn from (seed, seed_offset, k) alone, so it is
        the same however often or whenever it is asked for; the state stays exact.
        Without measurement noise this is a copy of the true v.
        """
        s = self.state
        if not self._v_std:
            return s.v.copy()
        rng = np.random.default_rng([int(self.seed), self.cfg.noise.seed_offset, MEASUREMENT_NOISE, int(s.k)])
        return s.v + rng.normal(0.0, self._v_std, s.v.shape)
