"""A network model a controller plans with: edges with their own weights, neuron parameters per neuron.

The true network (spikeloop.network.Network) gives every out-edge of a neuron
the same weight, I_ex or I_in, and every neuron the config's a, b, c, d.  An
identified model (spikeloop.identify) has a weight per edge and may have
parameters per neuron.  ``ModelNetwork`` is a Network with both, so everything
that takes a Network (the controllers' exact and soft models, the u observer)
takes it unchanged; spikeloop.mpc.Model uses its ``params`` and ``synapse``
instead of the config's.

Its dict form (MODEL.json) is the RunInfo ``network_json`` (Network.to_dict)
plus ``weights`` (one per edge, in ``edges`` order), ``neuron`` (a, b, c, d:
one value or one per neuron; v_peak, dt) and ``synapse`` (sigma, v_half), so
a model and a true network compare field by field and Network.from_dict reads
a model as a plain network.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from . import izhikevich as izh
from .config import Config
from .network import DENSE_LIMIT, Network


@dataclass(frozen=True, eq=False)
class ModelNetwork(Network):
    weight: np.ndarray | None = None  # per edge, aligned with src / dst
    params: izh.IzhikevichParams | None = None  # a, b, c, d scalars or (n,) arrays
    synapse: izh.SoftSynapse | None = None

    @cached_property
    def weights(self):
        w = self.presyn_weight[self.src] if self.weight is None else np.asarray(self.weight, dtype=np.float64)
        if self.n <= DENSE_LIMIT:
            m = np.zeros((self.n, self.n))
            np.add.at(m, (self.dst, self.src), w)
            return m
        import scipy.sparse as sp

        return sp.csr_matrix((w, (self.dst, self.src)), shape=(self.n, self.n))

    def to_dict(self) -> dict[str, Any]:
        d = super().to_dict()
        w = self.presyn_weight[self.src] if self.weight is None else self.weight
        d["weights"] = [float(x) for x in w]
        if self.params is not None:
            p = self.params
            d["neuron"] = {k: _plain(getattr(p, k)) for k in ("a", "b", "c", "d")}
            d["neuron"].update(v_peak=float(p.v_peak), dt=float(p.dt))
        if self.synapse is not None:
            d["synapse"] = {"sigma": float(self.synapse.sigma), "v_half": float(self.synapse.v_half)}
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelNetwork":
        for what in ("edges", "ctrl", "v1", "v2"):  # Network.from_dict would truncate 0.5 to neuron 0
            raw = np.asarray(d.get(what, []), dtype=object).ravel()
            if any(isinstance(x, bool) or not isinstance(x, (int, np.integer)) for x in raw):
                raise ValueError(f"{what} must name neurons by integer index")
        base = Network.from_dict(d)
        n = base.n
        for what, idx in (("edges", np.concatenate([base.src, base.dst])), ("ctrl", base.ctrl), ("v1", base.v1), ("v2", base.v2)):
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise ValueError(f"{what} name neurons outside 0..{n - 1}")
        if not (np.isfinite(base.i_ex) and np.isfinite(base.i_in)):
            raise ValueError("i_ex and i_in must be finite numbers")
        fields = {f: getattr(base, f) for f in ("n", "ctrl", "v1", "v2", "inhibitory", "src", "dst", "i_ex", "i_in")}
        weight = None
        if "weights" in d:
            try:
                weight = np.asarray(d["weights"], dtype=np.float64)
            except (TypeError, ValueError):
                raise ValueError("weights must be a list of numbers, one per edge") from None
            if weight.shape != base.src.shape:
                raise ValueError(f"a model needs one weight per edge: {weight.size} weights, {base.src.size} edges")
            if not np.isfinite(weight).all():
                raise ValueError("weights must be finite numbers")
        params = None
        if "neuron" in d:
            nd = _section(d, "neuron", "a, b, c, d (one value or one per neuron), v_peak and dt")
            vals = {}
            for k in ("a", "b", "c", "d"):
                x = _values(nd, "neuron", k, per_neuron=True)
                if x.ndim and x.shape != (base.n,):
                    raise ValueError(f"neuron.{k} needs one value or one per neuron ({base.n})")
                if not np.isfinite(x).all():
                    raise ValueError(f"neuron.{k} must be finite")
                vals[k] = float(x) if x.ndim == 0 else x
            v_peak, dt = _values(nd, "neuron", "v_peak", default=30.0), _values(nd, "neuron", "dt", default=1.0)
            if not np.isfinite(v_peak):
                raise ValueError("neuron.v_peak must be finite")
            if not (np.isfinite(dt) and dt > 0):
                raise ValueError("neuron.dt must be a finite number > 0")
            params = izh.IzhikevichParams(v_peak=v_peak, dt=dt, **vals)
        syn = None
        if "synapse" in d:
            sd = _section(d, "synapse", "sigma and v_half")
            sigma, v_half = _values(sd, "synapse", "sigma"), _values(sd, "synapse", "v_half")
            if not (np.isfinite(sigma) and sigma > 0) or not np.isfinite(v_half):
                raise ValueError("synapse.sigma must be a finite number > 0 and synapse.v_half finite")
            syn = izh.SoftSynapse(sigma=sigma, v_half=v_half)
        return cls(**fields, weight=weight, params=params, synapse=syn)


def _section(d: dict[str, Any], name: str, holds: str) -> dict[str, Any]:
    if not isinstance(d[name], dict):
        raise ValueError(f"{name} must be an object of {holds} (got {type(d[name]).__name__})")
    return d[name]


def _values(section: dict[str, Any], name: str, key: str, per_neuron: bool = False, default: float | None = None):
    """section[key] as a float, or with ``per_neuron`` a float64 array (one value, or one per neuron);
    ValueError naming name.key."""
    if key not in section:
        if default is None:
            raise ValueError(f"{name}.{key} is missing")
        return default
    try:
        x = np.asarray(section[key], dtype=np.float64)
    except (TypeError, ValueError):
        x = None
    if x is None or x.ndim > int(per_neuron):
        raise ValueError(f"{name}.{key} must be {'a number or a list of numbers' if per_neuron else 'a number'} "
                         f"(got {section[key]!r:.40})")
    return x if per_neuron else float(x)


def _plain(x):
    x = np.asarray(x, dtype=np.float64)
    return float(x) if x.ndim == 0 else [float(v) for v in x]


def from_network(net: Network, cfg: Config | None = None, params: izh.IzhikevichParams | None = None) -> ModelNetwork:
    """A true network as a model: its I_ex / I_in per edge, and cfg's (or the given) neuron parameters."""
    if params is None and cfg is not None:
        params = izh.params_from(cfg)
    syn = izh.synapse_from(cfg) if cfg is not None else None
    fields = {f: getattr(net, f) for f in ("n", "ctrl", "v1", "v2", "inhibitory", "src", "dst", "i_ex", "i_in")}
    return ModelNetwork(**fields, weight=net.presyn_weight[net.src].astype(np.float64), params=params, synapse=syn)


def load(path: str | Path) -> ModelNetwork:
    """Read MODEL.json (the model is the controller's configuration, read as a config is); ValueError says what is wrong."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read it: {getattr(exc, 'strerror', None) or exc}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON: {exc}") from None
    if not isinstance(d, dict):
        raise ValueError("not a network model: the file holds no JSON object")
    try:
        return ModelNetwork.from_dict(d)
    except KeyError as exc:
        raise ValueError(f"not a network model: no field {exc.args[0]!r}") from None
    except (TypeError, IndexError, ValueError) as exc:
        raise ValueError(f"not a network model: {exc}") from None


def save(model: ModelNetwork, path: str | Path, extra: dict[str, Any] | None = None) -> None:
    """Write MODEL.json; `extra` (fit quality, ...) is stored beside the model's fields."""
    d = model.to_dict()
    if extra:
        d.update(extra)
    Path(path).write_text(json.dumps(d, indent=1, sort_keys=True) + "\n")


def mismatch(model: Network, plant: Network) -> str | None:
    """Why a controller must refuse `model` for `plant` (neuron count, control set), or None."""
    if model.n != plant.n:
        return f"the model has {model.n} neurons, the plant {plant.n}"
    if not np.array_equal(np.sort(model.ctrl), np.sort(plant.ctrl)):
        return f"the model's control set {model.ctrl.tolist()} is not the plant's {plant.ctrl.tolist()}"
    return None
