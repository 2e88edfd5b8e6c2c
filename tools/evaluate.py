"""`spikeloop evaluate`: Table I over many seeded networks, in-process.

Every seed in [A, B) draws a network and an initial random current; the chosen
controller and the no-control baseline each run the closed loop on it
(``episode.run``, no Zenoh).  Solve times are pooled over all control steps of
all seeds before the median and p99 are taken, so one slow seed shows up in
the p99 instead of being averaged away.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any, Iterable

import numpy as np

from spikeloop import config, episode, identify, objective
from spikeloop.config import ConfigError
from spikeloop.network import reachability

from spikeloop.nodes import console

PAPER = objective.PAPER


def parse_seeds(text: str) -> range:
    """'A:B' -> range(A, B); a single integer A means just that seed."""
    from spikeloop.nodes.options import seed_range

    try:
        return seed_range(text)
    except ValueError as exc:
        raise ConfigError(f"--seeds: {exc}") from None


def seed_row(ep: episode.Episode) -> dict[str, Any]:
    ms = np.asarray(ep.solve_ms, dtype=np.float64)
    reach = reachability(ep.net)
    m1, m2 = ep.fires.margins
    return {
        "seed": int(ep.seed),
        "fires": ep.fires.as_dict(),
        "margins": {"i1": int(m1), "i2": int(m2)},
        "reach": reach,
        "reachable": all(r == "direct" for r in reach.values()),
        "objective": int(ep.objective),
        "success": bool(ep.success),
        "solve_ms_median": float(np.median(ms)) if ms.size else 0.0,
        "solve_ms_max": float(ms.max()) if ms.size else 0.0,
    }


def summarize(rows: list[dict[str, Any]], solve_ms: Iterable[np.ndarray]) -> dict[str, Any]:
    """Success rate, median objective and pooled per-step solve-time statistics."""
    pooled = np.concatenate([np.asarray(m, dtype=np.float64).ravel() for m in solve_ms] or [np.zeros(0)])
    fires = {key: float(np.median([r["fires"][key] for r in rows])) for key in ("v1_i1", "v2_i1", "v1_i2", "v2_i2")}
    reach = [r for r in rows if r["reachable"]]
    return {
        "seeds": len(rows),
        "success_rate": float(np.mean([r["success"] for r in rows])) if rows else 0.0,
        "reachable_seeds": len(reach),
        "success_rate_reachable": float(np.mean([r["success"] for r in reach])) if reach else None,
        "median_margins": {
            "i1": float(np.median([r["fires"]["v1_i1"] - r["fires"]["v2_i1"] for r in rows])) if rows else 0.0,
            "i2": float(np.median([r["fires"]["v2_i2"] - r["fires"]["v1_i2"] for r in rows])) if rows else 0.0,
        },
        "median_objective": float(np.median([r["objective"] for r in rows])) if rows else 0.0,
        "median_fires": fires,
        "median_solve_ms": float(np.median(pooled)) if pooled.size else 0.0,
        "p99_solve_ms": float(np.percentile(pooled, 99)) if pooled.size else 0.0,
        "steps": int(pooled.size),
    }


def identified(plant_cfg: config.Config, seed: int, explore_ms: float, stimulate: bool = False):
    """A model identified from `explore_ms` of the random controller on the plant after its
    initialisation, or, with `stimulate`, from `explore_ms` in all, the first of them the
    stimulated start (identify.STIMULATED_START, in place of the plant's initialisation)."""
    import dataclasses

    from spikeloop.plant import jittered_params

    dt = plant_cfg.neuron.dt
    explore = config.with_overrides(plant_cfg, identify.STIMULATED_START) if stimulate else plant_cfg
    steps = int(explore_ms / dt) - (explore.init.steps if stimulate else 0)
    if steps < 2:
        raise ValueError(f"{explore_ms:g} ms of exploration leave {steps} control steps after the stimulated start")
    explore = explore.replace(task=dataclasses.replace(explore.task, t_e=steps * dt, t_s=(steps // 2) * dt))
    ep = episode.run(explore, seed, "random", plant_cfg=explore)
    fit = identify.from_episode(ep)
    quality = identify.compare(fit.model, ep.net, jittered_params(plant_cfg, ep.net.n, seed), min_fires=3, fires=fit.fires)
    return fit.model, quality


# The controllers whose plan scores controller.noise_std puts on sampled noise paths.
NOISE_AWARE = ("default", "search", "tdu")


def evaluate(cfg: config.Config, seeds: range, controller: str, progress: bool = True,
             plant_cfg: config.Config | None = None, identify_ms: float | None = None,
             stimulate: bool = False) -> dict[str, Any]:
    """Table I over `seeds`: the controller (planning with cfg, or with a model identified from
    `identify_ms` of exploration, with `stimulate` a stimulated start first) on the plant
    (plant_cfg, default cfg), beside no control."""
    rows, times, base_rows, base_times, fits = [], [], [], [], []
    pcfg = cfg if plant_cfg is None else plant_cfg
    bar = console.progress(total=seeds.stop - seeds.start, desc=f"{cfg.name} {controller}", unit="seed") if progress else None
    for seed in seeds:
        model = None
        if identify_ms is not None:
            model, quality = identified(pcfg, seed, identify_ms, stimulate)
            fits.append(quality)
        ep = episode.run(cfg, seed, controller, plant_cfg=plant_cfg, model=model)
        rows.append(seed_row(ep))
        times.append(ep.solve_ms)
        base = episode.run(cfg, seed, "none", net=ep.net, plant_cfg=plant_cfg)
        base_rows.append(seed_row(base))
        base_times.append(base.solve_ms)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    out = {"config": cfg.name, "controller": controller, "seed_range": [seeds.start, seeds.stop]}
    if plant_cfg is not None:
        out["plant_differs"] = plant_differences(cfg, plant_cfg)
    if pcfg.noise.current_std > 0 and controller in NOISE_AWARE:
        out["process_noise"] = {"plant_std": pcfg.noise.current_std, "planned_std": cfg.controller.noise_std}
    if identify_ms is not None:
        out["identification"] = {"explore_ms": identify_ms, "stimulated_start": stimulate, "per_seed": fits, **{
            f"{k}_mean": float(np.mean([f[k] for f in fits])) for k in ("precision", "recall", "recall_identifiable")}}
    out.update(summarize(rows, times))
    out["per_seed"] = rows
    out["baseline"] = summarize(base_rows, base_times)
    out["baseline"]["controller"] = "none"
    out["baseline"]["per_seed"] = base_rows
    if cfg.name in PAPER:
        out["paper"] = PAPER[cfg.name]
    return out


def plant_differences(cfg: config.Config, plant_cfg: config.Config) -> dict[str, list]:
    """FIELD -> [controller's value, plant's value] where the plant differs from the controller's model."""
    a, b = cfg.to_dict(), plant_cfg.to_dict()
    return {f"{sec}.{key}": [a[sec].get(key), val] for sec, vals in b.items() if isinstance(vals, dict)
            for key, val in vals.items() if a[sec].get(key) != val}


def _fmt_fires(f: dict[str, Any]) -> str:
    return f"{f['v1_i1']:>5g} {f['v2_i1']:>5g} {f['v1_i2']:>5g} {f['v2_i2']:>5g}"


def _noise_line(n: dict[str, float]) -> str:
    if n["planned_std"] > 0:
        return f"  process noise on the plant: current std {n['plant_std']:g}; the controller plans against std {n['planned_std']:g}"
    return (f"  process noise on the plant: current std {n['plant_std']:g}; the controller plans as if there were none "
            f"(--set controller.noise_std={n['plant_std']:g} plans against it)")


def render(res: dict[str, Any]) -> str:
    lines = [
        f"{res['config']}  controller={res['controller']}  seeds {res['seed_range'][0]}:{res['seed_range'][1]}",
        *(["  the plant differs from the controller's model in: " + ", ".join(
            f"{k} {a!r} -> {b!r}" for k, (a, b) in res["plant_differs"].items())] if res.get("plant_differs") else []),
        *([_noise_line(res["process_noise"])] if res.get("process_noise") else []),
        *([f"  planning with models identified from {res['identification']['explore_ms']:g} ms of exploration"
           + (f" (its first {identify.START_STEPS} steps a start that drives every neuron, then random input)"
              if res["identification"].get("stimulated_start") else " (random input after the initialisation)") + ": "
           f"edge precision {res['identification']['precision_mean']:.3f}, recall {res['identification']['recall_mean']:.3f} "
           f"(of identifiable edges {res['identification']['recall_identifiable_mean']:.3f}), means over seeds"]
          if res.get("identification") else []),
        "",
        "                 I1: V1    V2  I2: V1    V2   obj  margins I1 I2  success  reachable           solve ms/step (median)",
    ]
    for r in res["per_seed"]:
        m = r["margins"]
        reach = "yes" if r["reachable"] else "no (" + ", ".join(f"{k} {v}" for k, v in r["reach"].items() if v != "direct") + ")"
        lines.append(
            f"  seed {r['seed']:>6}    {_fmt_fires(r['fires'])}  {r['objective']:>4}  {m['i1']:>10} {m['i2']:>3}  "
            f"{'yes' if r['success'] else 'no':>7}  {reach:<18}  {r['solve_ms_median']:>10.2f}"
        )
    lines += [
        "",
        "                    success  of reachable  median obj  median margins I1 I2"
        "  median fires (V1 V2 | V1 V2)  solve ms/step median  p99",
    ]

    def summary_line(label: str, s: dict[str, Any]) -> str:
        rate = s["success_rate_reachable"]
        reach = f"{100 * rate:>5.1f} % of {s['reachable_seeds']}" if rate is not None else "n/a (none)"
        m = s["median_margins"]
        return (
            f"  {label:<16} {100 * s['success_rate']:>6.1f} %  {reach:>12}  {s['median_objective']:>10g}  "
            f"{m['i1']:>17g} {m['i2']:>3g}  "
            f"{_fmt_fires(s['median_fires']):>29}  {s['median_solve_ms']:>20.3f}  {s['p99_solve_ms']:.3f}"
        )

    lines.append(summary_line(res["controller"], res))
    lines.append(summary_line("none (baseline)", res["baseline"]))
    if "paper" in res:
        p = res["paper"]
        lines.append(
            f"  {'paper (Table I)':<16} {'1 net':>8}  {'':>12}  {p['objective']:>10g}  "
            f"{p['margins']['i1']:>17g} {p['margins']['i2']:>3g}  {_fmt_fires(p['fires']):>29}  "
            f"{1e3 * p['solve_s']:>20.0f}"
        )
    lines.append("")
    lines.append(
        "  reachable: V1 and V2 each have an excitatory edge from V_ctrl (spikeloop.network.reachability);"
        " margins: V1 - V2 in I1, V2 - V1 in I2"
    )
    return "\n".join(lines)


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("config", help="preset name (e.g. paper-n15) or TOML file")
    ap.add_argument("--seeds", default="0:20", help="seed range A:B (B exclusive) or one seed A, default 0:20")
    ap.add_argument("--controller", default=None, help="controller name (default: controller.name)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a field for the plant and the controller's model alike (repeatable)")
    ap.add_argument("--plant-set", dest="plant_sets", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a field of the plant only (a model mismatch, noise, jitter; repeatable)")
    ap.add_argument("--identify", type=float, default=None, metavar="MS",
                    help="plan with a model identified from MS ms of the random controller on the plant, not the true network")
    ap.add_argument("--stimulated-start", action="store_true",
                    help="--identify: begin the exploration with a start that drives every neuron, so that neurons "
                         f"no input reaches fire and their out-edges are found ({identify.START_STEPS} steps at amplitude "
                         f"{identify.START_AMPLITUDE:g} in place of the plant's init.*; MS then counts them)")
    ap.add_argument("--device", default=None, help="controller device: cpu or cuda (falls back to cpu)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar (there is none anyway unless stderr is a terminal)")


def main(args: argparse.Namespace) -> int:
    try:
        sets = args.overrides + ([f"controller.device={args.device}"] if args.device else [])
        cfg = config.load(args.config, sets)
        plant_cfg = config.load(args.config, sets + config.plant_overrides(args.plant_sets)) if args.plant_sets else None
        if args.identify is not None and not (math.isfinite(args.identify) and args.identify >= 20):
            raise ConfigError(f"--identify {args.identify:g}: give a finite number of ms, at least 20 (the exploration's length)")
        dt = (plant_cfg or cfg).neuron.dt
        if args.identify is not None and not config.whole_steps(args.identify, dt):
            raise ConfigError(f"--identify {args.identify:g}: give whole steps of neuron.dt = {dt:g} ms")
        if args.stimulated_start:
            if args.identify is None:
                raise ConfigError("--stimulated-start: it starts the exploration of --identify MS; give --identify")
            start = config.with_overrides(plant_cfg or cfg, identify.STIMULATED_START)
            start_ms = start.init.steps * start.neuron.dt
            if args.identify < start_ms + 20:
                raise ConfigError(f"--identify {args.identify:g} with --stimulated-start: give at least {start_ms + 20:g} ms "
                                  f"(its start takes {start_ms:g})")
        seeds = parse_seeds(args.seeds)
        from spikeloop import controllers

        name = args.controller or cfg.controller.name
        if name not in controllers.names():
            raise ConfigError(f"unknown controller {name!r}; known: {', '.join(controllers.names())}")
    except ConfigError as exc:
        print(f"spikeloop evaluate: {exc}", file=sys.stderr)
        return 2
    res = evaluate(cfg, seeds, name, progress=not args.no_progress, plant_cfg=plant_cfg, identify_ms=args.identify,
                   stimulate=args.stimulated_start)
    print(json.dumps(res) if args.json else render(res))
    return 0


if __name__ == "__main__":
    from spikeloop.tools.cli import main as cli_main

    sys.exit(cli_main(["evaluate", *sys.argv[1:]]))
