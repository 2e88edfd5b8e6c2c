"""The `paper` controller's budget sweep: success, objective and solve time against Adam steps per stage.

    OMP_NUM_THREADS=1 python -m spikeloop.benchmarks.paper_budget --out DIR [--plot FILE [--overwrite]]
        [--points paper-n15:10:0:20 paper-n30:1000:0:2 ...]

Each point PRESET:ITERATIONS:A:B is one `spikeloop evaluate PRESET --seeds A:B --controller paper
--set controller.iterations=ITERATIONS --json`, run in a fresh process and kept as
DIR/PRESET_itITERATIONS_sA-B.json; a point whose file exists is not run again (the 100x and
paper-budget points take from 15 minutes to hours on 2 cores), so an interrupted sweep resumes.
`--plot` draws success rate and median objective against the median solve time per step, with
the paper's reported point.  The default points are the sweep in README.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from spikeloop import config
from spikeloop.objective import PAPER
from spikeloop.nodes.options import Parser

# 10 Adam steps per stage is the controller's default (1x); 7000 (700x) is about the paper's 106 s per
# step at N = 15 here, 4000 (400x) some 60-80 s at both sizes (the paper's N = 30 took 353 s)
DEFAULT_POINTS = [
    "paper-n15:10:0:20", "paper-n30:10:0:20",
    "paper-n15:100:0:4", "paper-n30:100:0:4",
    "paper-n15:1000:0:2", "paper-n30:1000:0:2",
    "paper-n15:4000:0:1", "paper-n15:4000:1:2", "paper-n30:4000:0:1", "paper-n30:4000:1:2",
    "paper-n15:7000:0:1", "paper-n15:7000:1:2",
]


class PointFailed(Exception):
    pass


def parse_point(text: str) -> tuple[str, int, int, int]:
    try:
        preset, it, a, b = text.rsplit(":", 3)
        point = preset, int(it), int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a point reads PRESET:ITERATIONS:A:B, not {text!r}") from None
    if point[1] < 0 or not 0 <= point[2] < point[3]:
        raise argparse.ArgumentTypeError(f"{text!r}: ITERATIONS >= 0 and seeds 0 <= A < B")
    try:
        config.load(preset)
    except config.ConfigError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None
    return point


def path_of(out: Path, preset: str, it: int, a: int, b: int) -> Path:
    # a TOML file's point is named by its stem: the file stays in `out`
    return out / f"{Path(preset).stem}_it{it}_s{a}-{b}.json"


def run_point(out: Path, preset: str, it: int, a: int, b: int) -> dict:
    p = path_of(out, preset, it, a, b)
    if not p.exists():
        cmd = [sys.executable, "-m", "spikeloop", "evaluate", preset, "--seeds", f"{a}:{b}",
               "--controller", "paper", "--set", f"controller.iterations={it}", "--json"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode:
            why = (res.stderr.strip().splitlines() or [f"exit status {res.returncode}"])[-1]
            raise PointFailed(f"point {preset}:{it}:{a}:{b} failed: {why}")
        tmp = p.with_name(f"{p.name}.{os.getpid()}.tmp")  # two sweeps into one DIR each write their own
        tmp.write_text(res.stdout)
        tmp.replace(p)  # complete or absent: an interrupted point runs again
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        raise PointFailed(f"{p} is not an evaluate --json result; remove it to run the point again") from None


def row(preset: str, it: int, d: dict) -> dict:
    return {
        "preset": preset, "iterations": it, "budget": it / 10, "seeds": d["seed_range"],
        "success": sum(r["success"] for r in d["per_seed"]), "n": d["seeds"],
        "median_objective": d["median_objective"], "median_margins": d["median_margins"],
        "median_fires": d["median_fires"], "median_solve_s": d["median_solve_ms"] / 1e3,
        "p99_solve_s": d["p99_solve_ms"] / 1e3,
    }


def table(rows: list[dict]) -> str:
    lines = ["preset     Adam steps/stage  budget  seeds   success  median obj  margins I1 I2  fires I1 V1/V2, I2 V1/V2  solve s/step median  p99"]
    for r in rows:
        f, m = r["median_fires"], r["median_margins"]
        lines.append(
            f"{r['preset']:<10} {r['iterations']:>16} {r['budget']:>6g}x  {r['seeds'][0]}:{r['seeds'][1]:<4} "
            f"{r['success']:>3}/{r['n']:<3} {r['median_objective']:>10g}  {m['i1']:>7g} {m['i2']:>5g}  "
            f"{f['v1_i1']:>8g}/{f['v2_i1']:g}, {f['v1_i2']:g}/{f['v2_i2']:g}  {r['median_solve_s']:>18.2f}  {r['p99_solve_s']:.2f}"
        )
    for name, p in PAPER.items():
        lines.append(f"{name:<10} {'the paper':>16}  Table I: one network, objective {p['objective']}, {p['solve_s']:g} s per step")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    presets = sorted({r["preset"] for r in rows})
    for i, preset in enumerate(presets):
        colour = f"C{i}"
        rs = sorted((r for r in rows if r["preset"] == preset), key=lambda r: r["iterations"])
        t = [r["median_solve_s"] for r in rs]
        ax1.plot(t, [100 * r["success"] / r["n"] for r in rs], "o-", color=colour, label=f"{preset} `paper`")
        ax2.plot(t, [r["median_objective"] for r in rs], "o-", color=colour, label=f"{preset} `paper`")
        for r, x in zip(rs, t):
            who = f"seed {r['seeds'][0]}" if r["n"] == 1 else f"{r['n']} nets"
            ax2.annotate(f"{r['budget']:g}x, {who}", (x, r["median_objective"]), fontsize=7)
        ref = PAPER.get(preset)
        if ref is None:
            continue
        ax1.plot([ref["solve_s"]], [100], "*", color=colour, ms=12, label=f"the paper ({preset}, one network)")
        ax2.plot([ref["solve_s"]], [ref["objective"]], "*", color=colour, ms=12)
    for ax, label in ((ax1, "success (% of networks)"), (ax2, "median objective")):
        ax.set_xscale("log")
        ax.set_xlabel("median solve time per 1 ms step (s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    ax1.legend(fontsize=7)
    fig.suptitle("`paper` controller: Adam steps per incremental stage, 1x = 10")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for the per-point JSON files (kept, resumed)")
    ap.add_argument("--points", type=parse_point, nargs="+", default=None, metavar="PRESET:ITERATIONS:A:B",
                    help="the points to run (default: " + " ".join(DEFAULT_POINTS) + ")")
    ap.add_argument("--plot", type=Path, help="write the figure here (PNG; its folder is created)")
    ap.add_argument("--overwrite", action="store_true", help="--plot may replace an existing file")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    points = args.points or [parse_point(p) for p in DEFAULT_POINTS]
    if args.plot and args.plot.exists() and not args.overwrite:  # said before an hour of points, not after
        ap.error(f"--plot {args.plot}: the file exists (--overwrite to replace it)")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        if args.plot:
            args.plot.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        ap.error(f"cannot use {exc.filename}: {exc.strerror}")
    rows, failed = [], None
    for p, it, a, b in points:
        try:
            rows.append(row(p, it, run_point(args.out, p, it, a, b)))
        except PointFailed as exc:
            failed = str(exc)
            break
    if rows:
        print(json.dumps(rows, indent=1) if args.json else table(rows))
        if args.plot:
            plot(rows, args.plot)
    if failed:
        print(f"paper_budget: error: {failed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except KeyboardInterrupt:  # a point in progress leaves no file: it runs again next time
        print("paper_budget: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
