"""Identify a network and its neurons from recorded potentials and applied currents.

Input: the measured potentials v (steps + 1, n) and the external current
applied to every neuron (steps, n; NaN where it is not known, e.g. an
unrecorded initialisation), as a recording of ``spikeloop run PRESET
--controller random`` holds them.  What the data cannot say is taken as the
task's definition: the control set and the modules V1 / V2, v_peak, dt and the
synapse's sigma and v_half (the soft synapse of the config).  Everything else
is estimated: which edges exist, their weights, and a, b, c, d per neuron.

Method.  For a neuron i that does not fire at step k the map gives

    (v[k+1] - v[k]) / dt - F(v[k]) - I_ext[k] = -u[k] + sum_j W_ij S(v_j[k]),

F(v) = 0.04 v^2 + 5 v + 140: linear in the weights W_i given S(v).  u is not
measured, but its update is linear in u: between fires u[k+1] = (1 - a dt)
u[k] + a b dt v[k], at a fire u[k+1] = u[k] + d.  So for a given a,

    u[k] = P_k(a) u[0] + b A_k(a) + d D_k(a),

with P, A, D computed from the measured v and the fires alone, and the
regression is linear in (u[0], b, d, W_i).  a is found per neuron by a
one-dimensional search over the residual (a grid, then golden section),
everything else by (weighted) least squares.  A fire is told from the reset
it causes (v near v_peak, then a drop of more than 30 mV), which noise on v
does not fake.  c comes from the resets: v[k+1] = v[k] - (v_peak - c).

Noise: the regressors S(v_j[k]) and P, A, D depend on other neurons and on
earlier steps only, so measurement noise on v[k], v[k+1] and process noise
on the current enter the residual only (unbiased least squares).  Their
variance grows with the slope of F at v[k] (the noise of v[k] is multiplied
by 1 / dt + F'(v[k])), so a second pass weights every step by the inverse
of a variance fitted to the first pass's residuals.

Edges: a weight counts as an edge when it is significant (|W| / its standard
error > ``t_min``) and not negligible (|W| > ``w_min``); the kept edges are
then fitted again without the others.  An edge out of a neuron that never
fires in the recording has no effect on the data (S(v) ~ 1e-13 at rest) and
cannot be found: ``compare`` reports recall over all true edges and over the
identifiable ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from . import izhikevich as izh
from .model import ModelNetwork
from .network import Network

# A fire of step k: v[k] >= v_peak - FIRE_MARGIN and v[k+1] < v[k] - FIRE_DROP
# (a reset drops v by v_peak - c, about 95 mV; a neuron just below v_peak
# rises by F(v) > 250 mV instead).
FIRE_MARGIN = 10.0
FIRE_DROP = 30.0
A_GRID = np.geomspace(0.005, 1.0, 48)
REFINE_POINTS = 16
FINAL_STAGES = 8  # the last search: a to about 1e-6 relative
# The noise levels (noise_levels) are told from at least this many fitted steps.
NOISE_MIN_STEPS = 200
# Measurement noise alone reads as current noise of 0.55-0.65 times its std (paper-n15, 2 s of
# random input at v_std 0.5, 1 and 2, no process noise): a current estimate below this
# multiple of the v estimate may be measurement noise only.
V_NOISE_LEAK = 0.7
# An exploration recording whose start drives every neuron: the initialisation (random currents
# into every neuron, as the paper's) lengthened to 200 steps at twice the default amplitude.  A
# neuron that no excitatory path from V_ctrl reaches never fires under any control input, so
# edges out of it are found only from such a start.  Chosen on paper-n15 seeds 100:110 (noise +
# jitter, 2 s in all): 50 or 100 steps at amplitude 15-30 left a recall of 0.89-0.94 on some
# seeds, 200 steps at 20 0.98 at least, 400 steps 1.0.
START_STEPS, START_AMPLITUDE = 200, 20.0


def start_overrides(steps: int, amplitude: float) -> tuple[str, ...]:
    """The --set overrides of a start that drives every neuron: `steps` of uniform current up to `amplitude`."""
    return (f"init.steps={int(steps)}", f"init.amplitude={float(amplitude):g}", "init.distribution='uniform'")


STIMULATED_START = start_overrides(START_STEPS, START_AMPLITUDE)


def stimulated_start(init) -> bool:
    """Whether an initialisation (a config's `init`) drives every neuron at least as STIMULATED_START does."""
    return init.distribution == "uniform" and init.steps >= START_STEPS and init.amplitude >= START_AMPLITUDE


@dataclass
class Fit:
    """What identify returns: the model, and how well it fits."""

    model: ModelNetwork
    quality: dict[str, Any]  # one-step prediction of v on held-out steps, per-neuron fit facts
    weight_all: np.ndarray  # (n, n) the weights before edge selection, W[i, j]
    t_stat: np.ndarray  # (n, n) their significance
    fires: np.ndarray  # (n,) fires of each neuron in the fitted steps: edges out of silent ones are unidentifiable


def detect_fires(v: np.ndarray, v_peak: float = 30.0) -> np.ndarray:
    """Fires of steps 0 .. T of a measured v (T + 1, n), told by the reset that follows them."""
    v = np.asarray(v, dtype=np.float64)
    f = np.zeros(v.shape, dtype=bool)
    f[:-1] = (v[:-1] >= v_peak - FIRE_MARGIN) & (v[1:] - v[:-1] < -FIRE_DROP)
    f[-1] = v[-1] >= v_peak
    return f


def _f(v: np.ndarray) -> np.ndarray:
    return 0.04 * v * v + 5.0 * v + 140.0


def _pad(v: np.ndarray, fires: np.ndarray, a: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P, A, D of u[k] = P u0 + b A + d D for every step k = 0 .. T-1; a broadcasts against (n,)."""
    t, n = v.shape[0] - 1, v.shape[1]
    shape = np.broadcast(np.asarray(a), np.empty(n)).shape
    keep = 1.0 - np.asarray(a) * dt
    pp, aa, dd = np.ones(shape), np.zeros(shape), np.zeros(shape)
    out_p, out_a, out_d = (np.empty((t,) + shape) for _ in range(3))
    gain = np.asarray(a) * dt
    for k in range(t):
        out_p[k], out_a[k], out_d[k] = pp, aa, dd
        f = fires[k]
        pp = np.where(f, pp, keep * pp)
        aa = np.where(f, aa, keep * aa + gain * v[k])
        dd = np.where(f, dd + 1.0, keep * dd)
    return out_p, out_a, out_d


def _solve(z: np.ndarray, s: np.ndarray, y: np.ndarray, w: np.ndarray, want_cov: bool = False):
    """Weighted least squares of y on [z | s] for a batch of z: (G, r, kz), s (r, m), y and w (r,).

    Returns coefficients (G, kz + m), weighted residual sums (G,) and, with
    want_cov, the coefficients' covariance (G, kz + m, kz + m).  The normal
    equations carry a ridge of 1e-12 of their diagonal, which only matters
    for a column without information (a neuron that never fired).
    """
    g, r, kz = z.shape
    m = s.shape[1]
    zw = z * w[None, :, None]
    sw = s * w[:, None]
    mat = np.empty((g, kz + m, kz + m))
    mat[:, :kz, :kz] = np.einsum("grk,grl->gkl", zw, z)
    zs = np.einsum("grk,rm->gkm", zw, s)
    mat[:, :kz, kz:] = zs
    mat[:, kz:, :kz] = np.swapaxes(zs, 1, 2)
    mat[:, kz:, kz:] = s.T @ sw
    rhs = np.empty((g, kz + m))
    rhs[:, :kz] = np.einsum("grk,r->gk", zw, y)
    rhs[:, kz:] = sw.T @ y
    idx = np.arange(kz + m)
    mat[:, idx, idx] += 1e-12 * np.maximum(mat[:, idx, idx], 1e-300)
    coef = np.linalg.solve(mat, rhs[..., None])[..., 0]
    rss = np.maximum(float(y @ (w * y)) - np.einsum("gk,gk->g", coef, rhs), 0.0)
    if not want_cov:
        return coef, rss, None
    dof = max(1, r - kz - m)
    cov = np.linalg.inv(mat) * (rss / dof)[:, None, None]
    return coef, rss, cov


def identify(
    v: np.ndarray,
    i_ext: np.ndarray,
    ctrl,
    v1,
    v2,
    *,
    v_peak: float = 30.0,
    dt: float = 1.0,
    synapse: izh.SoftSynapse = izh.SoftSynapse(),
    params: izh.IzhikevichParams | None = None,
    t_min: float = 6.0,
    w_min: float = 0.5,
    min_fires: int = 3,
    holdout: float = 0.0,
) -> Fit:
    """Estimate a ModelNetwork from measured v (T + 1, n) and the external currents (T, n).

    params: known neuron parameters (then only the weights are estimated, the
    noiseless easy case); None estimates a, b, c, d per neuron.  holdout: the
    fraction of the last steps kept out of the fit, on which the one-step
    prediction of v is reported (quality).  ctrl, v1, v2: the task's modules.
    """
    v = np.asarray(v, dtype=np.float64)
    i_ext = np.asarray(i_ext, dtype=np.float64)
    if v.ndim != 2 or i_ext.shape != (v.shape[0] - 1, v.shape[1]):
        raise ValueError(f"need v (T + 1, n) and i_ext (T, n); got {v.shape} and {i_ext.shape}")
    t_all, n = i_ext.shape
    t_fit = t_all - int(round(holdout * t_all)) if holdout > 0 else t_all
    vf, ef = v[: t_fit + 1], i_ext[:t_fit]
    fires = detect_fires(v, v_peak)
    fires_f = fires[: t_fit + 1].copy()
    fires_f[-1] = vf[-1] >= v_peak
    known = np.isfinite(ef)
    drive = izh.sigmoid_drive(vf[:-1], synapse)  # (T, n)
    y_all = (vf[1:] - vf[:-1]) / dt - _f(vf[:-1]) - np.where(known, ef, 0.0)
    slope = (1.0 / dt + 0.08 * vf[:-1] + 5.0) ** 2  # how the noise of v[k] enters y

    # presynaptic neurons with information: fired at least min_fires times in the fit window
    informative = (drive > 0.5).sum(0) >= min_fires
    n_fires = fires_f[:-1].sum(0)
    rows_of = [np.flatnonzero(~fires_f[:-1, i] & known[:, i]) for i in range(n)]
    kz = 1 if params is not None else 3  # u0 (and b, d) in front of the weights
    known_u = [_known_u(vf[:, i], fires_f[:, i], params, i, dt) for i in range(n)] if params is not None else None

    def design(i: int, p, a_, d_, rows):
        """The u columns of neuron i for a batch of a: (G, r, kz), and the target y (r,)."""
        y = y_all[rows, i]
        if params is not None:
            # known neuron: u = P u0 + (b A + d D), the second part moved to the target
            return -p[rows][:, :, i].T[:, :, None], y + known_u[i][rows]
        z = np.stack([-p[rows][:, :, i].T, -a_[rows][:, :, i].T, -d_[rows][:, :, i].T], axis=-1)
        return z, y

    def fit(a_vals: np.ndarray, weights, cols_of, want_cov=False):
        """Fits of every neuron for a (G, n) batch of a: coefficients, residual sums, covariances."""
        p, a_, d_ = _pad(vf, fires_f, a_vals, dt)  # (T, G, n)
        out = []
        for i in range(n):
            rows = rows_of[i]
            z, y = design(i, p, a_, d_, rows)
            out.append(_solve(z, drive[rows][:, cols_of[i]], y, weights[i], want_cov))
        return out

    def search_a(weights, cols_of, stages: int = 3) -> np.ndarray:
        """a per neuron: the residual's minimum over a log grid, refined on finer grids around it
        (each stage narrows the bracket about 7-fold)."""
        lo, hi = np.full(n, np.log(A_GRID[0])), np.full(n, np.log(A_GRID[-1]))
        pts = A_GRID.size
        for _ in range(stages):
            lg = np.linspace(lo, hi, pts)  # (pts, n)
            rss = np.stack([f[1] for f in fit(np.exp(lg), weights, cols_of)], axis=1)  # (pts, n)
            best = np.argmin(rss, axis=0)
            lo = lg[np.maximum(best - 1, 0), np.arange(n)]
            hi = lg[np.minimum(best + 1, pts - 1), np.arange(n)]
            pts = REFINE_POINTS
        return np.exp((lo + hi) / 2)

    a_est = np.broadcast_to(np.asarray(params.a, dtype=np.float64), (n,)).copy() if params is not None else None
    cand = [np.flatnonzero(informative & (np.arange(n) != i)) for i in range(n)]
    weights = [np.ones(r.size) for r in rows_of]
    coef_w, t_stat = np.zeros((n, n)), np.zeros((n, n))
    # pass 0 unweighted, pass 1 weighted by the noise variance fitted to pass 0's residuals
    for _ in range(2):
        if params is None:
            a_est = search_a(weights, cand)
        fits = fit(a_est[None], weights, cand, want_cov=True)
        p, a_, d_ = _pad(vf, fires_f, a_est[None], dt)
        new_w = []
        for i, (coef, _, cov) in enumerate(fits):
            coef, cov = coef[0], cov[0]
            w_i = coef[kz:]
            se = np.sqrt(np.maximum(np.diag(cov)[kz:], 0.0))
            coef_w[i] = 0.0
            t_stat[i] = 0.0
            coef_w[i, cand[i]] = w_i
            with np.errstate(divide="ignore", invalid="ignore"):
                t_stat[i, cand[i]] = np.where(se > 0, np.abs(w_i) / se, np.inf)
            rows = rows_of[i]
            z, y = design(i, p, a_, d_, rows)
            resid = y - np.concatenate([z[0], drive[rows][:, cand[i]]], axis=1) @ coef
            new_w.append(_variance_weights(resid, slope[rows, i]))
        weights = new_w

    # edge selection, then the kept edges fitted again without the others (a searched again)
    edges = (np.abs(coef_w) > w_min) & (t_stat > t_min)
    kept = [np.flatnonzero(edges[i]) for i in range(n)]
    if params is None:
        a_est = search_a(weights, kept, stages=FINAL_STAGES)
    w_final = np.zeros((n, n))
    b_est, d_est = np.full(n, np.nan), np.full(n, np.nan)
    p, a_, d_ = _pad(vf, fires_f, a_est[None], dt)
    resid, resid_slope = [], []
    for i, (coef, _, _) in enumerate(fit(a_est[None], weights, kept)):
        coef = coef[0]
        w_final[i, kept[i]] = coef[kz:]
        if params is None:
            b_est[i] = coef[1]
            d_est[i] = coef[2] if n_fires[i] > 0 else np.nan
        z, y = design(i, p, a_, d_, rows_of[i])
        resid.append(y - np.concatenate([z[0], drive[rows_of[i]][:, kept[i]]], axis=1) @ coef)
        resid_slope.append(slope[rows_of[i], i])

    # neuron parameters
    if params is not None:
        est = izh.IzhikevichParams(
            a=params.a, b=params.b, c=params.c, d=params.d, v_peak=v_peak, dt=dt
        )
    else:
        c_est = np.full(n, np.nan)
        ks, js = np.nonzero(fires_f[:-1])
        drops = vf[ks + 1, js] - vf[ks, js] + v_peak
        for i in range(n):
            di = drops[js == i]
            if di.size:
                c_est[i] = float(np.median(di)) if di.size < 5 else float(np.mean(_trim(di)))
        weak = n_fires < min_fires
        for arr in (c_est, d_est):
            arr[weak | ~np.isfinite(arr)] = np.nan
            fill = np.nanmedian(arr) if np.isfinite(arr).any() else np.nan
            arr[~np.isfinite(arr)] = fill
        est = izh.IzhikevichParams(a=a_est, b=b_est, c=c_est, d=d_est, v_peak=v_peak, dt=dt)

    model = _model(n, ctrl, v1, v2, w_final, est, synapse)
    quality: dict[str, Any] = {"fit_steps": int(t_fit), "edges": int(edges.sum())}
    if t_fit < t_all:
        quality.update(one_step_error(model, v[t_fit:], i_ext[t_fit:]))
    quality["silent_neurons"] = np.flatnonzero(n_fires < min_fires).tolist()
    if t_fit >= NOISE_MIN_STEPS:
        quality.update(noise_levels(np.concatenate(resid), np.concatenate(resid_slope), dt))
    return Fit(model, quality, coef_w, t_stat, n_fires)


def noise_levels(resid: np.ndarray, slope: np.ndarray, dt: float) -> dict[str, float]:
    """The plant's noise told from the final fit's residuals (current units, the steps without a fire).

    A residual's variance is current_std^2 + v_std^2 / dt^2 (the process noise
    and the noise of v[k+1]) + slope v_std^2 (the noise of v[k], through
    1 / dt + F'(v[k])): a line in the slope, fitted to the squared residuals
    of all neurons at once.  Modelling error counts as noise here, and so
    does part of the measurement noise (V_NOISE_LEAK).
    """
    if resid.size < 10:
        return {}
    x = np.column_stack([np.ones_like(slope), slope])
    (s0, s1), *_ = np.linalg.lstsq(x, resid ** 2, rcond=None)
    v_var = max(float(s1), 0.0)
    return {"current_noise_std": float(np.sqrt(max(float(s0) - v_var / dt ** 2, 0.0))),
            "v_noise_std": float(np.sqrt(v_var))}


def _trim(x: np.ndarray, frac: float = 0.1) -> np.ndarray:
    x = np.sort(x)
    k = int(frac * x.size)
    return x[k: x.size - k] if x.size - 2 * k > 0 else x


def _known_u(v_i: np.ndarray, fires_i: np.ndarray, params: izh.IzhikevichParams, i: int, dt: float) -> np.ndarray:
    """b A + d D: u[k] of a neuron of known a, b, d started from u0 = 0, steps 0 .. T-1."""
    def pick(x):
        x = np.asarray(x, dtype=np.float64)
        return float(x) if x.ndim == 0 else float(x[i])

    a, b, d = pick(params.a), pick(params.b), pick(params.d)
    _, a_, d_ = _pad(v_i[:, None], fires_i[:, None], np.asarray([a]), dt)
    return b * a_[:, 0] + d * d_[:, 0]


def _variance_weights(resid: np.ndarray, slope: np.ndarray) -> np.ndarray:
    """1 / variance, the variance fitted as s0 + s1 slope to the squared residuals."""
    if resid.size < 10:
        return np.ones(resid.size)
    x = np.column_stack([np.ones_like(slope), slope])
    coef, *_ = np.linalg.lstsq(x, resid ** 2, rcond=None)
    floor = max(1e-12, 1e-3 * float(np.mean(resid ** 2)))
    var = np.maximum(x @ np.maximum(coef, 0.0), floor)
    return 1.0 / var


def _model(n, ctrl, v1, v2, w: np.ndarray, params, synapse) -> ModelNetwork:
    dst, src = np.nonzero(w)
    order = np.lexsort((src, dst))
    src, dst = src[order].astype(np.int64), dst[order].astype(np.int64)
    weight = w[dst, src]
    # a neuron is inhibitory when the weights of its out-edges sum below zero
    out = np.zeros(n)
    np.add.at(out, src, weight)
    inh = out < 0
    pos, neg = weight[weight > 0], weight[weight < 0]
    return ModelNetwork(
        n=n,
        ctrl=np.asarray(ctrl, dtype=np.int64),
        v1=np.asarray(v1, dtype=np.int64),
        v2=np.asarray(v2, dtype=np.int64),
        inhibitory=inh,
        src=src,
        dst=dst,
        i_ex=float(np.median(pos)) if pos.size else 0.0,
        i_in=float(np.median(neg)) if neg.size else 0.0,
        weight=weight,
        params=params,
        synapse=synapse,
    )


def one_step_error(model: ModelNetwork, v: np.ndarray, i_ext: np.ndarray, settle: int = 100) -> dict[str, float]:
    """One-step prediction of the measured v by the model on these steps.

    u is replayed from the measured v with the model's a, b, d (from the guess
    u = b v at the first step, whose error has decayed after `settle` steps,
    which are left out of the score).  Scored over the steps where a neuron
    does not fire (a fire's reset is told by c alone): RMSE and median
    absolute error, beside the RMSE of predicting v[k+1] = v[k].
    """
    v = np.asarray(v, dtype=np.float64)
    p, syn = model.params, model.synapse or izh.SoftSynapse()
    fires = detect_fires(v, p.v_peak)
    w = np.asarray(model.weights)
    u = np.broadcast_to(np.asarray(p.b, dtype=np.float64), (model.n,)) * v[0]
    a = np.broadcast_to(np.asarray(p.a, dtype=np.float64), (model.n,))
    b = np.broadcast_to(np.asarray(p.b, dtype=np.float64), (model.n,))
    d = np.broadcast_to(np.asarray(p.d, dtype=np.float64), (model.n,))
    err, hold = [], []
    for k in range(i_ext.shape[0]):
        cur = w @ izh.sigmoid_drive(v[k], syn) + np.nan_to_num(i_ext[k])
        vn = v[k] + (_f(v[k]) - u + cur) * p.dt
        quiet = ~fires[k] & np.isfinite(i_ext[k])
        if k >= settle:
            err.append((vn - v[k + 1])[quiet])
            hold.append((v[k] - v[k + 1])[quiet])
        u = np.where(fires[k], u + d, u + a * (b * v[k] - u) * p.dt)
    if not err:
        return {"holdout_steps": int(i_ext.shape[0])}
    e, h = np.concatenate(err), np.concatenate(hold)
    return {
        "holdout_steps": int(i_ext.shape[0]),
        "holdout_rmse_mv": float(np.sqrt(np.mean(e ** 2))),
        "holdout_median_abs_mv": float(np.median(np.abs(e))),
        "holdout_rmse_hold_mv": float(np.sqrt(np.mean(h ** 2))),
    }


def compare(model: Network, truth: Network, truth_params: izh.IzhikevichParams | None = None,
            min_fires: int | None = None, fires: np.ndarray | None = None) -> dict[str, Any]:
    """Edge precision / recall, weight and parameter errors of a model against the true network.

    fires (n,), with min_fires: the true edges out of neurons that fired fewer
    times are not identifiable; recall_identifiable counts only the others.
    """
    n = truth.n
    tw = np.asarray(truth.weights if not hasattr(truth.weights, "toarray") else truth.weights.toarray())
    mw = np.asarray(model.weights if not hasattr(model.weights, "toarray") else model.weights.toarray())
    te, me = tw != 0, mw != 0
    tp = int((te & me).sum())
    out: dict[str, Any] = {
        "true_edges": int(te.sum()),
        "model_edges": int(me.sum()),
        "true_positive": tp,
        "precision": tp / int(me.sum()) if me.any() else 1.0,
        "recall": tp / int(te.sum()) if te.any() else 1.0,
        "sign_errors": int(((te & me) & (np.sign(tw) != np.sign(mw))).sum()),
    }
    if fires is not None and min_fires is not None:
        ok = np.asarray(fires) >= min_fires  # presynaptic neuron j is column j
        te_id = te & ok[None, :]
        out["identifiable_edges"] = int(te_id.sum())
        out["recall_identifiable"] = int((te_id & me).sum()) / int(te_id.sum()) if te_id.any() else 1.0
    both = te & me
    if both.any():
        d = mw[both] - tw[both]
        out["weight_mae"] = float(np.mean(np.abs(d)))
        out["weight_rel_error"] = float(np.mean(np.abs(d) / np.abs(tw[both])))
        out["weight_max_error"] = float(np.max(np.abs(d)))
    mp = getattr(model, "params", None)
    if mp is not None and truth_params is not None:
        for k in ("a", "b", "c", "d"):
            est = np.broadcast_to(np.asarray(getattr(mp, k), dtype=np.float64), (n,))
            tru = np.broadcast_to(np.asarray(getattr(truth_params, k), dtype=np.float64), (n,))
            out[f"{k}_rel_error"] = float(np.mean(np.abs(est - tru) / np.abs(tru)))
    return out


def from_episode(ep, **kw) -> Fit:
    """Identify from an in-process episode (spikeloop.episode.run): its measured v and applied currents."""
    cfg = ep.plant_cfg or ep.cfg
    kw.setdefault("v_peak", cfg.neuron.v_peak)
    kw.setdefault("dt", cfg.neuron.dt)
    kw.setdefault("synapse", izh.synapse_from(cfg))
    return identify(ep.v_measured, ep.i_ext, ep.net.ctrl, ep.net.v1, ep.net.v2, **kw)
