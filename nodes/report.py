"""`spikeloop report REC.mcap`: Table I, statistics and figures from a recording alone.

The fire counts are recomputed from the recorded potentials with the same
function the plant and ``spikeloop evaluate`` use, not copied from the end
event; the end event's own summary is only compared against them.

``--plots DIR`` writes PNG figures in the manner of the paper's Figs. 2/3:
the network, the control inputs, the membrane potentials per module, a spike
raster and the distribution of the controller's solve times.  If any of them
already exists in DIR, nothing is written unless --overwrite is given.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from spikeloop.anytime import plan_age_stats, render_plan_age
from spikeloop.objective import period_success

from .outputs import Output, OutputError, check
from .recording import Recording, RecordingError, RunMeta, Trajectory, compact_ranges, open_recording

# File name -> (width, height) in pixels: figures are saved at a fixed size
# (no tight bounding box) so callers can rely on it.
DPI = 100
FIGSIZE = {
    "network.png": (6.0, 6.0),
    "inputs.png": (8.0, 4.0),
    "potentials.png": (8.0, 9.0),
    "raster.png": (8.0, 5.0),
    "solve_time.png": (6.0, 4.0),
}
PLOTS = {name: (int(w * DPI), int(h * DPI)) for name, (w, h) in FIGSIZE.items()}
# The paper's colours: V_ctrl blue, V1 green, V2 red.
MODULE_COLOURS = ("tab:blue", "tab:green", "tab:red")
MODULE_NAMES = ("V_ctrl", "V1", "V2")


def analyse(r: Recording) -> dict[str, Any]:
    meta = r.run()
    traj = r.trajectory(meta)
    fires = r.fires(meta, traj)
    cfg, net = meta.config, meta.network
    solve = traj.solve_ms[~np.isnan(traj.solve_ms)]
    end = r.end_summary()
    end_fires = end.get("fires") if end else None
    out: dict[str, Any] = {
        "path": str(r.path),
        "finished": r.finished,
        "complete": traj.complete,
        "missing_steps": traj.missing_potentials,
        "preset": cfg.name,
        "seed": meta.seed,
        "controller": cfg.controller.name,
        "n": net.n,
        "modules": {"ctrl": compact_ranges(net.ctrl), "v1": compact_ranges(net.v1), "v2": compact_ranges(net.v2)},
        "steps": cfg.n_steps,
        "t_s_ms": cfg.task.t_s,
        "t_e_ms": cfg.task.t_e,
        "fires": fires.as_dict(),
        "objective": fires.objective,
        "success": fires.success,
        "solve_ms": _stats(solve),
        # the fraction of schedule periods meeting Table I's criterion, from the potentials
        "periods": period_success(traj.v, cfg, net.v1, net.v2),
        "latency_ms": (end or {}).get("latency_ms"),
        "plan_age": plan_age_stats(r.counters().get("controller", {})),
        "counters": r.counters(),
        "end_event": end,
        # None when the run recorded no end event (e.g. a truncated file)
        "end_event_agrees": None if end_fires is None else end_fires == fires.as_dict(),
        "plots": [],
    }
    return out


def realtime_lines(latency: dict | None, counters: dict[str, dict[str, int]]) -> list[str]:
    """The plant's answer latency, the controller's plan ages, and every node's counters (plan ages folded)."""
    lines = []
    if latency and latency.get("n"):
        lines.append(
            f"answer latency [ms] over {latency['n']} answers (plant: potentials out -> currents in): "
            f"p50 {latency['p50']:.3f}, p90 {latency['p90']:.3f}, p99 {latency['p99']:.3f}, max {latency['max']:.2f}"
        )
    ctl = counters.get("controller", {})
    if any(k.startswith("plan_age.") or k == "unplanned" for k in ctl):
        lines.append(render_plan_age(plan_age_stats(ctl)))
    for node, c in counters.items():
        shown = {k: v for k, v in c.items() if not k.startswith("plan_age.")}
        lines.append(f"counters [{node}]: " + ", ".join(f"{k}={v}" for k, v in shown.items()))
    return lines


def _stats(x: np.ndarray) -> dict[str, Any]:
    if x.size == 0:
        return {"count": 0}
    return {
        "count": int(x.size),
        "mean": float(x.mean()),
        "median": float(np.median(x)),
        "p99": float(np.percentile(x, 99)),
        "max": float(x.max()),
        "total": float(x.sum()),
    }


def render(a: dict[str, Any]) -> str:
    f = a["fires"]
    t_s, t_e = a["t_s_ms"], a["t_e_ms"]
    if abs(t_e - 2 * t_s) < 1e-9:
        cols = (f"0 <= t < {t_s:g} ms", f"{t_s:g} <= t <= {t_e:g} ms")
    else:
        cols = ("I1 (V1 targeted)", "I2 (V2 targeted)")
    mods = a["modules"]
    w0 = max(len(mods["v1"]), len(mods["v2"]), len("Neuron No.")) + 2
    w1, w2 = max(len(cols[0]), 6) + 2, max(len(cols[1]), 6) + 2
    lines = [
        f"{a['path']}: preset {a['preset']}, N={a['n']}, seed {a['seed']}, controller {a['controller']}"
        + ("" if a["complete"] else f"  [INCOMPLETE: {len(a['missing_steps'])} steps missing]"),
        "",
        "Numbers of fires in each of the modules (Table I)",
        f"{'Neuron No.':<{w0}}|{cols[0]:^{w1}}|{cols[1]:^{w2}}",
        "-" * (w0 + w1 + w2 + 2),
        f"{mods['v1']:<{w0}}|{f['v1_i1']:^{w1}}|{f['v1_i2']:^{w2}}",
        f"{mods['v2']:<{w0}}|{f['v2_i1']:^{w1}}|{f['v2_i2']:^{w2}}",
        "",
        f"objective {a['objective']}, success {'yes' if a['success'] else 'no'}",
    ]
    s = a["solve_ms"]
    if s["count"]:
        lines.append(
            f"solve time per step: mean {s['mean']:.3f} ms, median {s['median']:.3f} ms, "
            f"p99 {s['p99']:.3f} ms, max {s['max']:.3f} ms over {s['count']} steps"
        )
    per = a["periods"]
    if per["n"] > 1:
        lines.append(f"period success: {per['success']}/{per['n']} schedule periods ({100 * per['rate']:.1f} %)")
    lines += realtime_lines(a["latency_ms"], a["counters"])
    if a["end_event_agrees"] is False:
        lines.append(f"WARNING: the end event reports fires {a['end_event'].get('fires')}, the potentials give {f}")
    for p in a["plots"]:
        lines.append(f"wrote {p}")
    return "\n".join(lines)


# --- figures --------------------------------------------------------------------


def _figure(name: str):
    import matplotlib.pyplot as plt

    return plt.figure(figsize=FIGSIZE[name], dpi=DPI)


def _save(fig, out: Path, name: str) -> str:
    import matplotlib.pyplot as plt

    path = out / name
    try:
        # plots() refused existing figures up front (or was told to replace
        # them); the temporary file keeps a half-drawn one from taking the name
        with Output(path, overwrite=True) as f:
            fig.savefig(f, dpi=DPI, format="png")
    finally:
        plt.close(fig)
    return str(path)


def _layout(meta: RunMeta) -> np.ndarray:
    """Node positions: each module on its own small circle, the three spread on a big one."""
    net = meta.network
    pos = np.zeros((net.n, 2))
    for m, idx in enumerate((net.ctrl, net.v1, net.v2)):
        centre = 2.2 * np.array([np.cos(np.pi / 2 + m * 2 * np.pi / 3), np.sin(np.pi / 2 + m * 2 * np.pi / 3)])
        angles = np.pi / 2 + 2 * np.pi * np.arange(idx.size) / max(idx.size, 1)
        radius = 0.4 + 0.08 * np.sqrt(idx.size)
        pos[idx] = centre + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return pos


def plot_network(meta: RunMeta, out: Path) -> str:
    net = meta.network
    fig = _figure("network.png")
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.92))
    pos = _layout(meta)
    for j, i in zip(net.src, net.dst):
        inh = net.inhibitory[j]
        ax.annotate(
            "", xy=pos[i], xytext=pos[j],
            arrowprops=dict(arrowstyle="-|>", color="0.3" if not inh else "tab:purple", lw=0.6, alpha=0.5,
                            linestyle="--" if inh else "-", shrinkA=7, shrinkB=7),
        )
    labelled = net.n <= 60
    for m, idx in enumerate((net.ctrl, net.v1, net.v2)):
        exc = idx[~net.inhibitory[idx]]
        inh = idx[net.inhibitory[idx]]
        size = 220 if labelled else 20
        ax.scatter(pos[exc, 0], pos[exc, 1], s=size, c=MODULE_COLOURS[m], edgecolors="k", zorder=3,
                   label=f"{MODULE_NAMES[m]} ({compact_ranges(idx)})")
        ax.scatter(pos[inh, 0], pos[inh, 1], s=size, c=MODULE_COLOURS[m], edgecolors="k", marker="s", zorder=3,
                   linewidths=1.8)
    if labelled:
        for i in range(net.n):
            ax.text(pos[i, 0], pos[i, 1], str(i), ha="center", va="center", fontsize=7, color="w", zorder=4)
    ax.scatter([], [], marker="s", c="w", edgecolors="k", label="inhibitory")
    ax.legend(loc="upper left", fontsize=7, frameon=False)
    ax.set_title(f"network: N={net.n}, {net.n_edges} edges (dashed: inhibitory)", fontsize=9)
    ax.set_aspect("equal")
    ax.axis("off")
    return _save(fig, out, "network.png")


def _control_time(meta: RunMeta, rows: int) -> np.ndarray:
    return np.arange(rows) * meta.config.neuron.dt


def _mark_switch(ax, meta: RunMeta) -> None:
    t_s, t_e = meta.config.task.t_s, meta.config.task.t_e
    for t in np.arange(t_s, t_e, t_s):
        ax.axvline(t, color="k", ls=":", lw=1)


def plot_inputs(meta: RunMeta, traj: Trajectory, out: Path) -> str:
    fig = _figure("inputs.png")
    ax = fig.add_subplot(111)
    t = _control_time(meta, traj.applied.shape[0])
    import matplotlib

    ctrl = meta.network.ctrl
    cmap = matplotlib.colormaps["tab10"]
    for c, i in enumerate(ctrl):
        ax.step(t, traj.applied[:, c], where="post", color=cmap(c % 10), lw=1.2,
                label=f"neuron {i}" if ctrl.size <= 12 else None)
    _mark_switch(ax, meta)
    ax.set_xlabel("time (ms)")
    ax.set_ylabel("I_ctrl")
    ax.set_title("control inputs to neurons in V_ctrl (applied)", fontsize=10)
    if ctrl.size <= 12:
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return _save(fig, out, "inputs.png")


def plot_potentials(meta: RunMeta, traj: Trajectory, out: Path) -> str:
    fig = _figure("potentials.png")
    net = meta.network
    t = _control_time(meta, traj.v.shape[0])
    axes = fig.subplots(3, 1, sharex=True)
    for m, (ax, idx) in enumerate(zip(axes, (net.ctrl, net.v1, net.v2))):
        for i in idx:
            ax.plot(t, traj.v[:, i], lw=0.9, alpha=0.8, color=MODULE_COLOURS[m])
        ax.axhline(meta.config.neuron.v_peak, color="0.5", lw=0.6)
        _mark_switch(ax, meta)
        ax.set_ylabel("v (mV)")
        ax.set_title(f"membrane potentials of {MODULE_NAMES[m]} ({compact_ranges(idx)})", fontsize=9)
    axes[-1].set_xlabel("time (ms)")
    fig.tight_layout()
    return _save(fig, out, "potentials.png")


def plot_raster(meta: RunMeta, traj: Trajectory, out: Path) -> str:
    fig = _figure("raster.png")
    ax = fig.add_subplot(111)
    net = meta.network
    with np.errstate(invalid="ignore"):
        fired = traj.v >= meta.config.neuron.v_peak
    k, i = np.nonzero(fired)
    mod = net.module_of[i]
    for m in range(3):
        sel = mod == m
        ax.scatter(k[sel] * meta.config.neuron.dt, i[sel], marker="|", s=60, color=MODULE_COLOURS[m],
                   label=MODULE_NAMES[m])
    _mark_switch(ax, meta)
    ax.set_xlim(-0.5, meta.config.task.t_e + 0.5)
    ax.set_ylim(-0.5, net.n - 0.5)
    ax.set_xlabel("time (ms)  (dotted: switching time T_s)")
    ax.set_ylabel("neuron")
    ax.set_title("spike raster (v >= v_peak)", fontsize=10)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return _save(fig, out, "raster.png")


def plot_solve_time(traj: Trajectory, out: Path) -> str:
    fig = _figure("solve_time.png")
    ax = fig.add_subplot(111)
    x = traj.solve_ms[~np.isnan(traj.solve_ms)]
    if x.size:
        ax.hist(x, bins=min(40, max(5, x.size // 2)), color="tab:blue", alpha=0.8)
        ax.axvline(np.median(x), color="k", ls="--", lw=1, label=f"median {np.median(x):.3g} ms")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no controller currents recorded", ha="center", transform=ax.transAxes)
    ax.set_xlabel("solve time per control step (ms)")
    ax.set_ylabel("steps")
    fig.tight_layout()
    return _save(fig, out, "solve_time.png")


def plots(r: Recording, out: Path, overwrite: bool = False) -> list[str]:
    """Write every figure into ``out``; OutputError (before any is written) if one exists and not ``overwrite``."""
    import matplotlib

    for name in FIGSIZE:
        check(out / name, overwrite)
    matplotlib.use("Agg")
    meta = r.run()
    traj = r.trajectory(meta)
    return [
        plot_network(meta, out),
        plot_inputs(meta, traj, out),
        plot_potentials(meta, traj, out),
        plot_raster(meta, traj, out),
        plot_solve_time(traj, out),
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="spikeloop report", description=__doc__.splitlines()[0])
    p.add_argument("recording", help="an MCAP file written by spikeloop recorder")
    p.add_argument("--plots", metavar="DIR", default=None, help="write PNG figures into DIR")
    p.add_argument("--overwrite", action="store_true", help="replace figures already in DIR (default: refuse)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    args = p.parse_args(argv)
    try:
        r = open_recording(args.recording)
        a = analyse(r)
        if args.plots:
            a["plots"] = plots(r, Path(args.plots), args.overwrite)
    except (OutputError, RecordingError) as exc:
        print(f"spikeloop report: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(a, indent=2) if args.json else render(a))
    return 0


if __name__ == "__main__":
    sys.exit(main())
