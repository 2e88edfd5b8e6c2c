"""The discrete Izhikevich map of the paper, eqs. (discrete:1)-(discrete:2).

This is the only implementation of the neuron equations in spikeloop.  It is
written once for numpy arrays and torch tensors alike (``where`` is the only
array function it needs), so the plant's float64 numpy simulation and the
controller's differentiable torch model run the very same code.  The synaptic
current, W times the presynaptic drive, is formed here too
(``synaptic_current``), for dense and CSR weights, numpy and torch alike.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse import _sparsetools


def _torch():
    """torch where some module has imported it, else None.

    A tensor exists only once torch is imported, so the map never imports it
    itself: the plant and the recorder run on numpy alone and start without
    torch's second or so of import.
    """
    return sys.modules.get("torch")


if TYPE_CHECKING:  # config imports this module (lazily): no import of config at run time
    from .config import Config


class IzhikevichParams(NamedTuple):
    a: float = 0.1
    b: float = 0.2
    c: float = -65.0
    d: float = 2.0
    v_peak: float = 30.0
    dt: float = 1.0


# Izhikevich (2003), Fig. 2.
NEURON_TYPES: dict[str, tuple[float, float, float, float]] = {
    "fast_spiking": (0.1, 0.2, -65.0, 2.0),
    "regular_spiking": (0.02, 0.2, -65.0, 8.0),
    "intrinsically_bursting": (0.02, 0.2, -55.0, 4.0),
    "chattering": (0.02, 0.2, -50.0, 2.0),
    "low_threshold_spiking": (0.02, 0.25, -65.0, 2.0),
}


class SoftSynapse(NamedTuple):
    """Paper eq. (I_ij[k]): presynaptic drive S(v) = 1 / (1 + exp(-sigma (v - v_half)))."""

    sigma: float = 0.38
    v_half: float = 20.0


def _where(cond, x, y):
    torch = _torch()
    if torch is not None and isinstance(x, torch.Tensor):
        return torch.where(cond, x, y)
    return np.where(cond, x, y)


def _like(x, v):
    """A per-neuron numpy parameter as a tensor of v's dtype and device when v is a tensor."""
    torch = _torch()
    if torch is not None and isinstance(x, np.ndarray) and isinstance(v, torch.Tensor):
        return torch.as_tensor(x, dtype=v.dtype, device=v.device)
    return x


def fired(v, p: IzhikevichParams):
    """delta_i[k]: neuron i fires at step k iff v_i[k] >= v_peak."""
    return v >= p.v_peak


def step(v, u, current, p: IzhikevichParams, surrogate=None):
    """One step of the map: (v[k], u[k], I[k]) -> (v[k+1], u[k+1]).

    A neuron at or above v_peak is reset by subtracting (v_peak - c), not set to
    c, exactly as the paper writes it; an overshoot far above v_peak therefore
    fires again on the next step.

    a, b, c, d may be scalars or per-neuron arrays (shape (n,), heterogeneous
    neurons) that broadcast against v; numpy arrays also work with torch v.

    ``surrogate`` (torch only): a function of v whose value is the fire
    indicator and whose gradient is a surrogate of the threshold's.  The step's
    values stay exactly the map's (it enters as ``g - g.detach()``, which is
    zero), but its gradient then flows through the spike decision into the
    reset, as in surrogate-gradient training of spiking networks.
    """
    a, b, c, d = _like(p.a, v), _like(p.b, v), _like(p.c, v), _like(p.d, v)
    spike = fired(v, p)
    v_euler = v + (0.04 * v * v + 5.0 * v + 140.0 - u + current) * p.dt
    u_euler = u + (a * (b * v - u)) * p.dt
    v_reset, u_reset = v - (p.v_peak - c), u + d
    v_next = _where(spike, v_reset, v_euler)
    u_next = _where(spike, u_reset, u_euler)
    if surrogate is not None:
        g = surrogate(v)
        g = g - g.detach()
        v_next = v_next + g * (v_reset - v_euler)
        u_next = u_next + g * (u_reset - u_euler)
    return v_next, u_next


def step_u(v, u, p: IzhikevichParams):
    """The u half of the map: needs only v, which is how u is reconstructed."""
    a, b, d = _like(p.a, v), _like(p.b, v), _like(p.d, v)
    return _where(fired(v, p), u + d, u + (a * (b * v - u)) * p.dt)


def sigmoid_drive(v, syn: SoftSynapse, out: np.ndarray | None = None):
    """S(v) of eq. (def:Svj); numpy callers may pass `out` to reuse a buffer (the plant's hot path)."""
    torch = _torch()
    if torch is not None and isinstance(v, torch.Tensor):
        return torch.sigmoid(syn.sigma * (v - syn.v_half))
    if out is None:
        out = np.empty(np.shape(v), dtype=np.result_type(v, 1.0))
    d = np.subtract(v, syn.v_half, out=out)
    np.multiply(d, -syn.sigma, out=d)
    # exp overflows harmlessly to inf -> 0 drive; silence the warning
    with np.errstate(over="ignore"):
        np.exp(d, out=d)
    np.add(d, 1.0, out=d)
    np.divide(1.0, d, out=d)
    return d if d.ndim else d[()]


def synaptic_current(w, drive, out: np.ndarray | None = None):
    """I_i = sum_j W[i, j] drive_j, for one state (n_pre,) or a batch (B, n_pre).

    ``w`` is W, (n_post, n_pre): a numpy array, a scipy CSR matrix, or a dense
    or sparse torch tensor (then ``drive`` is a tensor too).  A batch is
    multiplied as ``drive @ W.T``; pass the transpose of a row-major W.T (as the
    controller's model does) and that product is one BLAS call on it.

    With a CSR matrix every row is summed sequentially in ascending
    presynaptic order, one state or a batch alike, so the batched rollout on
    CSR weights gives the plant's float64 currents bit for bit.  Numpy callers
    with CSR weights and one state may pass ``out`` (length n_post): the
    compiled CSR kernel then writes into it (the plant's hot path).
    """
    torch = _torch()
    if torch is not None and isinstance(drive, torch.Tensor):
        if w.is_sparse:
            return torch.sparse.mm(w, drive.T).T if drive.ndim == 2 else torch.mv(w, drive)
        return drive @ w.T
    if sp.issparse(w):
        if drive.ndim == 2:
            return (w @ drive.T).T
        if out is None:
            return w @ drive
        out.fill(0.0)
        _sparsetools.csr_matvec(w.shape[0], w.shape[1], w.indptr, w.indices, w.data, drive, out)
        return out
    return w @ drive if drive.ndim == 1 else drive @ w.T


def params_for(type_name: str, v_peak: float = 30.0, dt: float = 1.0, **override) -> IzhikevichParams:
    a, b, c, d = NEURON_TYPES[type_name]
    vals = dict(a=a, b=b, c=c, d=d)
    vals.update({k: v for k, v in override.items() if v is not None})
    return IzhikevichParams(v_peak=v_peak, dt=dt, **vals)


def params_from(cfg: Config) -> IzhikevichParams:
    """The map's parameters as cfg's [neuron] section gives them."""
    n = cfg.neuron
    return params_for(n.type, v_peak=n.v_peak, dt=n.dt, a=n.a, b=n.b, c=n.c, d=n.d)


def synapse_from(cfg: Config) -> SoftSynapse:
    """The soft synapse as cfg's [synapse] section gives it."""
    return SoftSynapse(sigma=cfg.synapse.sigma, v_half=cfg.synapse.v_half)
