"""`spikeloop bench`: speed figures, each beside a baseline measured in the same run.

Parts (``--only`` picks some):

* controller: per-step solve time (median, p99) and the quality of the same
  episodes for the ``default`` and ``paper`` controllers at N = 15 and 30,
  against the paper's published 106 s / 353 s per step (a constant).
* loop: Zenoh closed-loop overhead against a raw ping-pong of the same payload
  (benchmarks/zenoh_loop.py), plus the real plant and ``none`` controller nodes.
* plant: plant step time at N = 1,000 and 10,000 against Brian2 on the same
  network and against the plant's generic step (benchmarks/plant_vs_brian2.py).
* recorder: messages per second the recorder writes with zero loss at N = 30
  and 10,000, from a stand-in plant publishing with BLOCK at increasing rates
  (benchmarks/recorder_throughput.py); goals 10 kHz and 1 kHz.
* soak: a real-time paper-n30 run through ``spikeloop run`` with the
  ``random`` controller (60 s, 10 s with --quick): lost messages, late and
  missing inputs, each node's RSS at start and end (benchmarks/soak.py).
* recording: peak RSS of ``spikeloop report`` against the recording's size,
  N = 10,000 for 0.5 / 1 / 2 s of simulation (about 40 / 80 / 160 MB; N =
  1,000 and 0.05 - 0.2 s with --quick), beside the in-memory read of the same
  files (benchmarks/recording_memory.py).
* cuda: whether the controller could run with controller.device = cuda.
* realtime: ``spikeloop run PRESET --clock realtime`` with the default policy
  (the anytime executor and its planner process) for --seconds of real time on
  --seeds, paper-n15 and paper-n30: late + missing inputs, the plant-measured
  answer latency, plan ages, period success beside the lock-step baseline of
  the same controller and seed (benchmarks/realtime.py).  Not part of the
  default set (10 runs of a minute): ``--only realtime``.
* view: the real plant and ``none`` controller nodes' per-step time without
  and with ``spikeloop view`` and a Foxglove WebSocket client reading every
  channel, trials alternating in the same invocation (benchmarks/view_overhead.py).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from spikeloop.nodes import console, options

PARTS = ("controller", "loop", "plant", "recorder", "recording", "soak", "cuda", "view", "realtime")
DEFAULT_PARTS = PARTS[:-1]
# Aizawa et al., Sec. IV: mean computation time of one control input (1 ms of plant time).
PAPER_SOLVE_S = {"paper-n15": 106.0, "paper-n30": 353.0}


def machine() -> dict:
    import scipy
    import torch

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
        "numpy": np.__version__, "scipy": scipy.__version__, "torch": torch.__version__,
        "platform": platform.platform(), "load_avg": list(os.getloadavg()),
    }


def part_controller(quick: bool, log) -> dict:
    from spikeloop import config, episode
    from spikeloop.tools import evaluate

    seeds = range(1) if quick else range(3)
    out = {"seeds": list(seeds), "baseline": "paper's published mean solve time per step (constant, not re-measured)"}
    for preset in ("paper-n15", "paper-n30"):
        cfg = config.load(preset)
        for ctl in ("default", "paper"):
            log(f"controller: {preset} {ctl} seeds {seeds.start}..{seeds.stop - 1}")
            eps = [episode.run(cfg, s, ctl) for s in seeds]
            summ = evaluate.summarize([evaluate.seed_row(e) for e in eps], [e.solve_ms for e in eps])
            paper_ms = PAPER_SOLVE_S[preset] * 1e3
            out[f"{preset}/{ctl}"] = {
                "median_solve_ms": summ["median_solve_ms"], "p99_solve_ms": summ["p99_solve_ms"],
                "steps": summ["steps"], "success_rate": summ["success_rate"],
                "median_objective": summ["median_objective"],
                "paper_solve_ms": paper_ms, "speedup_vs_paper": paper_ms / summ["median_solve_ms"],
            }
    return out


def part_loop(quick: bool, log) -> dict:
    from spikeloop.benchmarks import zenoh_loop

    log("loop: raw ping-pong, thin loop and real nodes over loopback zenoh")
    r = zenoh_loop.bench(30, 500 if quick else 3000, real=True, t_end_ms=300.0 if quick else 2000.0)
    p = r["pingpong"]
    r["goals"] = {
        "thin_median_le_1.2x_raw": p["thin_over_raw_median"] <= 1.2,
        "thin_p99_le_300us": p["thin"]["p99_us"] <= 300.0,
    }
    return r


def part_plant(quick: bool, log) -> dict:
    from spikeloop.benchmarks import plant_vs_brian2 as pvb

    have = pvb.venv_python().exists()
    if quick and not have:
        log("plant: quick mode does not create the Brian2 venv; timing spikeloop only")
    rows = pvb.bench([1000, 10000], 200 if quick else 1000, "cython", brian2=have or not quick, log=log)
    return {"rows": rows, "goal": "plant >= 25x faster than Brian2 at N = 10,000"}


def part_recorder(quick: bool, log) -> dict:
    from spikeloop.benchmarks import recorder_throughput as rt

    plan = {30: [1000, 10000], 10000: [1000]} if quick else {30: [1000, 5000, 10000, 20000], 10000: [250, 500, 1000, 2000]}
    return rt.bench(plan, 1.0 if quick else 3.0, log=log)


def part_recording(quick: bool, log) -> dict:
    from spikeloop.benchmarks import recording_memory

    return recording_memory.bench(quick, log=log)


def part_soak(quick: bool, log) -> dict:
    from spikeloop.benchmarks import soak

    return soak.soak(10.0 if quick else 60.0, log=log)


def part_cuda(quick: bool, log) -> dict:
    import torch

    if not torch.cuda.is_available():
        return {"skipped": f"cuda unavailable (torch {torch.__version__}, built without CUDA or no GPU present)"}
    return {"available": True, "device": torch.cuda.get_device_name(0), "note": "run with --device cuda (spikeloop run / evaluate / controller)"}


def part_realtime(quick: bool, log, seeds: range, seconds: float | None, executor: str = "auto",
                  sets: tuple[str, ...] = ()) -> dict:
    from spikeloop.benchmarks import realtime

    return realtime.bench(seeds, seconds if seconds is not None else (10.0 if quick else 60.0), log=log,
                          executor=executor, sets=sets)


def part_view(quick: bool, log) -> dict:
    from spikeloop.benchmarks import view_overhead

    return view_overhead.bench("paper-n30", 1000.0 if quick else 2000.0, 1 if quick else 3, log=log)


def add_arguments(ap: argparse.ArgumentParser) -> None:
    from spikeloop.nodes.options import seeds_arg as parse_seeds

    ap.add_argument("--json", action="store_true", help="print one JSON object with every figure")
    ap.add_argument("--quick", action="store_true", help="fewer seeds and steps: about a minute")
    ap.add_argument("--only", nargs="+", choices=PARTS, default=None, metavar="NAME", help=f"parts: {', '.join(PARTS)}")
    ap.add_argument("--seeds", type=parse_seeds, default=range(0, 5), metavar="A:B", help="realtime part (default 0:5)")
    ap.add_argument("--seconds", type=options.positive_arg, default=None, metavar="S",
                    help="realtime part: real time per run (60; 10 with --quick)")
    ap.add_argument("--executor", choices=("auto", "controller", "plant"), default="auto",
                    help="realtime part: clock.executor of the runs (plant: the controller publishes plans, the plant "
                         "applies them; auto, the config's default: plant for the default policy)")
    ap.add_argument("--set", dest="rt_sets", action="append", default=[], metavar="FIELD=VALUE",
                    help="realtime part: a config override for every run (e.g. controller.anytime_budget=0.5)")


def check_args(args: argparse.Namespace) -> str | None:
    from spikeloop import config as cfgmod
    from spikeloop.benchmarks.realtime import PRESETS

    if args.seconds is not None and args.seconds > 86400:
        return f"--seconds {args.seconds:g}: at most a day (86400) per run"
    try:  # the realtime runs' presets with every --set: a bad one is named here, not skipped as a part's failure
        for preset in PRESETS:
            cfgmod.load(preset, list(args.rt_sets))
    except cfgmod.ConfigError as exc:
        return str(exc)
    return None


def main(args: argparse.Namespace) -> int:
    log = lambda m: console.err(f"[bench] {m}")  # noqa: E731
    funcs = {"controller": part_controller, "loop": part_loop, "plant": part_plant,
             "recorder": part_recorder, "recording": part_recording, "soak": part_soak, "cuda": part_cuda, "view": part_view,
             "realtime": lambda quick, log: part_realtime(quick, log, args.seeds, args.seconds, args.executor,
                                                             tuple(args.rt_sets))}
    result = {"machine": machine(), "quick": args.quick}
    t0 = time.monotonic()
    for name in console.progress(args.only or DEFAULT_PARTS, desc="bench", unit="part"):
        try:
            result[name] = funcs[name](args.quick, log)
        except Exception as exc:  # one broken part must not hide the others' figures
            result[name] = {"skipped": f"failed: {type(exc).__name__}: {exc}"}
    result["wall_s"] = time.monotonic() - t0
    if args.json:
        print(json.dumps(result, indent=2, default=float))
    else:
        print(render(result))
    return 0


def _controller_lines(c: dict) -> list[str]:
    lines = ["controller solve time per step (baseline: the paper's published time, a constant):"]
    for k, v in c.items():
        if isinstance(v, dict) and "median_solve_ms" in v:
            lines.append(
                f"  {k:<20} median {v['median_solve_ms']:9.1f} ms  p99 {v['p99_solve_ms']:9.1f} ms  "
                f"vs paper {v['paper_solve_ms'] / 1e3:.0f} s: {v['speedup_vs_paper']:,.0f}x faster; "
                f"success {100 * v['success_rate']:.0f}%  median objective {v['median_objective']:g} "
                f"({v['steps']} steps)"
            )
        elif isinstance(v, dict) and "skipped" in v:
            lines.append(f"  skipped: {v['skipped']}")
    return lines


def _loop_lines(lp: dict) -> list[str]:
    p = lp["pingpong"]
    lines = [
        f"closed loop over zenoh, N = {p['n']} ({p['trips']} round trips each):",
        f"  raw ping-pong (baseline) median {p['raw']['median_us']:7.1f} us  p99 {p['raw']['p99_us']:7.1f} us",
        f"  thin loop (codec+observer) median {p['thin']['median_us']:7.1f} us  p99 {p['thin']['p99_us']:7.1f} us"
        f"  = {p['thin_over_raw_median']:.2f}x / {p['thin_over_raw_p99']:.2f}x raw",
    ]
    rl = lp.get("real", {})
    if "mean_step_us" in rl:
        lines.append(f"  real plant + none controller: mean {rl['mean_step_us']:.1f} us per step over {rl['steps']} steps"
                     f" = {rl['over_raw_mean']:.2f}x raw mean")
    else:
        lines.append(f"  real nodes: {rl.get('skipped', 'not run')}")
    return lines


def _rows(title: str, module: str, fmt: str = "format_row"):
    """Lines of a part whose benchmark module formats its rows."""
    def lines(v: dict) -> list[str]:
        import importlib

        f = getattr(importlib.import_module(f"spikeloop.benchmarks.{module}"), fmt)
        return [title.format(**v)] + ["  " + f(x) for x in v["rows"]]
    return lines


def _result(module: str):
    """Lines of a part whose benchmark module formats its whole result."""
    def lines(v: dict) -> list[str]:
        import importlib

        return [importlib.import_module(f"spikeloop.benchmarks.{module}").format_result(v)]
    return lines


def _realtime_lines(v: dict) -> list[str]:
    from spikeloop.benchmarks import realtime

    return ["real-time closed loop, default policy (baseline: lock-step, same controller and seed):"] + [
        "  " + x for x in realtime.format_rows(v)]


RENDER = {
    "controller": _controller_lines,
    "loop": _loop_lines,
    "plant": _rows("plant step time (baselines: Brian2 on the same network; the plant's generic step):", "plant_vs_brian2"),
    "recorder": _rows("recorder throughput ({seconds:g} s per rate, BLOCK publisher; goals {goals}):", "recorder_throughput"),
    "recording": _result("recording_memory"),
    "soak": _result("soak"),
    "cuda": lambda v: ["cuda: " + json.dumps(v)],
    "realtime": _realtime_lines,
    "view": _result("view_overhead"),
}


def render(r: dict) -> str:
    m = r["machine"]
    lines = [f"machine: {m['cpu']}, {m['cores']} cores, python {m['python']}, numpy {m['numpy']}, torch {m['torch']}"]
    for name, part in RENDER.items():
        if name not in r:
            continue
        v = r[name]
        lines += [f"{name}: skipped: {v['skipped']}"] if "skipped" in v else part(v)
    lines.append(f"(bench took {r['wall_s']:.0f} s)")
    return "\n".join(lines)


if __name__ == "__main__":
    from spikeloop.tools.cli import main as cli_main

    sys.exit(cli_main(["bench", *sys.argv[1:]]))
