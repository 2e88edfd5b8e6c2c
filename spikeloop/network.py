"""Modular networks: a seeded stochastic block model over V_ctrl, V1, V2."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from .config import Config, NetworkConfig

# The torch model's layout rule: above SPARSE_ABOVE neurons its synaptic
# matrix is a sparse tensor, below it dense, where a dense matmul is fast.
# (The plant and the exact numpy rollout use the CSR matrix at every size, so
# that they sum alike.)  At N = 1,000, in-degree 10, CSR wins by far: ~8 us
# against ~150 us for a dense matvec; the exact rollout of 128 plans x 20
# steps ~170 ms against ~320 ms.
SPARSE_ABOVE = 256
# Memory, not speed: `Network.weights` is built dense only up to DENSE_LIMIT
# neurons (a dense W at N = 10,000 is 800 MB).  A dense path forced on a larger
# network (``Plant(sparse=False)``, the generic reference) multiplies the CSR
# matrix with scipy's operator instead.
DENSE_LIMIT = 2000


def is_sparse(net: "Network") -> bool:
    """Whether the torch model of `net` holds its weights as a sparse tensor (see SPARSE_ABOVE)."""
    return net.n > SPARSE_ABOVE


@dataclass(frozen=True, eq=False)
class Network:
    n: int
    ctrl: np.ndarray  # int indices of V_ctrl
    v1: np.ndarray
    v2: np.ndarray
    inhibitory: np.ndarray  # bool mask, length n
    src: np.ndarray  # edge j -> i: src[e] = j, dst[e] = i
    dst: np.ndarray
    i_ex: float
    i_in: float

    @property
    def n_edges(self) -> int:
        return int(self.src.size)

    @cached_property
    def presyn_weight(self) -> np.ndarray:
        """Current a firing neuron j sends to each out-neighbour: I_ex or I_in."""
        return np.where(self.inhibitory, self.i_in, self.i_ex)

    @cached_property
    def weights(self):
        """W[i, j] = current into i when j fires; dense below DENSE_LIMIT, else CSR."""
        w = self.presyn_weight[self.src]
        if self.n <= DENSE_LIMIT:
            m = np.zeros((self.n, self.n))
            np.add.at(m, (self.dst, self.src), w)
            return m
        import scipy.sparse as sp

        return sp.csr_matrix((w, (self.dst, self.src)), shape=(self.n, self.n))

    @cached_property
    def module_of(self) -> np.ndarray:
        """0 for V_ctrl, 1 for V1, 2 for V2."""
        m = np.zeros(self.n, dtype=np.int8)
        m[self.v1] = 1
        m[self.v2] = 2
        return m

    def to_dict(self) -> dict[str, Any]:
        return {
            "n": self.n,
            "ctrl": self.ctrl.tolist(),
            "v1": self.v1.tolist(),
            "v2": self.v2.tolist(),
            "inhibitory": np.flatnonzero(self.inhibitory).tolist(),
            "edges": np.stack([self.src, self.dst], axis=1).tolist(),
            "i_ex": self.i_ex,
            "i_in": self.i_in,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Network":
        n = int(d["n"])
        inh = np.zeros(n, dtype=bool)
        inh[np.asarray(d["inhibitory"], dtype=np.int64)] = True
        edges = np.asarray(d["edges"], dtype=np.int64).reshape(-1, 2)
        return cls(
            n=n,
            ctrl=np.asarray(d["ctrl"], dtype=np.int64),
            v1=np.asarray(d["v1"], dtype=np.int64),
            v2=np.asarray(d["v2"], dtype=np.int64),
            inhibitory=inh,
            src=edges[:, 0].copy(),
            dst=edges[:, 1].copy(),
            i_ex=float(d["i_ex"]),
            i_in=float(d["i_in"]),
        )

    def fingerprint(self) -> str:
        """Short stable hash: nodes started apart compare it to agree on the network."""
        import hashlib
        import json

        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def modules(net: NetworkConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if net.ctrl:
        return tuple(np.asarray(sorted(m), dtype=np.int64) for m in (net.ctrl, net.v1, net.v2))
    sizes = np.cumsum((0,) + tuple(net.module_sizes))
    return tuple(np.arange(sizes[i], sizes[i + 1], dtype=np.int64) for i in range(3))


def edge_probabilities(net: NetworkConfig, sizes: list[int]) -> tuple[float, float]:
    """(p_in, p_out), derived from a fixed expected in-degree when in_degree > 0."""
    if net.in_degree <= 0:
        return net.p_in, net.p_out
    n = sum(sizes)
    m = np.mean(sizes)
    p_in = min(1.0, net.in_degree * (1 - net.out_fraction) / max(m - 1, 1))
    p_out = min(1.0, net.in_degree * net.out_fraction / max(n - m, 1))
    return float(p_in), float(p_out)


def generate(cfg: Config, seed: int) -> Network:
    """Draw the network for `seed`: edges (and, if not given, inhibitory neurons)."""
    net = cfg.network
    mods = modules(net)
    n = int(sum(m.size for m in mods))
    rng = np.random.default_rng([int(seed), 0x5B3])
    p_in, p_out = edge_probabilities(net, [m.size for m in mods])
    srcs, dsts = [], []
    for a, to in enumerate(mods):
        for b, frm in enumerate(mods):
            p = p_in if a == b else p_out
            if p <= 0:
                continue
            # one Bernoulli draw per ordered pair (dst, src) in the block
            hit = rng.random((to.size, frm.size)) < p
            di, sj = np.nonzero(hit)
            keep = to[di] != frm[sj]  # no self-loops
            dsts.append(to[di][keep])
            srcs.append(frm[sj][keep])
    src = np.concatenate(srcs) if srcs else np.zeros(0, np.int64)
    dst = np.concatenate(dsts) if dsts else np.zeros(0, np.int64)
    order = np.lexsort((src, dst))
    inh = np.zeros(n, dtype=bool)
    if net.inhibitory is not None:
        inh[list(net.inhibitory)] = True
    else:
        k = int(round(net.inhibitory_fraction * n))
        inh[rng.choice(n, size=k, replace=False)] = True
    return Network(
        n=n,
        ctrl=mods[0],
        v1=mods[1],
        v2=mods[2],
        inhibitory=inh,
        src=src[order].astype(np.int64),
        dst=dst[order].astype(np.int64),
        i_ex=net.i_ex,
        i_in=net.i_in,
    )


def public(net: Network) -> Network:
    """What a private plant tells of its network: the neurons and the task's modules, no edge, no weight."""
    return Network(n=net.n, ctrl=net.ctrl, v1=net.v1, v2=net.v2, inhibitory=np.zeros(net.n, dtype=bool),
                   src=np.zeros(0, dtype=np.int64), dst=np.zeros(0, dtype=np.int64), i_ex=0.0, i_in=0.0)


def ctrl_into(net: Network, module: np.ndarray) -> np.ndarray:
    """The V_ctrl neurons with an excitatory edge into `module`, sorted."""
    exc = (net.presyn_weight[net.src] > 0) & np.isin(net.src, net.ctrl) & np.isin(net.dst, module)
    return np.unique(net.src[exc])


def reachability(net: Network) -> dict[str, str]:
    """How V_ctrl reaches each target module through excitatory edges.

    ``"direct"``: some V_ctrl neuron has an excitatory edge into the module;
    ``"indirect"``: only through neurons of other modules; ``"none"``: not at
    all.  Only V_ctrl is stimulated and the networks are silent without input,
    so a module reached only indirectly fires only after the module it is
    reached through: making it fire twice as often as that module is what no
    controller we know of achieves.
    """
    ctrl = np.zeros(net.n, dtype=bool)
    ctrl[net.ctrl] = True
    exc = net.presyn_weight[net.src] > 0
    src, dst = net.src[exc], net.dst[exc]
    seen = ctrl.copy()
    frontier = ctrl.copy()
    while frontier.any():
        nxt = np.zeros(net.n, dtype=bool)
        nxt[dst[frontier[src]]] = True
        frontier = nxt & ~seen
        seen |= nxt
    out = {}
    for name, idx in (("v1", net.v1), ("v2", net.v2)):
        out[name] = "direct" if ctrl_into(net, idx).size else "indirect" if seen[idx].any() else "none"
    return out


def reachable(net: Network) -> bool:
    """The structural test evaluate reports: both targets have an excitatory edge from V_ctrl."""
    return all(r == "direct" for r in reachability(net).values())

