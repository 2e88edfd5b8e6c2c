"""The discrete Izhikevich map of the paper, eqs. (discrete:1)-(discrete:2).

This is the only implementation of the neuron equations in spikeloop.  It is
written once for numpy arrays and torch tensors alike (``where`` is the only
array function it needs), so the plant's float64 numpy simulation and the
controller's differentiable torch model run the very same code.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

try:  # torch is a hard dependency of the controller, optional for the map itself
    import torch
except ImportError:  # pragma: no cover
    torch = None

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
    if torch is not None and isinstance(x, torch.Tensor):
        return torch.where(cond, x, y)
    return np.where(cond, x, y)


def fired(v, p: IzhikevichParams):
    """delta_i[k]: neuron i fires at step k iff v_i[k] >= v_peak."""
    return v >= p.v_peak


def step(v, u, current, p: IzhikevichParams):
    """One step of the map: (v[k], u[k], I[k]) -> (v[k+1], u[k+1]).

    A neuron at or above v_peak is reset by subtracting (v_peak - c), not set to
    c, exactly as the paper writes it; an overshoot far above v_peak therefore
    fires again on the next step.
    """
    spike = v >= p.v_peak
    v_euler = v + (0.04 * v * v + 5.0 * v + 140.0 - u + current) * p.dt
    u_euler = u + (p.a * (p.b * v - u)) * p.dt
    v_next = _where(spike, v - (p.v_peak - p.c), v_euler)
    u_next = _where(spike, u + p.d, u_euler)
    return v_next, u_next


def step_u(v, u, p: IzhikevichParams):
    """The u half of the map: needs only v, which is how u is reconstructed."""
    return _where(v >= p.v_peak, u + p.d, u + (p.a * (p.b * v - u)) * p.dt)


def sigmoid_drive(v, syn: SoftSynapse, out: np.ndarray | None = None):
    """S(v) of eq. (def:Svj); numpy callers may pass `out` to reuse a buffer (the plant's hot path)."""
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
