"""Gradient TDU-MPC (``tdu``): the paper's idea, made to work on this task.

As in the paper, the control inputs are the learnable parameters of the model
unrolled over the horizon and trained by backpropagation (Adam, projection
onto the input bounds, receding horizon, warm start).  What differs, and why:

- The unrolled model is the plant's exact map (``izhikevich.step``), not a
  soft stand-in: its forward values are the plant's, so every iterate's fire
  counts are exact and the best plan ever seen is kept by the task's own score
  (``DefaultMPC.score``).  Gradients pass the spike threshold through a
  surrogate (the fast-sigmoid derivative of Zenke & Ganguli's SuperSpike),
  and through the reset too with ``tdu_reset_gradient`` (off by default:
  measured worse), and the synaptic drive's through a wider sigmoid
  (``mpc.SurrogateDrive``): the true ones are zero almost everywhere.
- The cost is what Table I asks for, made differentiable: fire counts per
  module and phase (observed so far plus predicted, the surrogate giving them
  a gradient), the objective minus ``violation_weight`` times a hinge on the
  2x criterion.  The paper's potential-increment cost rewards V1 fires that
  carry over into I2 (README.md, "Control quality").
- A batch of ``tdu_plans`` plans is optimised at once, from sparse bang-bang
  random starts, and carried to the next step shifted.  With
  ``tdu_search_rounds`` the search's best plan joins the batch.

Re-planning is event triggered as in ``default``: while the plant follows the
plan's prediction, ``tdu_steady_iterations`` Adam steps a solve.
"""

from __future__ import annotations

import numpy as np
import torch

from . import izhikevich as izh
from .mpc import DefaultMPC, SurrogateDrive, shifted
from .objective import targets_v1


class SpikeSurrogate(torch.autograd.Function):
    """Forward: the fire indicator v >= v_peak.  Backward: 1 / (1 + beta |v - v_peak|)^2."""

    @staticmethod
    def forward(ctx, v, v_peak: float, beta: float):
        ctx.save_for_backward(v)
        ctx.v_peak, ctx.beta = v_peak, beta
        return (v >= v_peak).to(v.dtype)

    @staticmethod
    def backward(ctx, grad):
        (v,) = ctx.saved_tensors
        return grad / (1.0 + ctx.beta * (v - ctx.v_peak).abs()) ** 2, None, None


class TDUMPC(DefaultMPC):
    """Batched surrogate-gradient TDU on the exact model (see module docstring)."""

    name = "tdu"

    def reset(self) -> None:
        super().reset()
        self.pop: np.ndarray | None = None

    def _spike(self, v: torch.Tensor) -> torch.Tensor:
        return SpikeSurrogate.apply(v, self.model.p.v_peak, self.cfg.controller.tdu_beta)

    def _rollout(self, v0: torch.Tensor, u0: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Fire indicators of V1 and V2 summed, (B, H, 2), of plans x (B, H, n_ctrl), with surrogate gradients."""
        m, c = self.model, self.cfg.controller
        b = x.shape[0]
        vv, uu = v0.expand(b, -1), u0.expand(b, -1)
        fires = []
        ctrl = torch.as_tensor(m.ctrl, device=m.device)
        for h in range(x.shape[1]):
            drive = SurrogateDrive.apply(vv, m.syn, m.wide)
            if m.sparse:
                cur = izh.synaptic_current(m.w_sp, drive).index_add(1, ctrl, x[:, h])
            else:
                cur = izh.synaptic_current(m.w_torch, drive) + x[:, h] @ m.scatter
            vv, uu = izh.step(vv, uu, cur, m.p, surrogate=self._spike if c.tdu_reset_gradient else None)
            s = self._spike(vv)
            fires.append(torch.stack([s[:, m.v1].sum(1), s[:, m.v2].sum(1)], 1))
        return torch.stack(fires, 1)

    def _soft_score(self, k: int, fires: torch.Tensor) -> torch.Tensor:
        """The task's score of DefaultMPC.score with differentiable counts and hinges, per plan."""
        m, c = self.model, self.cfg.controller
        in_i1 = torch.as_tensor(targets_v1(k + 1 + np.arange(fires.shape[1]), m.k_switch, m.k_end))
        seen = torch.as_tensor(self.seen, dtype=fires.dtype, device=fires.device)
        f0 = seen[0] + fires[:, in_i1, 0].sum(1)
        f1 = seen[1] + fires[:, in_i1, 1].sum(1)
        f2 = seen[2] + fires[:, ~in_i1, 0].sum(1)
        f3 = seen[3] + fires[:, ~in_i1, 1].sum(1)
        w1 = self.cfg.task.i1_weight if self.cfg.task.objective == "balanced" else 1.0
        relu = torch.relu
        shortfall = relu(2 * f1 - f0) + relu(2 * f2 - f3) + relu(1 - f0) + relu(1 - f3)
        return w1 * (f0 - f1) + (f3 - f2) - c.violation_weight * shortfall

    def _starts(self, hz: int, nc: int) -> np.ndarray:
        c = self.cfg.controller
        if self.pop is not None and c.warm_start:
            return shifted(self.pop, hz)
        # Sparse bang-bang starts: a dense or uniform random plan makes both
        # modules fire everywhere, deep in the criterion's hinge, from where
        # the gradient leads only back to silence.
        b = c.tdu_plans
        p_on = self.rng.uniform(0.02, c.tdu_start_density, size=(b, 1, 1))
        starts = np.where(self.rng.random((b, hz, nc)) < p_on, self.hi, self.lo)
        starts[0] = self.lo  # every V_ctrl neuron held is always a candidate
        return starts

    def _optimise(self, k: int, v, u, starts: np.ndarray, iterations: int) -> tuple[np.ndarray, float]:
        c, m = self.cfg.controller, self.model
        x = m.tensor(starts).clone().requires_grad_(True)
        v0, u0 = m.tensor(v), m.tensor(u)
        opt = torch.optim.Adam([x], lr=c.tdu_lr)
        best, best_score = starts[0], -np.inf
        for it in range(iterations + 1):
            fires = self._rollout(v0, u0, x)
            exact = self.score(k, fires.detach().cpu().numpy())
            i = int(np.argmax(exact))
            if exact[i] > best_score:
                best, best_score = x.detach()[i].cpu().numpy().copy(), float(exact[i])
            if it == iterations:
                break
            opt.zero_grad()
            (-self._soft_score(k, fires).sum()).backward()
            opt.step()
            with torch.no_grad():
                x.clamp_(self.lo, self.hi)
        self.pop = x.detach().cpu().numpy()
        return best, best_score

    def act(self, k: int, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        c, m = self.cfg.controller, self.model
        v = np.asarray(v, dtype=np.float64)
        u = np.asarray(u, dtype=np.float64)
        self._observe(k, v)
        hz = self._horizon(k)
        nc = self.net.ctrl.size
        first = self.pop is None
        on_plan = self._on_plan(v, u)
        if first:
            iterations = c.tdu_first_iterations
        else:
            iterations = c.tdu_steady_iterations if on_plan else c.tdu_iterations
        starts = self._starts(hz, nc)
        prev = None if self.plan is None else shifted(self.plan, hz)
        if prev is not None:
            starts[0] = prev
        rounds = c.tdu_first_search_rounds if first else c.tdu_search_rounds
        if rounds > 0:
            # the combination: the search's best plan joins the batch the gradient trains
            found = self._search(k, v, u, starts[0] if prev is not None else np.full((hz, nc), self.lo), rounds)[0]
            starts = np.concatenate([starts, found[None]])
        best, _ = self._optimise(k, v, u, starts, iterations)
        # the pick is confirmed on the numpy model, against the shifted plan it replaces
        score = self.score(k, m.fires_exact(v, u, best[None]))[0]
        if prev is not None and self.score(k, m.fires_exact(v, u, prev[None]))[0] >= score:
            best = prev
        self.pop[0] = best  # the batch carried to the next step holds the plan in use
        if on_plan and best is prev:
            pred = (self.pred_v[1:], self.pred_u[1:])
        else:
            pred = m.trajectory(v, u, best)
        self.searches += 1
        self.plan = best
        self.pred_v, self.pred_u = pred
        return best[0].copy()
