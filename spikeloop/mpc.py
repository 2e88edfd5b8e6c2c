"""TDU-MPC controllers for the firing-pattern switching task.

Two controllers share one predictive model, which is the plant's own map
(``izhikevich.step`` with the sigmoid synapse ``izhikevich.sigmoid_drive``) on
the known network:

``paper``
    Temporal deep unfolding MPC as Aizawa et al. describe it: at step l the
    inputs I_ctrl[l .. l+T-1] of V_ctrl are learned by Adam through the soft
    model unrolled T steps from the observed v and the reconstructed u, with
    incremental learning (horizons 1, 2, .., T, keeping what was learned),
    projection onto [max(u_min, 0), u_max] after each update, and a warm start from the
    previous solution shifted by one step.

``default``
    Keeps the paper's soft model and gradient refinement but puts an
    exact-model search in front of it.  Candidate input plans (a cross-entropy
    search, warm-started from the previous plan) are simulated by the exact
    model in one batched rollout and scored by what the task actually asks for:
    the fire counts of the episode, observed so far plus predicted, pooled by
    phase as ``objective.fire_counts`` pools them.  Re-planning is event
    triggered: the model is exact, so while the plant stays on the predicted
    path of the current plan the shifted plan is executed as it is, and a
    deviation (model mismatch) triggers a new search.  Where the first
    solve's plan is predicted to fail, it evolves sparse plans, then searches
    on, restarts, and last searches I1 alone (``evolve_rounds``,
    ``rescue_rounds``, ``rescue_restarts``, ``head_rounds``), on the
    lock-step clock only.  The best
    plan is then refined by Adam on the soft cost with surrogate gradients, and
    the refined plan replaces it only if the exact model scores it higher.

Cost index convention (both controllers): the stage-cost term for the
transition k -> k+1 uses the phase of step k+1, the step whose fire it
encourages, so ``targets_v1(k + 1)`` selects eq. (cost_first) or (cost_last).
The paper sums k = l .. l+T, which needs v[l+T+1]; we sum the T transitions the
T decided inputs reach, k = l .. l+T-1, and stop at the end of the episode.
"""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import scipy.sparse as sp
import torch

from . import izhikevich as izh
from .config import Config, ConfigError, unheld_bounds
from .network import Network, is_sparse, reachable
from .objective import meets_criterion, phase_met, plan_score, stage_cost, targets_v1


def _torch_setup(cfg: Config) -> tuple[torch.dtype, torch.device]:
    torch.set_num_threads(1)
    names = {"float64": torch.float64, "float32": torch.float32}
    if cfg.controller.dtype not in names:
        raise ConfigError(f"controller.dtype must be one of {sorted(names)}")
    dev = cfg.controller.device
    if dev.startswith("cuda") and not torch.cuda.is_available():
        warnings.warn("controller.device=cuda but CUDA is not available; using cpu", RuntimeWarning, stacklevel=3)
        dev = "cpu"
    elif not (dev == "cpu" or dev.startswith("cuda")):  # a config from_dict'ed past validation
        raise ConfigError("controller.device must be cpu, cuda or cuda:N")
    return names[cfg.controller.dtype], torch.device(dev)


class SurrogateDrive(torch.autograd.Function):
    """Forward: the model's drive S(v).  Backward: the slope of a wider sigmoid."""

    @staticmethod
    def forward(ctx, v, syn: izh.SoftSynapse, wide: izh.SoftSynapse):
        ctx.save_for_backward(v)
        ctx.wide = wide
        return izh.sigmoid_drive(v, syn)

    @staticmethod
    def backward(ctx, grad):
        (v,) = ctx.saved_tensors
        s = izh.sigmoid_drive(v, ctx.wide)
        return grad * ctx.wide.sigma * s * (1 - s), None, None


class Model:
    """The plant's equations on a known network, for numpy or torch batches."""

    def __init__(
        self, cfg: Config, net: Network, dtype=torch.float64, device=torch.device("cpu"), sparse: bool | None = None
    ):
        self.cfg, self.net = cfg, net
        self.p, self.syn = izh.params_from(cfg), izh.synapse_from(cfg)
        c = cfg.controller
        self.wide = izh.SoftSynapse(sigma=c.surrogate_sigma, v_half=c.surrogate_v_half)
        self.dtype, self.device = dtype, device
        # a model network (spikeloop.model.ModelNetwork) brings its own neuron and synapse parameters
        if getattr(net, "params", None) is not None:
            self.p = net.params
        if getattr(net, "synapse", None) is not None:
            self.syn = net.synapse
        self.ctrl, self.v1, self.v2 = net.ctrl, net.v1, net.v2
        # The exact numpy rollout sums every synaptic current from the CSR
        # matrix in ascending presynaptic order, as the plant does, so its
        # prediction is the plant's bit for bit at any horizon.  Summed in
        # another order (a dense matmul), the ulps grow through the spikes:
        # on paper-n15 under stimulation past 1e-6 in 32-61 steps and into
        # other spike trains by 80, which made every plan older than that
        # (all of them on the real-time clock) a plan for another path.
        self.w_csr = sp.csr_matrix(net.weights)
        self.w_csr.sort_indices()
        # The torch model's layout (network.is_sparse): dense below
        # SPARSE_ABOVE, where a dense matmul is fast; the sparse tensor also
        # spares a dense copy (800 MB at N = 10,000) and the (n_ctrl, n)
        # scatter matrix (another 270 MB).
        self.sparse = is_sparse(net) if sparse is None else sparse
        if self.sparse:
            coo = self.w_csr.tocoo()
            idx = torch.as_tensor(np.vstack([coo.row, coo.col]), dtype=torch.int64)
            self.w_sp = torch.sparse_coo_tensor(
                idx, coo.data, coo.shape, dtype=dtype, device=device, check_invariants=True
            ).coalesce()
        else:
            w_np = np.asarray(net.weights, dtype=np.float64)
            # W as the transpose of a row-major W.T: a batch of drives times it is one matmul
            self.w_torch = torch.as_tensor(w_np.T.copy(), dtype=dtype, device=device).T
            # (n_ctrl, n) 0/1 matrix: a plan row times it is the external current
            scatter = np.zeros((net.ctrl.size, net.n))
            scatter[np.arange(net.ctrl.size), net.ctrl] = 1.0
            self.scatter = torch.as_tensor(scatter, dtype=dtype, device=device)
        # fired mask @ count = (V1 fires, V2 fires)
        self.count = np.zeros((net.n, 2))
        self.count[net.v1, 0] = 1.0
        self.count[net.v2, 1] = 1.0
        self.k_switch, self.k_end = cfg.switch_step, cfg.n_steps

    def tensor(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x), dtype=self.dtype, device=self.device)

    def rollout_soft(self, v, u, plan: torch.Tensor, surrogate: bool = False) -> list[torch.Tensor]:
        """Soft, differentiable torch model: v[k..k+H] for plan (B, H, n_ctrl) from state v, u (n,)."""
        b = plan.shape[0]
        vs = [v.expand(b, -1)]
        uu = u.expand(b, -1)
        for h in range(plan.shape[1]):
            vv = vs[-1]
            drive = SurrogateDrive.apply(vv, self.syn, self.wide) if surrogate else izh.sigmoid_drive(vv, self.syn)
            if self.sparse:
                cur = izh.synaptic_current(self.w_sp, drive).index_add(
                    1, torch.as_tensor(self.ctrl, device=self.device), plan[:, h]
                )
            else:
                cur = izh.synaptic_current(self.w_torch, drive) + plan[:, h] @ self.scatter
            vn, uu = izh.step(vv, uu, cur, self.p)
            vs.append(vn)
        return vs

    def horizon_cost(self, vs: list[torch.Tensor], k: int) -> torch.Tensor:
        """Sum of the paper's stage costs over the predicted transitions, per batch row."""
        total = 0.0
        for h in range(len(vs) - 1):
            tv1 = bool(targets_v1(k + h + 1, self.k_switch, self.k_end))
            total = total + stage_cost(vs[h], vs[h + 1], tv1, self.v1, self.v2, self.p.v_peak, self.p.c)
        return total

    def fires_exact(self, v: np.ndarray, u: np.ndarray, plans: np.ndarray) -> np.ndarray:
        """Exact-model fire counts of (V1, V2) at each predicted step: (B, H, 2).

        numpy float64 and the plant's own map (izh.sigmoid_drive, izh.step,
        izh.synaptic_current on the CSR weights): the plant's values bit for bit.
        """
        return self.rollout_exact(v, u, plans, keep=False)[0]

    def trajectory(self, v: np.ndarray, u: np.ndarray, plan: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted v, u at steps k+1..k+H of one plan (H, n_ctrl), the same arithmetic as fires_exact."""
        _, vs, us = self.rollout_exact(v, u, plan[None], keep=True)
        return vs[0], us[0]

    def rollout_exact(self, v, u, plans, keep: bool, noise: np.ndarray | None = None, feedback=None):
        """Exact model, numpy float64: plans (B, H, n_ctrl) from state v, u (n,).

        Returns the fires of (V1, V2) at steps k+1..k+H, (B, H, 2), and, with
        `keep`, v and u there, (B, H, n) each (else None).  `noise`, (H, n)
        where given, is added to every neuron's current at each step, as the
        plant adds its process noise.  `feedback`, where given, is a policy
        on top of the plans: feedback(h, rows, fires) returns the inputs
        (B, n_ctrl) applied at step h from the plans' rows there and the fires
        predicted so far, (B, h, 2).
        """
        b, hz, nc = plans.shape
        n = v.size
        vv = np.broadcast_to(v, (b, n))
        uu = np.broadcast_to(u, (b, n))
        out = np.empty((b, hz, 2))
        vs = np.empty((b, hz, n)) if keep else None
        us = np.empty((b, hz, n)) if keep else None
        for h in range(hz):
            cur = izh.synaptic_current(self.w_csr, izh.sigmoid_drive(vv, self.syn))
            cur[:, self.ctrl] += plans[:, h] if feedback is None else feedback(h, plans[:, h], out[:, :h])
            if noise is not None:
                cur += noise[h]
            vv, uu = izh.step(vv, uu, cur, self.p)
            np.matmul(izh.fired(vv, self.p), self.count, out=out[:, h])
            if keep:
                vs[:, h], us[:, h] = vv, uu
        return out, vs, us


def shifted(plans: np.ndarray, hz: int) -> np.ndarray:
    """A plan (H, n_ctrl), or a batch of them (B, H, n_ctrl), one step on: its last row repeated, cut to hz steps."""
    return np.concatenate([plans[..., 1:, :], plans[..., -1:, :]], -2)[..., :hz, :]


class _MPC:
    """What both controllers hold: the model on the known network and the input bounds."""

    # Set by whoever runs the controller (a node on a stop signal): while it returns True the
    # long first-solve searches give up at their next round and act() answers with what it has.
    cancelled = staticmethod(lambda: False)

    def __init__(self, cfg: Config, net: Network, seed: int):
        self.cfg, self.net = cfg, net
        dtype, dev = _torch_setup(cfg)
        self.model = Model(cfg, net, dtype, dev)
        c = cfg.controller
        self.lo, self.hi = c.u_min, c.u_max
        self.seed = [int(seed), int(c.seed_offset)]
        self.reset()

    def reset(self) -> None:
        raise NotImplementedError


class PaperTDUMPC(_MPC):
    """The paper's TDU-MPC (see module docstring)."""

    name = "paper"

    def __init__(self, cfg: Config, net: Network, seed: int):
        super().__init__(cfg, net, seed)
        # the paper's inputs read as stimulation currents, [0, u_max], as its measured budget sweep
        self.lo, self.hi = unheld_bounds(cfg)

    def reset(self) -> None:
        self.plan: torch.Tensor | None = None
        # introspection: horizons of the incremental stages of the last solve,
        # and whether it started from the shifted previous solution
        self.last_stages: list[int] = []
        self.warm_started = False

    def _initial(self, hz: int) -> torch.Tensor:
        c = self.cfg.controller
        x0 = self.lo + c.init_fraction * (self.hi - self.lo)
        if c.warm_start and self.plan is not None:
            self.warm_started = True
            prev = self.plan[1:]
            pad = prev[-1:] if prev.shape[0] else torch.full((1, self.net.ctrl.size), x0)
            x = torch.cat([prev, pad.expand(max(0, hz - prev.shape[0]), -1)])[:hz]
            return x.to(self.model.dtype)
        self.warm_started = False
        return torch.full((hz, self.net.ctrl.size), x0, dtype=self.model.dtype, device=self.model.device)

    def act(self, k: int, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        c = self.cfg.controller
        m = self.model
        hz = max(1, min(c.horizon, m.k_end - k))
        x = self._initial(hz).clone().requires_grad_(True)
        v0, u0 = m.tensor(v), m.tensor(u)
        stages = range(1, hz + 1) if c.incremental else [hz]
        self.last_stages = list(stages)
        for h in stages:
            opt = torch.optim.Adam([x], lr=c.lr, eps=c.adam_eps)
            for _ in range(c.iterations):
                opt.zero_grad()
                cost = m.horizon_cost(m.rollout_soft(v0, u0, x[None, :h]), k).sum()
                cost.backward()
                opt.step()
                with torch.no_grad():
                    x.clamp_(self.lo, self.hi)
        self.plan = x.detach()
        return self.plan[0].cpu().numpy().astype(np.float64)


PULSE_CHUNK = 2048  # plans per rollout of the structured first plans: bounded memory at any count
# The head search's score (DefaultMPC._heads): a plan that meets I1 scores HEAD_MET less
# HEAD_IGNITION per V1 fire in I2 (it is kept whatever it scores); one that does not, at most 0.
HEAD_MET = 1000.0
HEAD_IGNITION = 10.0
# The evolutionary search's ranking (DefaultMPC._evolve): success first, then I1's criterion, then
# V2 - 2 V1 in I2; short of I1, EVOLVE_STEP per V1 fire (up to 3) less EVOLVE_STEP * 2/3 per V2 fire.
EVOLVE_STEP = 30.0
# An entry's move, as a fraction of u_max - u_min (8 in [-10, 40]).
EVOLVE_MOVE = 0.16
# A plan's score under controller.noise_std, over the sampled noise paths: ROBUST_SUCCESS times
# its chance of success, ROBUST_I1 times its chance of meeting I1's criterion, and its mean
# score scaled by ROBUST_MEAN.  A weighted sum: on most plans the chances decide, but a mean
# score over 600 better outweighs one path of success in 16.  Where no plan found has any chance
# of success, the mean score alone would keep V1 quiet in I1, a certain failure (measured, with
# the weights 0.3 and 0.03 of the mean, in README.md, "The unknown plant").
ROBUST_SUCCESS = 1000.0
ROBUST_I1 = 100.0
ROBUST_MEAN = 0.1
NOISE_PATHS_STREAM = 0x6E6F6973  # the sampled noise paths' own stream: the search's draws stay as they are


def _chunked(f, plans: np.ndarray) -> np.ndarray:
    """f over plans in slices of PULSE_CHUNK, concatenated."""
    return np.concatenate([f(plans[i:i + PULSE_CHUNK]) for i in range(0, len(plans), PULSE_CHUNK)])


def whole_run_counts(seen: np.ndarray, fires: np.ndarray, in_i1: np.ndarray) -> np.ndarray:
    """Whole-run fire counts (B, 4), as Fires: `seen` (4,) so far plus predicted fires (B, H, 2),
    those of the steps where `in_i1` counted in I1 and the others in I2."""
    f = np.empty((fires.shape[0], 4))
    f[:, 0:2] = seen[0:2] + fires[:, in_i1].sum(1)
    f[:, 2:4] = seen[2:4] + fires[:, ~in_i1].sum(1)
    return f


class DefaultMPC(_MPC):
    """Exact-model search + surrogate-gradient TDU refinement (see module docstring)."""

    name = "default"

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.plan: np.ndarray | None = None
        # the current plan's predicted v, u at the steps it reaches
        self.pred_v: np.ndarray | None = None
        self.pred_u: np.ndarray | None = None
        # fires observed so far: V1 and V2 on I1, V1 and V2 on I2
        self.seen = np.zeros(4)
        self.refined = 0  # solves in which the gradient refinement won
        self.searches = 0  # solves that ran the search (the rest followed the plan)
        self.rescue_note: str | None = None  # what the first solve did where its plan was predicted to fail
        self.evolve_run = 0  # generations of the first solve's evolutionary search (controller.evolve_rounds)
        self.evolve_won = False  # its plan was taken
        # Whether the first search may go on, and restart, where its plan is
        # predicted to fail: the exact model tells, and searching on is worth
        # its time to a plant that waits for it (a real-time plant's watchdog
        # would not), on a network the structural test does not rule out.
        c = self.cfg.controller
        self.rescue = (self.cfg.clock.mode == "lockstep" and reachable(self.net) and c.noise_std == 0
                       and (c.rescue_rounds > 0 or c.rescue_restarts > 0 or c.head_rounds > 0 or c.evolve_rounds > 0))
        self.noise_rng = np.random.default_rng([*self.seed, NOISE_PATHS_STREAM])
        self.paths: np.ndarray | None = None  # controller.noise_std: the solve's noise paths (hz, 1, paths, n)
        self.noise_at: tuple[int, int] | None = None  # the (step, horizon) they were drawn for

    def counts(self, k: int, fires: np.ndarray) -> np.ndarray:
        """Whole-run fire counts (B, 4), as Fires: observed so far plus predicted fires (B, H, 2) at k+1..k+H."""
        m = self.model
        return whole_run_counts(self.seen, fires, targets_v1(k + 1 + np.arange(fires.shape[1]), m.k_switch, m.k_end))

    def score(self, k: int, fires: np.ndarray) -> np.ndarray:
        """Exact-model score of plans from their predicted fires (B, H, 2) at steps k+1..k+H."""
        return plan_score(self.counts(k, fires), self.cfg, self.cfg.controller.violation_weight)

    def _succeeds(self, k: int, v, u, plan: np.ndarray) -> bool:
        """Whether the exact model predicts that the run meets Table I's criterion under `plan`."""
        return bool(meets_criterion(self.counts(k, self.predict(k, v, u, plan[None])))[0])

    def predict(self, k: int, v, u, plans: np.ndarray) -> np.ndarray:
        """The fires of (V1, V2) that plans (B, H, n_ctrl) from v, u at step k lead to, (B, H, 2): what
        every score and success test of this controller is taken from."""
        return self.model.fires_exact(v, u, plans)

    def rate(self, k: int, v, u, plans: np.ndarray) -> np.ndarray:
        """Scores of plans (B, H, n_ctrl) from v, u at step k: the fires the exact model predicts,
        or, under controller.noise_std, the fires it predicts on sampled noise paths."""
        if self.cfg.controller.noise_std > 0:
            per = max(1, PULSE_CHUNK // self.cfg.controller.noise_paths)
            return np.concatenate([self._robust(k, v, u, plans[i:i + per]) for i in range(0, len(plans), per)])
        return self.score(k, self.predict(k, v, u, plans))

    def _robust(self, k: int, v, u, plans: np.ndarray) -> np.ndarray:
        """The weighted sum of the chance of success over the solve's noise paths, the chance of
        meeting I1's criterion and the mean score over them (ROBUST_*), per plan.

        Every plan of one solve meets the same paths, so their differences are
        the plans', not the draws'."""
        c = self.cfg.controller
        b, hz, _ = plans.shape
        m = c.noise_paths
        if self.noise_at != (k, hz):
            self.paths = self.noise_rng.normal(0.0, c.noise_std, (hz, 1, m, v.size))
            self.noise_at = (k, hz)
        noise = np.broadcast_to(self.paths, (hz, b, m, v.size)).reshape(hz, b * m, v.size)
        f = self.counts(k, self.path_fires(k, v, u, np.repeat(plans, m, axis=0), noise))
        chance = meets_criterion(f).reshape(b, m).mean(1)
        i1 = phase_met(f[:, 0], f[:, 1]).reshape(b, m).mean(1)
        mean = plan_score(f, self.cfg, c.violation_weight).reshape(b, m).mean(1)
        return ROBUST_SUCCESS * chance + ROBUST_I1 * i1 + ROBUST_MEAN * mean

    def path_fires(self, k: int, v, u, plans: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """The fires (B, H, 2) of plans from step k on their noise paths (H, B, n): what _robust scores."""
        return self.model.rollout_exact(v, u, plans, keep=False, noise=noise)[0]

    def _observe(self, k: int, v: np.ndarray) -> None:
        f = izh.fired(v, self.model.p)
        j = 0 if targets_v1(k, self.model.k_switch, self.model.k_end) else 2
        self.seen[j] += f[self.net.v1].sum()
        self.seen[j + 1] += f[self.net.v2].sum()

    def _horizon(self, k: int) -> int:
        """Steps planned at k, cut at the end of the episode."""
        c, m = self.cfg.controller, self.model
        left = m.k_end - k
        # full_horizon looks one schedule period (2 T_s) ahead, which is the
        # whole paper run; a long run (--t-end) must not plan its every step.
        return max(1, min(left, 2 * m.k_switch) if c.full_horizon else min(c.horizon, left))

    def _on_plan(self, v: np.ndarray, u: np.ndarray) -> bool:
        """Whether the plant is where the current plan said it would be."""
        tol = self.cfg.controller.event_tolerance
        if tol < 0 or self.pred_v is None or self.pred_v.shape[0] < 2:
            return False
        return bool(np.abs(v - self.pred_v[0]).max() <= tol and np.abs(u - self.pred_u[0]).max() <= tol)

    def _search(self, k: int, v, u, best: np.ndarray, rounds: int, settle: int | None = None,
                evolve: bool = False) -> tuple[np.ndarray, float]:
        """Cross-entropy search from `best`; with `settle`, it stops after that many rounds
        once its best plan is predicted to succeed, and with `evolve` (the first solve) it runs
        the evolutionary search where its plan is predicted to fail after them."""
        c = self.cfg.controller
        hz, nc = best.shape
        lo, hi = self.lo, self.hi
        best_score = float(self.rate(k, v, u, best[None])[0])
        on = np.clip(0.15 + 0.7 * (best > (lo + hi) / 2), 0.0, 1.0) if self.plan is not None else np.full((hz, nc), 0.5)
        mean, sd = lo + on * (hi - lo), np.full((hz, nc), (hi - lo) / 4)
        n_elite = max(2, int(round(c.elite_fraction * c.candidates)))
        ok = settle is not None and self._succeeds(k, v, u, best)
        self.rounds_run = 0
        for r in range(rounds):
            if (settle is not None and r >= settle and ok) or self.cancelled():
                break
            self.rounds_run += 1
            nb = c.candidates // 2
            binary = np.where(self.rng.random((nb, hz, nc)) < on, hi, lo)
            cont = np.clip(mean + sd * self.rng.standard_normal((c.candidates - nb, hz, nc)), lo, hi)
            plans = np.concatenate([best[None], binary, cont])
            s = self.rate(k, v, u, plans)
            order = np.argsort(-s, kind="stable")
            if s[order[0]] > best_score:
                best, best_score = plans[order[0]].copy(), float(s[order[0]])
                ok = settle is not None and self._succeeds(k, v, u, best)
            elite = plans[order[:n_elite]]
            on = np.clip(0.7 * (elite > (lo + hi) / 2).mean(0) + 0.3 * on, 0.05, 0.95)
            mean, sd = elite.mean(0), np.maximum(elite.std(0), (hi - lo) / 20)
            if evolve and r == settle - 1 and not ok:
                # the first solve's plan is predicted to fail after its rounds: the evolution
                # first, which wins such networks in a fraction of the long search's time; where
                # it finds nothing the search goes on as if it had not run
                state = self.rng.bit_generator.state
                plan = self._evolve(k, v, u, best)
                if plan is not None:
                    self.evolve_won = True
                    return plan, float(self.rate(k, v, u, plan[None])[0])
                self.rng.bit_generator.state = state
        return best, best_score

    def _restarts(self, k: int, v, u, best: np.ndarray, best_score: float, settle: int) -> tuple[np.ndarray, float]:
        """Where `best` is still predicted to fail, up to rescue_restarts fresh searches from the silent
        plan, each stopping once its plan is predicted to succeed (after `settle` rounds at the least);
        the first such plan replaces `best`."""
        c = self.cfg.controller
        if c.rescue_restarts == 0 or self._succeeds(k, v, u, best):
            return best, best_score
        silent = np.full_like(best, self.lo)
        for self.restarts_run in range(1, c.rescue_restarts + 1):
            if self.cancelled():
                break
            plan, score = self._search(k, v, u, silent, c.restart_rounds, min(settle, c.restart_rounds))
            if self._succeeds(k, v, u, plan):
                return plan, score
        return best, best_score

    def _pulses(self, k: int, v, u, hz: int) -> tuple[np.ndarray, float] | None:
        """The best of the structured first plans (config: pulse_keep) and its score, or None where I1 is behind."""
        c, m = self.cfg.controller, self.model
        nc = self.net.ctrl.size
        # rows whose input reaches V1/V2 (two steps on) inside I1, and from the end of I1 on
        i1_rows = m.k_switch - 1 - k
        if c.pulse_keep <= 0 or i1_rows < 1 or hz < m.k_switch - k:
            return None
        singles = [[i] for i in range(nc)]
        # pairs only where they stay a few thousand plans (the paper's V_ctrl has 5 and 10 neurons)
        pairs = [list(g) for g in itertools.combinations(range(nc), 2)] if nc <= 16 else []
        heads = self._blocks(hz, singles + pairs, range(i1_rows), (1, 2, 3))
        fires = _chunked(lambda x: m.fires_exact(v, u, x), heads)
        in_i1 = targets_v1(k + 1 + np.arange(hz), m.k_switch, m.k_end)
        i1, ign = fires[:, in_i1].sum(1), fires[:, ~in_i1, 0].sum(1)
        ok = np.where(phase_met(i1[:, 0], i1[:, 1]))[0]
        if ok.size == 0:
            return None
        plans, s, _ = self._tailed(k, v, u, heads[ok[np.argsort(ign[ok], kind="stable")[:c.pulse_keep]]])
        best = int(np.argmax(s))
        return plans[best].copy(), float(s[best])

    def _tailed(self, k: int, v, u, kept: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The plans `kept` (B, hz, n_ctrl), each alone and after it one V_ctrl neuron or all of them
        driven at u_max over a block from the end of I1 on; their scores and whether each is
        predicted to succeed."""
        hz, nc = kept.shape[1:]
        i1_rows = self.model.k_switch - 1 - k
        groups = [[i] for i in range(nc)] + [list(range(nc))]
        tails = self._blocks(hz, groups, range(max(0, i1_rows - 2), hz), (1, 2, 3, 5, 8, 13))
        plans = np.concatenate([kept, np.maximum(kept[:, None], tails[None]).reshape(-1, hz, nc)])
        counts = _chunked(lambda x: self.counts(k, self.predict(k, v, u, x)), plans)
        return plans, plan_score(counts, self.cfg, self.cfg.controller.violation_weight), meets_criterion(counts)

    def _heads(self, k: int, v, u, hz: int) -> tuple[bool, np.ndarray | None]:
        """The last resort of a first solve whose every search ended predicted to fail: a search over the
        input rows up to the end of I1 alone (the rows after them silent), for plans that meet I1's
        criterion and then leave V1 firing least in I2; the best pulse_keep of them with the tails of
        the structured first plans.  (Whether it searched, the best-scoring plan predicted to succeed
        or None.)"""
        c, m = self.cfg.controller, self.model
        nc = self.net.ctrl.size
        i1_rows = m.k_switch - 1 - k
        if c.head_rounds == 0 or c.pulse_keep == 0 or i1_rows < 1 or hz < m.k_switch - k:
            return False, None
        in_i1 = targets_v1(k + 1 + np.arange(hz), m.k_switch, m.k_end)

        def score(plans):
            f = self.predict(k, v, u, plans)
            a, b = self.seen[0] + f[:, in_i1, 0].sum(1), self.seen[1] + f[:, in_i1, 1].sum(1)
            met = phase_met(a, b)
            # I1 met first, then fewer V1 fires in I2 (each V2 fire there counts a tenth of one);
            # short of I1, the nearer V1 is to twice V2's fires the better
            return met, np.where(met, HEAD_MET - HEAD_IGNITION * f[:, ~in_i1, 0].sum(1) + f[:, ~in_i1, 1].sum(1),
                                 np.where(a > 0, HEAD_IGNITION * (a - 2 * b), -HEAD_MET / 10))

        on = np.full((hz, nc), 0.3)
        n_elite = max(2, int(round(c.elite_fraction * c.candidates)))
        found: dict[bytes, tuple[float, np.ndarray]] = {}
        for _ in range(c.head_rounds):
            if self.cancelled():
                break
            plans = np.where(self.rng.random((c.candidates, hz, nc)) < on, self.hi, self.lo)
            plans[:, i1_rows:] = self.lo
            met, s = score(plans)
            order = np.argsort(-s, kind="stable")
            for i in order[:n_elite]:
                if met[i]:
                    found[plans[i].tobytes()] = (float(s[i]), plans[i].copy())
            on = np.clip(0.7 * (plans[order[:n_elite]] > (self.lo + self.hi) / 2).mean(0) + 0.3 * on, 0.02, 0.98)
        if not found:
            return True, None
        kept = np.array([p for _, p in sorted(found.values(), key=lambda x: -x[0])[:c.pulse_keep]])
        plans, s, ok = self._tailed(k, v, u, kept)
        order = np.argsort(-s, kind="stable")
        order = order[ok[order]]
        return True, (plans[order[0]].copy() if order.size else None)

    def _rescue(self, k: int, v, u, best: np.ndarray, best_score: float, settle: int, hz: int):
        """Where the long search's plan is predicted to fail: the restarts, then the head search.
        (plan, score, whether the head search ran.)  Where neither succeeds, the episode goes on as if
        they had not been tried: later solves draw what they would have drawn."""
        if self._succeeds(k, v, u, best):
            return best, best_score, False
        state = self.rng.bit_generator.state
        best, best_score = self._restarts(k, v, u, best, best_score, settle)
        if self._succeeds(k, v, u, best):
            return best, best_score, False
        headed, plan = self._heads(k, v, u, hz)
        if plan is None:
            self.rng.bit_generator.state = state
            return best, best_score, headed
        return plan, float(self.rate(k, v, u, plan[None])[0]), headed

    def _evolve(self, k: int, v, u, best: np.ndarray) -> np.ndarray | None:
        """The first solve's evolutionary search over sparse plans (config: evolve_rounds), from
        `best` and random plans with a few inputs above u_min; the first plan predicted to succeed,
        or None."""
        c = self.cfg.controller
        if c.evolve_rounds == 0:
            return None
        hz, nc = best.shape
        lo, hi, rng = self.lo, self.hi, self.rng
        b = max(2, c.candidates)
        n_keep = min(b, max(2, int(round(c.elite_fraction * b))))
        # a weight above any value of the inner terms, so that the ranking stays lexicographic
        # however many fires a run can hold
        span = 2 * (3 * EVOLVE_STEP + EVOLVE_STEP * (self.net.v1.size + self.net.v2.size) * (hz + 1 + self.seen.sum())) + 1

        def score(plans):
            f = self.counts(k, _chunked(lambda x: self.predict(k, v, u, x), plans))
            ok, i1 = meets_criterion(f), phase_met(f[:, 0], f[:, 1])
            s = span * (2 * ok + i1) + np.where(
                i1, f[:, 3] - 2 * f[:, 2], EVOLVE_STEP * np.minimum(f[:, 0], 3) - EVOLVE_STEP * 2 / 3 * f[:, 1])
            # ties broken at random: equal scores are common and the population must not collapse on one
            return ok, s + 1e-3 * rng.random(len(s))

        pop = np.full((b, hz, nc), lo)
        pop[0] = best
        for i in range(1, b):
            n = int(rng.integers(1, 12))
            hh, jj = rng.integers(hz, size=n), rng.integers(nc, size=n)
            pop[i, hh, jj] = np.where(rng.random(n) < 0.5, rng.uniform(lo, hi, n), hi)
        ok, s = score(pop)
        rows = np.arange(hz)
        for gen in range(1, c.evolve_rounds + 1):
            if ok.any() or self.cancelled():
                break
            kids = pop[np.argsort(-s)[:n_keep]][rng.integers(n_keep, size=b)]
            times = rng.integers(1, 4, size=b)
            for r in range(3):
                idx = np.flatnonzero(times > r)
                hh, jj, op = rng.integers(hz, size=idx.size), rng.integers(nc, size=idx.size), rng.random(idx.size)
                cur = kids[idx, hh, jj]
                step = np.clip(cur + rng.normal(0, EVOLVE_MOVE * (hi - lo), idx.size), lo, hi)
                sh = op >= 0.85  # one V_ctrl neuron's row rotated by a step, below
                kids[idx, hh, jj] = np.where(op < 0.35, hi, np.where(op < 0.6, lo, np.where(sh, cur, step)))
                if sh.any():
                    i, j = idx[sh], jj[sh]
                    src = (rows[None] - rng.choice([-1, 1], size=i.size)[:, None]) % hz
                    kids[i[:, None], rows[None], j[:, None]] = kids[i[:, None], src, j[:, None]]
            kok, ks = score(kids)
            allp, alls, allok = np.concatenate([pop, kids]), np.concatenate([s, ks]), np.concatenate([ok, kok])
            order = np.argsort(-alls)[:b]
            pop, s, ok = allp[order], alls[order], allok[order]
            self.evolve_run = gen
        return pop[int(np.flatnonzero(ok)[0])].copy() if ok.any() else None

    def _blocks(self, hz: int, groups, starts, durations) -> np.ndarray:
        """Plans (B, hz, n_ctrl) at u_min but for one group of V_ctrl neurons at u_max over one block of steps."""
        plans = []
        for g in groups:
            for a in starts:
                for d in durations:
                    p = np.full((hz, self.net.ctrl.size), self.lo)
                    p[a:a + d, g] = self.hi
                    plans.append(p)
        return np.array(plans)

    def _refine(self, k: int, v, u, plan: np.ndarray) -> np.ndarray:
        """Adam on the soft horizon cost with surrogate gradients, from the searched plan."""
        c = self.cfg.controller
        m = self.model
        x = m.tensor(plan).clone().requires_grad_(True)
        v0, u0 = m.tensor(v), m.tensor(u)
        opt = torch.optim.Adam([x], lr=c.lr, eps=c.refine_adam_eps)
        for _ in range(c.refine_iterations):
            opt.zero_grad()
            m.horizon_cost(m.rollout_soft(v0, u0, x[None], surrogate=True), k).sum().backward()
            opt.step()
            with torch.no_grad():
                x.clamp_(self.lo, self.hi)
        return x.detach().cpu().numpy().astype(np.float64)

    def act(self, k: int, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        c = self.cfg.controller
        m = self.model
        v = np.asarray(v, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        self._observe(k, v)
        hz = self._horizon(k)
        nc = self.net.ctrl.size
        if self.plan is not None and c.warm_start:
            start = shifted(self.plan, hz)
        else:
            start = np.full((hz, nc), self.lo)
        if self._on_plan(v, u):
            # The model is exact: on the plan's predicted path the shifted plan
            # keeps its predicted fires, hence its score; searching again can
            # only find what the earlier, larger search missed.
            rounds = c.steady_rounds
            pred = (self.pred_v[1:], self.pred_u[1:])
        else:
            rounds = c.first_search_rounds if self.plan is None and c.first_search_rounds > 0 else c.search_rounds
            pred = None
        best, settle = start, None
        if self.plan is None:
            pulse = self._pulses(k, v, u, hz)
            # rate(), not the pulse's own score: under controller.noise_std the two are on other scales
            if pulse is not None and self.rate(k, v, u, pulse[0][None])[0] > self.rate(k, v, u, start[None])[0]:
                best = start = pulse[0]
            if rounds > 0 and self.rescue:
                rounds, settle = rounds + c.rescue_rounds, rounds
        if rounds > 0:
            self.searches += 1
            best, best_score = self._search(k, v, u, start, rounds, settle, evolve=settle is not None)
            if settle is not None:
                went_on, self.restarts_run = self.rounds_run - settle, 0
                best, best_score, headed = self._rescue(k, v, u, best, best_score, settle, hz)
            if c.refine_iterations > 0:
                cand = self._refine(k, v, u, best)
                s = float(self.rate(k, v, u, cand[None])[0])
                if s > best_score:
                    best, best_score = cand, s
                    self.refined += 1
            if settle is not None and self.cancelled():
                self.rescue_note = "the first solve was cut short (a stop signal, or the plant went away)"
            elif settle is not None and (went_on > 0 or self.restarts_run or headed or self.evolve_run or self.evolve_won):
                outcome = "succeed" if self._succeeds(k, v, u, best) else "fail"
                n = self.restarts_run
                restarts = f"{n} restart{'s' if n > 1 else ''} (controller.rescue_restarts)" if n else "no restart"
                g = self.evolve_run
                parts = [f"evolved sparse plans for {g} generation{'s' if g != 1 else ''} (controller.evolve_rounds)"
                         + ("" if self.evolve_won else " in vain")] if (g or self.evolve_won) else []
                if went_on:
                    parts.append(f"the search went on for {went_on} more (controller.rescue_rounds), {restarts}")
                elif n:
                    parts.append(restarts)
                if headed:
                    parts.append("searched I1 alone (controller.head_rounds)")
                self.rescue_note = (f"the first plan was predicted to fail after {settle} search rounds; "
                                    f"{', then '.join(parts)}: the plan taken is predicted to {outcome}")
        if pred is None or best is not start:
            pred = m.trajectory(v, u, best)
        self.plan = best
        self.pred_v, self.pred_u = pred
        return best[0].copy()
