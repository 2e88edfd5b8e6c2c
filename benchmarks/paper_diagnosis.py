"""Why the ``paper`` controller (PaperTDUMPC) fails the switching task, in numbers, at the first step.

    python -m spikeloop.benchmarks.paper_diagnosis [--presets paper-n15 paper-n30] [--seeds 0:4] [--plans 512] [--json]

For each preset and seed, from the plant after initialisation (episode.initialise)
and the observer's u at control step k = 0:

1. gradient structure: the gradient of the paper's horizon cost (Model.horizon_cost
   of Model.rollout_soft, no surrogate, as PaperTDUMPC takes it) w.r.t. the plan,
   per incremental stage h = 1..H and plan entry j < h, from the controller's
   first-call plan (init_fraction * u_max) and from the all-zero plan, with Adam's
   first step lr * g / (|g| + eps) for eps = adam_eps;
2. cost vs the task: K random whole-episode plans (half bang-bang, half uniform)
   ranked by the paper's cost summed over the episode on the soft model, and by
   the exact model's Table I objective and success (fires pooled into I1 / I2 as
   DefaultMPC.score pools them, v[0] included); the same for the cost of the
   paper's 10-step window at k = 0;
3. the fire counts of the plan the paper's cost ranks best;
4. PaperTDUMPC's own first solve: its plan's window cost against the start plan's
   and the K samples' (their first H steps).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch
from scipy.stats import spearmanr

from spikeloop import config, controllers, episode, network
from spikeloop import izhikevich as izh
from spikeloop.objective import Fires, targets_v1
from spikeloop.tools.evaluate import parse_seeds
from spikeloop.nodes.options import Parser


def first_step(preset: str, seed: int):
    """(cfg, paper controller, v[0], u_hat[0]) of a noiseless episode after initialisation."""
    cfg = config.load(preset)
    net = network.generate(cfg, seed)
    ctl = controllers.make(cfg, net, seed, "paper")
    ctl.reset()
    plant, obs = episode.initialise(cfg, net, seed, izh.params_from(cfg))
    v = plant.state.v.copy()
    return cfg, ctl, v, obs.observe(cfg.init.steps, v)


def gradient_structure(ctl, v, u, x0: torch.Tensor | None = None) -> dict:
    """Gradient of the paper's cost per stage h (rows, 1..H) and plan entry j (columns).

    ``norm[h-1, j]`` is the norm of d cost / d x[j] (a row of n_ctrl inputs) at
    stage h, NaN for j >= h (not in the stage); x0 defaults to the controller's
    first-call plan.
    """
    m = ctl.model
    hz = max(1, min(ctl.cfg.controller.horizon, m.k_end))
    x0 = ctl._initial(hz) if x0 is None else x0
    v0, u0 = m.tensor(v), m.tensor(u)
    norm = np.full((hz, hz), np.nan)
    grads = []
    for h in range(1, hz + 1):
        x = x0.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(m.horizon_cost(m.rollout_soft(v0, u0, x[None, :h]), 0).sum(), x)
        g = g.detach().cpu().numpy()[:h]
        norm[h - 1, :h] = np.linalg.norm(g, axis=1)
        grads.append(g)
    c = ctl.cfg.controller
    stage_max = np.array([float(np.abs(g).max()) for g in grads])
    # the soft model's control neurons at or above v_peak at step j: x[j] then meets the reset branch
    with torch.no_grad():
        vs = m.rollout_soft(v0, u0, x0[None])
    ctrl_fired = np.array([bool((vs[j][0, m.ctrl] >= m.p.v_peak).all()) for j in range(hz)])
    gmax = float(stage_max.max())
    return {"norm": norm, "max_abs": gmax, "stage_max": stage_max, "ctrl_fired": ctrl_fired,
            "stage_adam_step": c.lr * stage_max / (stage_max + c.adam_eps),
            "adam_step": c.lr * gmax / (gmax + c.adam_eps)}


def sample_plans(rng, k: int, n_steps: int, nc: int, lo: float, hi: float) -> np.ndarray:
    nb = k // 2
    on = rng.random((nb, 1, 1))
    bang = np.where(rng.random((nb, n_steps, nc)) < on, hi, lo)
    return np.concatenate([bang, rng.uniform(lo, hi, (k - nb, n_steps, nc))])


def wrong_pairs(cost: np.ndarray, obj: np.ndarray) -> float:
    """Fraction of plan pairs with different objectives whose cost order is the wrong way (cost ties: half)."""
    dc = cost[:, None] - cost[None, :]
    do = obj[:, None] - obj[None, :]
    mask = do > 0  # each unordered pair once, i the better by the objective
    wrong = (dc[mask] > 0).sum() + 0.5 * (dc[mask] == 0).sum()
    return float(wrong / max(1, mask.sum()))


def cost_vs_task(ctl, v, u, plans: np.ndarray, window: int) -> dict:
    m = ctl.model
    with torch.no_grad():
        vs = m.rollout_soft(m.tensor(v), m.tensor(u), m.tensor(plans))
        costs = {"episode": m.horizon_cost(vs, 0).cpu().numpy(),
                 f"window{window}": m.horizon_cost(vs[: window + 1], 0).cpu().numpy()}
    fires = m.fires_exact(v, u, plans)  # (K, n_steps, 2) at steps 1..n_steps
    f0 = izh.fired(v, m.p)
    in_i1 = targets_v1(1 + np.arange(fires.shape[1]), m.k_switch, m.k_end)
    cnt = np.empty((plans.shape[0], 4))
    cnt[:, 0:2] = fires[:, in_i1].sum(1) + [f0[m.v1].sum(), f0[m.v2].sum()]  # v[0] lies in I1
    cnt[:, 2:4] = fires[:, ~in_i1].sum(1)
    fr = [Fires(*(int(x) for x in row)) for row in cnt]
    obj = np.array([f.objective for f in fr])
    ok = np.array([f.success for f in fr])
    best_obj = int(np.argmax(obj))
    ranks = {name: np.argsort(np.argsort(c, kind="stable"), kind="stable") + 1 for name, c in costs.items()}
    out = {"n_plans": int(plans.shape[0]), "n_success": int(ok.sum()),
           "best_by_objective": {"objective": int(obj[best_obj]), "success": bool(ok[best_obj]),
                                 "fires": fr[best_obj].as_dict(), "cost": float(costs["episode"][best_obj])}}
    for name, c in costs.items():
        b = int(np.argmin(c))
        out[name] = {"spearman": float(spearmanr(-c, obj).statistic), "wrong_pairs": wrong_pairs(c, obj),
                     "best": {"objective": int(obj[b]), "success": bool(ok[b]), "fires": fr[b].as_dict(),
                              "cost": float(c[b]), "mean_input": float(plans[b].mean())},
                     "best_success_rank": int(ranks[name][ok].min()) if ok.any() else None}
    return out


def diagnose(preset: str, seed: int, n_plans: int, rng_seed: int) -> dict:
    cfg, ctl, v, u = first_step(preset, seed)
    init = gradient_structure(ctl, v, u)
    zero = gradient_structure(ctl, v, u, torch.zeros_like(ctl._initial(init["norm"].shape[0])))
    hz = init["norm"].shape[0]
    last = np.array([init["norm"][h - 1, h - 1] for h in range(1, hz + 1)])
    rng = np.random.default_rng([rng_seed, seed])
    c = cfg.controller
    plans = sample_plans(rng, n_plans, cfg.n_steps, ctl.net.ctrl.size, c.u_min, c.u_max)
    x0 = float(ctl._initial(hz)[0, 0])
    res = cost_vs_task(ctl, v, u, plans, c.horizon)
    # what the paper's solver makes of the window at k = 0: its plan's window cost against the samples'
    m = ctl.model
    start = ctl._initial(hz)
    ctl.act(0, v, u)
    with torch.no_grad():
        wc = [float(m.horizon_cost(m.rollout_soft(m.tensor(v), m.tensor(u), x[None]), 0)[0]) for x in (start, ctl.plan)]
        sample_wc = m.horizon_cost(m.rollout_soft(m.tensor(v), m.tensor(u), m.tensor(plans[:, :hz])), 0).numpy()
    res["solve"] = {"start_cost": wc[0], "cost": wc[1], "mean_input": float(ctl.plan.mean()),
                    "first_input": ctl.plan[0].tolist(), "samples_below": float((sample_wc < wc[1]).mean()),
                    "sample_best_cost": float(sample_wc.min())}
    zeros = [(h, j) for h in range(2, hz + 1) for j in range(h - 1) if init["norm"][h - 1, j] == 0.0]
    return {
        "preset": preset, "seed": seed, "horizon": hz, "n_steps": cfg.n_steps, "init_input": x0,
        "grad_norm": [[None if np.isnan(x) else float(x) for x in row] for row in init["norm"]],
        "stage1_zero": bool(init["norm"][0, 0] == 0.0), "last_entry_zero": bool((last == 0.0).all()),
        "zero_elsewhere": len(zeros), "zero_elsewhere_ctrl_fired": sum(bool(init["ctrl_fired"][j]) for _, j in zeros),
        "stage_max_abs": init["stage_max"].tolist(), "stage_adam_step": init["stage_adam_step"].tolist(),
        "grad_max_abs": init["max_abs"], "grad_x0_final": float(init["norm"][-1, 0]),
        "adam_step_init": init["adam_step"],
        "grad_max_abs_zero_plan": zero["max_abs"], "adam_step_zero_plan": zero["adam_step"],
        "adam_eps": c.adam_eps, "lr": c.lr, **res,
    }


def _fires(f: dict) -> str:
    return f"{f['v1_i1']:2d}/{f['v2_i1']:2d} {f['v1_i2']:2d}/{f['v2_i2']:2d}"


def print_tables(rows: list[dict]) -> None:
    for preset in dict.fromkeys(r["preset"] for r in rows):
        rs = [r for r in rows if r["preset"] == preset]
        g = np.median(np.array([r["grad_norm"] for r in rs], dtype=float), axis=0)
        smax = np.median(np.array([r["stage_max_abs"] for r in rs]), axis=0)
        step = np.median(np.array([r["stage_adam_step"] for r in rs]), axis=0)
        hz = g.shape[0]
        print(f"\n== {preset}: |d cost / d x[j]| at k = 0, plan x = {rs[0]['init_input']:g}, median over seeds "
              f"{[r['seed'] for r in rs]}; '.' not in stage, '0' exactly 0.0; Adam dx = lr |g| / (|g| + eps), "
              f"eps {rs[0]['adam_eps']:g}")
        print("stage h " + "".join(f"{'j=' + str(j):>9}" for j in range(hz)) + f"{'max|g|':>10}{'Adam dx':>9}")
        for h in range(hz):
            cells = ["." if j > h else ("0" if g[h, j] == 0.0 else f"{g[h, j]:.2e}") for j in range(hz)]
            print(f"{h + 1:7d} " + "".join(f"{x:>9}" for x in cells) + f"{smax[h]:10.2e}{step[h]:9.2e}")
        print(f"{'seed':>4} {'h=1 zero':>8} {'last j 0':>8} {'other 0s':>8} {'at reset':>8} {'max|g|':>9} "
              f"{'|g x[0]| h=H':>12} {'max|g| x=0':>10} {'Adam dx x=0':>11}")
        for r in rs:
            print(f"{r['seed']:4d} {str(r['stage1_zero']):>8} {str(r['last_entry_zero']):>8} {r['zero_elsewhere']:8d} "
                  f"{r['zero_elsewhere_ctrl_fired']:8d} {r['grad_max_abs']:9.2e} {r['grad_x0_final']:12.2e} "
                  f"{r['grad_max_abs_zero_plan']:10.2e} {r['adam_step_zero_plan']:11.2e}")
        w = f"window{rs[0]['horizon']}"
        print(f"\n{preset}: {rs[0]['n_plans']} random whole-run plans ranked by the paper's cost (episode: k = 0.."
              f"{rs[0]['n_steps'] - 1}, {w}: k = 0..{rs[0]['horizon'] - 1}); fires V1/V2 in I1, V1/V2 in I2; rho = Spearman(-cost, objective); ok rank = best"
              f" cost rank of a successful plan")
        print(f"{'seed':>4} {'cost':>8} {'rho':>6} {'wrong':>6} {'best-by-cost fires':>18} {'obj':>4} {'ok':>3}"
              f" {'mean u':>6} {'ok rank':>7} | {'best-by-obj fires':>17} {'obj':>4} {'ok':>3} | {'K ok':>4}")
        for r in rs:
            for name in ("episode", w):
                b, o = r[name]["best"], r["best_by_objective"]
                tail = (f" | {_fires(o['fires']):>17} {o['objective']:4d} {int(o['success']):3d} | {r['n_success']:4d}"
                        if name == "episode" else "")
                rank = r[name]["best_success_rank"]
                print(f"{r['seed'] if name == 'episode' else '':>4} {name:>8} {r[name]['spearman']:6.2f} "
                      f"{r[name]['wrong_pairs']:6.2f} {_fires(b['fires']):>18} {b['objective']:4d} "
                      f"{int(b['success']):3d} {b['mean_input']:6.1f} {'-' if rank is None else rank:>7}{tail}")
        print(f"\n{preset}: PaperTDUMPC's own solve at k = 0 ({w} cost; lower is better)")
        print(f"{'seed':>4} {'start':>9} {'solved':>9} {'best sample':>11} {'samples below':>13} {'mean u':>6}"
              "  first input")
        for r in rs:
            sv = r["solve"]
            first = " ".join(f"{x:.1f}" for x in sv["first_input"])
            print(f"{r['seed']:4d} {sv['start_cost']:9.1f} {sv['cost']:9.1f} {sv['sample_best_cost']:11.1f} "
                  f"{sv['samples_below']:13.2f} {sv['mean_input']:6.1f}  {first}")


def _at_least_2(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 2:
        raise argparse.ArgumentTypeError(f"a whole number >= 2, not {text!r}")
    return n


def main(argv=None) -> int:
    ap = Parser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["paper-n15", "paper-n30"], metavar="PRESET",
                    help="presets, space- or comma-separated (default paper-n15 paper-n30)")
    ap.add_argument("--seeds", default="0:4")
    ap.add_argument("--plans", type=_at_least_2, default=512, help="random whole-run plans per seed (>= 2)")
    ap.add_argument("--rng", type=int, default=0, help="seed of the plan sampler")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    presets = [p.strip() for v in args.presets for p in v.split(",") if p.strip()]
    try:  # every input is checked before the first diagnosis runs
        seeds = parse_seeds(args.seeds)
        for p in presets:
            config.load(p)
    except config.ConfigError as exc:
        ap.error(str(exc))
    if not presets:
        ap.error("--presets names no preset")
    rows = [diagnose(p, s, args.plans, args.rng) for p in presets for s in seeds]
    if args.json:
        for r in rows:
            print(json.dumps(r))
    else:
        print_tables(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
