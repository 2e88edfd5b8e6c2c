"""One closed-loop experiment in-process: initialisation, then control for T_e.

The plant may differ from what the controller plans with: ``plant_cfg`` is the
plant's config (noise, jitter, another synapse ...; by default the
controller's), ``model`` the network the controller plans with instead of the
plant's (an identified one, spikeloop.identify).  The controller and its u
observer see only what the plant publishes, the measured v.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from . import controllers
from . import izhikevich as izh
from .config import Config
from .model import mismatch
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
    # What a recording of the run holds, initialisation included: the published
    # (measured) v from step 0 of initialisation, (init.steps + n_steps + 1, n),
    # and the external current applied to every neuron, (init.steps + n_steps, n).
    v_measured: np.ndarray | None = None
    i_ext: np.ndarray | None = None
    plant_cfg: Config | None = None  # the plant's config where it is not cfg
    fires: Fires = field(init=False)

    def __post_init__(self):
        self.fires = fire_counts(self.v, self.cfg, self.net.v1, self.net.v2)

    @property
    def objective(self) -> int:
        return self.fires.objective

    @property
    def success(self) -> bool:
        return self.fires.success


def initialise(
    cfg: Config, net: Network, seed: int, observer_params=None, record: list | None = None
) -> tuple[Plant, UObserver]:
    """The plant after its random-current initialisation, and an observer that watched it.

    The observer sees the published (measured) v and uses observer_params
    (default: the plant's own neuron parameters); `record`, a list, receives
    (published v, external current) of every initialisation step.
    """
    plant = Plant(cfg, net, seed=seed)
    obs = UObserver(net.n, plant.p if observer_params is None else observer_params, v_std=cfg.noise.v_std)
    for s, cur in enumerate(plant.init_currents(seed)):
        v = plant.measured_v()
        obs.observe(s, v)
        if record is not None:
            record.append((v, cur))
        plant.advance(cur)
    return plant, obs


def controller_network(cfg: Config, plant_cfg: Config, plant_net: Network, seed: int, model: Network | None) -> Network:
    """What the controller plans with: the given model; else the plant's network where the two
    configs draw the same one, the controller's own config's network where they do not."""
    if model is not None:
        return model
    if plant_cfg.network == cfg.network:
        return plant_net
    return generate(cfg, seed)


def run(
    cfg: Config,
    seed: int,
    controller: str | None = None,
    net: Network | None = None,
    plant_cfg: Config | None = None,
    model: Network | None = None,
) -> Episode:
    """One episode.  cfg is the controller's config; plant_cfg (default cfg) the plant's, net
    (default drawn from plant_cfg) the plant's network; model (default: see controller_network)
    the network the controller plans with, a spikeloop.model.ModelNetwork bringing its own neuron
    and synapse parameters."""
    pcfg = cfg if plant_cfg is None else plant_cfg
    net = net if net is not None else generate(pcfg, seed)
    ctl_net = controller_network(cfg, pcfg, net, seed, model)
    why = mismatch(ctl_net, net)
    if why:
        raise ValueError(f"model refused: {why}")
    ctl = controllers.make(cfg, ctl_net, seed, controller)
    ctl.reset()
    params = getattr(ctl_net, "params", None)
    record: list = []
    plant, obs = initialise(pcfg, net, seed, params if params is not None else izh.params_from(cfg), record)
    k0 = pcfg.init.steps
    vs, cur_log, times = [], [], []
    for k in range(cfg.n_steps):
        v = plant.state.v.copy()
        v_pub = plant.measured_v() if pcfg.noise.v_std else v
        u_hat = obs.observe(k0 + k, v_pub)
        t0 = time.perf_counter()
        i_ctrl = np.asarray(ctl.act(k, v_pub, u_hat), dtype=np.float64)
        times.append((time.perf_counter() - t0) * 1e3)
        i_ctrl = np.clip(i_ctrl, cfg.controller.u_min, cfg.controller.u_max)
        plant.apply_control(i_ctrl)
        vs.append(v)
        cur_log.append(i_ctrl)
        ext = np.zeros(net.n)
        ext[net.ctrl] = i_ctrl
        record.append((v_pub, ext))
    vs.append(plant.state.v.copy())
    v_meas = np.array([r[0] for r in record] + [plant.measured_v()])
    i_ext = np.array([r[1] for r in record]).reshape(len(record), net.n)
    return Episode(cfg, net, seed, np.array(vs), np.array(cur_log), np.array(times), v_meas, i_ext,
                   None if plant_cfg is None else pcfg)
