"""Identification and control with an identified model, measured (seeds 0:10, paper-n15 / paper-n30).

    OMP_NUM_THREADS=1 python -m spikeloop.benchmarks.identification [--part ident|control|robust|stimulated|all] [--seeds 0:10]
        [--presets paper-n15 paper-n30] [--start STEPS:AMPLITUDE] [--draws D]

`--part stimulated` is `stimulated-ident` (identification from recordings whose start drives every
neuron) and `stimulated-control` (control with their models); `--start` sets that start (default
identify.STIMULATED_START, 200:20).
"""

from __future__ import annotations

import json
import time

import numpy as np

from spikeloop import config, episode, identify, plant
from spikeloop.nodes.options import Parser

NOISY = ["noise.current_std=1.0", "noise.v_std=0.5", "neuron.jitter=0.1"]


def explore(preset, seed, ms, extra, start=()):
    """A random-controller run of ms control steps after its initialisation (with `start`'s overrides)."""
    over = [f"task.t_e={ms}", f"task.t_s={ms / 2:g}", *start]
    cfg = config.load(preset, over)
    pc = config.load(preset, over + extra)
    return episode.run(cfg, seed, "random", plant_cfg=pc), pc


def ident_rows(presets, seeds, start=()):
    """Identification against recording length.  With a stimulated `start` (init overrides) the
    rows count the whole recording, the start included; without, its control time, after the
    default 10 ms initialisation."""
    stimulated = bool(start)
    if stimulated:
        cases = [("noise + jitter, estimated, stimulated start", NOISY, False, (500, 1000, 2000))]
    else:
        cases = [("noiseless, known neurons", [], True, (50, 2000)),
                 ("noiseless, estimated", [], False, (50, 2000)),
                 ("noise + jitter, estimated", NOISY, False, (250, 500, 1000, 2000))]
    rows = []
    for preset in presets:
        start_ms = start_length(preset, start) if stimulated else 0.0
        for name, extra, known, lengths in cases:
            for ms in lengths:
                rs, secs = [], []
                for seed in seeds:
                    ep, pc = explore(preset, seed, ms - start_ms, extra, start)
                    truth = plant.jittered_params(pc, ep.net.n, seed)
                    t0 = time.perf_counter()
                    fit = identify.from_episode(ep, params=truth if known else None)
                    secs.append(time.perf_counter() - t0)
                    rs.append(identify.compare(fit.model, ep.net, truth, min_fires=3, fires=fit.fires))
                agg = {k: float(np.mean([r[k] for r in rs if k in r])) for k in rs[0] if isinstance(rs[0][k], float)}
                agg.update(min_precision=min(r["precision"] for r in rs), min_recall=min(r["recall"] for r in rs),
                           min_recall_identifiable=min(r["recall_identifiable"] for r in rs),
                           seeds_all_edges=sum(r["recall"] == 1.0 and r["precision"] == 1.0 for r in rs),
                           fit_s=float(np.median(secs)))
                row = {"preset": preset, "case": name, "ms": ms, **agg}
                print(json.dumps(row), flush=True)
                rows.append(row)
    return rows


def control_rows(presets, seeds):
    rows = []
    for preset in presets:
        cfg = config.load(preset)
        plants = {
            "nominal": cfg,
            "neuron.jitter=0.1": config.load(preset, ["neuron.jitter=0.1"]),
            "noise.current_std=1.0": config.load(preset, ["noise.current_std=1.0"]),
            "noise + jitter (true network)": config.load(preset, NOISY),
        }
        res = {k: [] for k in list(plants) + ["neuron.jitter=0.1 (identified model, 2 s)",
                                              "noise + jitter (identified model, 2 s)", "noise + jitter, no control"]}
        for seed in seeds:
            for k, pc in plants.items():
                res[k].append(episode.run(cfg, seed, "default", plant_cfg=pc))
            ep, _ = explore(preset, seed, 2000, ["neuron.jitter=0.1"])
            res["neuron.jitter=0.1 (identified model, 2 s)"].append(episode.run(
                cfg, seed, "default", plant_cfg=plants["neuron.jitter=0.1"], model=identify.from_episode(ep).model))
            ep, _ = explore(preset, seed, 2000, NOISY)
            fit = identify.from_episode(ep)
            noisy = plants["noise + jitter (true network)"]
            res["noise + jitter (identified model, 2 s)"].append(
                episode.run(cfg, seed, "default", plant_cfg=noisy, model=fit.model))
            res["noise + jitter, no control"].append(episode.run(cfg, seed, "none", plant_cfg=noisy))
        rows += summary_rows(preset, res)
    return rows


def robust_rows(presets, seeds):
    """The noisy plants of control_rows with the controller planning against the process noise
    (controller.noise_std=1.0): given the true network, and given the identified model."""
    rows = []
    for preset in presets:
        cfg = config.load(preset, ["controller.noise_std=1.0"])
        plants = {"noise.current_std=1.0": config.load(preset, ["noise.current_std=1.0"]),
                  "noise + jitter (true network)": config.load(preset, NOISY)}
        res = {f"{k}, against the noise": [] for k in plants}
        res["noise + jitter (identified model, 2 s), against the noise"] = []
        for seed in seeds:
            for k, pc in plants.items():
                res[f"{k}, against the noise"].append(episode.run(cfg, seed, "default", plant_cfg=pc))
            ep, _ = explore(preset, seed, 2000, NOISY)
            res["noise + jitter (identified model, 2 s), against the noise"].append(episode.run(
                cfg, seed, "default", plant_cfg=plants["noise + jitter (true network)"],
                model=identify.from_episode(ep).model))
        rows += summary_rows(preset, res)
    return rows


def start_length(preset, start):
    """A start's length in ms."""
    c = config.load(preset, list(start))
    return c.init.steps * c.neuron.dt


def parse_start(text):
    """'STEPS:AMPLITUDE' -> init overrides of a stimulated start."""
    steps, amplitude = text.split(":")
    return identify.start_overrides(int(steps), float(amplitude))


def noise_draws(preset, draws):
    """Plant overrides for `draws` realisations of the noise on the same networks and neurons:
    noise.seed_offset the preset's own, then one more for each further draw (the jitter is drawn
    from the network seed alone and stays)."""
    first = config.load(preset).noise.seed_offset
    return [[f"noise.seed_offset={first + d}"] for d in range(draws)]


def stimulated_control_rows(presets, seeds, start=identify.STIMULATED_START, draws=1):
    """The noise + jitter plant, planning against the noise, with the model identified from 2 s
    of a recording with a stimulated start, beside the true network (robust_rows' row, run
    again here so that both come from the same code).  With `draws` > 1 every network runs
    under that many realisations of the noise, its exploration recording included, so that a
    success rate is not decided by one lucky or unlucky draw per network."""
    rows = []
    true_key = "noise + jitter (true network, nominal neurons), against the noise"
    model_key = "noise + jitter (identified model, 2 s with a stimulated start), against the noise"
    for preset in presets:
        k0 = start_length(preset, start)
        cfg = config.load(preset, ["controller.noise_std=1.0"])
        res = {true_key: [], model_key: []}
        for draw in noise_draws(preset, draws):
            noisy = config.load(preset, NOISY + draw)
            for seed in seeds:
                res[true_key].append(episode.run(cfg, seed, "default", plant_cfg=noisy))
                ep, _ = explore(preset, seed, 2000 - k0, NOISY + draw, start)
                res[model_key].append(
                    episode.run(cfg, seed, "default", plant_cfg=noisy, model=identify.from_episode(ep).model))
                if draws > 1:
                    print(json.dumps({"preset": preset, "seed": seed, "draw": draw[0],
                                      "true_network": res[true_key][-1].success,
                                      "identified_model": res[model_key][-1].success}), flush=True)
        rows += summary_rows(preset, res)
    return rows


def summary_rows(preset, res):
    rows = []
    for k, eps in res.items():
        row = {"preset": preset, "plant / model": k, "success": sum(e.success for e in eps), "of": len(eps),
               "median_objective": float(np.median([e.objective for e in eps])),
               "failed_seeds": [e.seed for e in eps if not e.success]}
        offsets = {e.plant_cfg.noise.seed_offset for e in eps if e.plant_cfg is not None}
        if len(offsets) > 1:  # several noise draws per network: a seed alone does not say which run failed
            row["failed_seeds"] = [[e.seed, e.plant_cfg.noise.seed_offset] for e in eps if not e.success]
            row["failed_seeds_are"] = "[seed, noise.seed_offset]"
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def main():
    from spikeloop.nodes.options import seeds_arg as parse_seeds

    ap = Parser()
    ap.add_argument("--part", default="all",
                    choices=["ident", "control", "robust", "stimulated", "stimulated-ident", "stimulated-control", "all"])
    ap.add_argument("--start", type=parse_start, default=identify.STIMULATED_START, metavar="STEPS:AMPLITUDE",
                    help="the stimulated start of the stimulated parts (default 200:20)")
    ap.add_argument("--seeds", type=parse_seeds, default=range(0, 10), metavar="A:B")
    ap.add_argument("--presets", nargs="+", default=["paper-n15", "paper-n30"], metavar="PRESET",
                    help="presets, space- or comma-separated (default paper-n15 paper-n30)")
    ap.add_argument("--draws", type=int, default=1, metavar="D",
                    help="stimulated-control: realisations of the plant's noise per network (default 1)")
    a = ap.parse_args()
    if a.draws < 1:
        ap.error(f"--draws must be at least 1, not {a.draws}")
    if a.draws > 1 and a.part not in ("stimulated", "stimulated-control", "all"):
        ap.error(f"--draws applies to the stimulated-control part, not to --part {a.part}")
    seeds, presets = a.seeds, [p for v in a.presets for p in v.split(",") if p]
    if a.part in ("ident", "all"):
        ident_rows(presets, seeds)
    if a.part in ("control", "all"):
        control_rows(presets, seeds)
    if a.part in ("robust", "all"):
        robust_rows(presets, seeds)
    if a.part in ("stimulated", "stimulated-ident", "all"):
        ident_rows(presets, seeds, start=a.start)
    if a.part in ("stimulated", "stimulated-control", "all"):
        stimulated_control_rows(presets, seeds, start=a.start, draws=a.draws)


if __name__ == "__main__":
    main()
