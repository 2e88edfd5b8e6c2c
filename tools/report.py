"""`spikeloop report REC.mcap`: Table I, statistics and figures from a recording alone.

The fire counts are recomputed from the recorded potentials with the same
function the plant and ``spikeloop evaluate`` use, not copied from the end
event; the end event's own summary is only compared against them.

``--plots DIR`` writes figures in the manner of the paper's Figs. 2/3 (PNG,
SVG with ``--format``): the network with its excitatory and inhibitory
synapses, the applied currents as steps, the membrane potentials per module
clipped at v_peak with the spikes marked, a spike raster coloured by module
with T_s marked, the controller's solve times and, for runs of several
schedule periods, the success of each period.  If any of them already exists
in DIR, nothing is written unless --overwrite is given.

Memory.  Table I and the statistics are accumulated in one streamed pass
(:meth:`RecordingReader.stats`): no potential is kept, so a report of a long
N = 10,000 run needs about what one of N = 15 does (``spikeloop bench --only
recording`` measures it).  The figures hold what they draw
(:class:`FigureData`, one more streamed pass): the traces of at most
MAX_TRACES neurons per module and of as many V_ctrl inputs (evenly spaced over
a larger module: beyond a few dozen overlaid lines a figure shows a band, not
neurons), every spike as (step, neuron), and per-step fire counts and solve
times.  Their memory grows with the run's length only by those per-step rows.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from spikeloop import executor
from spikeloop.anytime import plan_age_stats, render_plan_age
from spikeloop.messages import Currents, Keys, Potentials
from spikeloop.objective import Fires, margins_text

from .outputs import Output, OutputError, check
from .recording import RecordingError, RecordingReader, RunMeta, StepFilter, Trajectory, compact_ranges, open_recording

# File name -> (width, height) in pixels: figures are saved at a fixed size
# (no tight bounding box) so callers can rely on it.
DPI = 100
FIGSIZE = {
    "network": (6.0, 6.0),
    "inputs": (8.0, 6.0),
    "potentials": (8.0, 9.0),
    "raster": (8.0, 5.0),
    "solve_time": (6.0, 4.0),
    # drawn only for runs of more than one schedule period (--t-end > 2 T_s)
    "success": (8.0, 5.0),
}
LONG_RUN_ONLY = ("success",)
# PNG file name -> (width, height) in pixels of every run's figures; long runs add LONG_RUN_PLOTS.
_PX = {f"{name}.png": (int(w * DPI), int(h * DPI)) for name, (w, h) in FIGSIZE.items()}
PLOTS = {k: v for k, v in _PX.items() if k[:-4] not in LONG_RUN_ONLY}
LONG_RUN_PLOTS = {k: v for k, v in _PX.items() if k[:-4] in LONG_RUN_ONLY}
# The paper's colours: V_ctrl blue, V1 green, V2 red.
MODULE_COLOURS = ("tab:blue", "tab:green", "tab:red")
MODULE_NAMES = ("V_ctrl", "V1", "V2")


def analyse(r: RecordingReader) -> dict[str, Any]:
    meta = r.run()
    st = r.stats(meta)
    fires = st.fires
    cfg, net = meta.config, meta.network
    solve = st.solve_ms[~np.isnan(st.solve_ms)]
    end = st.end
    end_fires = end.get("fires") if end else None
    out: dict[str, Any] = {
        "path": str(r.path),
        "finished": r.finished,
        "complete": st.complete,
        "run_id": meta.run_id,
        "mixed_runs": r.mixed_runs(),
        "missing_steps": st.missing_potentials,
        "preset": cfg.name,
        "private": cfg.plant.private,
        "seed": None if cfg.plant.private else meta.seed,
        # the recorded potentials carry the plant's measurement noise; its own fire counts do not
        "measurement_noise": bool(cfg.noise.v_std) and not cfg.plant.private,
        "controller": cfg.controller.name,
        "n": net.n,
        "modules": {"ctrl": compact_ranges(net.ctrl), "v1": compact_ranges(net.v1), "v2": compact_ranges(net.v2)},
        "steps": cfg.n_steps,
        "t_s_ms": cfg.task.t_s,
        "t_e_ms": cfg.task.t_e,
        "fires": fires.as_dict(),
        "objective": fires.objective,
        "margins": dict(zip(("i1", "i2"), fires.margins)),
        "success": fires.success,
        "solve_ms": _stats(solve),
        # the bounds the plant enforces, and what the controller asked for within them
        "inputs": {"u_min": cfg.controller.u_min, "u_max": cfg.controller.u_max,
                   "requested": None if st.input_range is None else list(st.input_range)},
        # the fraction of schedule periods meeting Table I's criterion, from the potentials
        "periods": st.periods,
        "latency_ms": (end or {}).get("latency_ms"),
        # the plant's executor (clock.executor = "plant"): plan lead, plan age, step work
        **{k: (end or {}).get(k) for k in ("executor", "plan_lead_steps", "plan_age_steps", "step_busy_ms")},
        "plan_age": plan_age_stats(st.counters.get("controller", {})),
        "counters": st.counters,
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
        lines.append(f"counters [{node}]: " + (", ".join(f"{k}={v}" for k, v in shown.items()) or "none"))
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


def inputs_text(inputs: dict[str, Any]) -> str:
    """The input bounds of a run (controller.u_min, u_max) and the range of the currents requested in it."""
    text = f"inputs: the plant's bounds [{inputs['u_min']:g}, {inputs['u_max']:g}] (controller.u_min, u_max)"
    req = inputs.get("requested")
    return text + (f", requested [{req[0]:g}, {req[1]:g}]" if req else ", no currents requested on record")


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
        (f"{a['path']}: PRIVATE plant (network, neurons and seed withheld), N={a['n']}, controller {a['controller']}"
         if a.get("private") else f"{a['path']}: preset {a['preset']}, N={a['n']}, seed {a['seed']}, controller {a['controller']}")
        + ("" if a["complete"] else f"  [INCOMPLETE: {len(a['missing_steps'])} steps missing]"),
        *([f"{a['mixed_runs']}: the numbers below mix those runs"] if a.get("mixed_runs") else []),
        "",
        "Numbers of fires in each of the modules (Table I)",
        f"{'Neuron No.':<{w0}}|{cols[0]:^{w1}}|{cols[1]:^{w2}}",
        "-" * (w0 + w1 + w2 + 2),
        f"{mods['v1']:<{w0}}|{f['v1_i1']:^{w1}}|{f['v1_i2']:^{w2}}",
        f"{mods['v2']:<{w0}}|{f['v2_i1']:^{w1}}|{f['v2_i2']:^{w2}}",
        "",
        f"objective {a['objective']}, success {'yes' if a['success'] else 'no'}",
        margins_text(f, a["preset"]),
    ]
    lines.append(inputs_text(a["inputs"]))
    s = a["solve_ms"]
    if s["count"]:
        lines.append(
            f"solve time per step: mean {s['mean']:.3f} ms, median {s['median']:.3f} ms, "
            f"p99 {s['p99']:.3f} ms, max {s['max']:.3f} ms over {s['count']} steps"
        )
    per = a["periods"]
    if per["n"] > 1:
        lines.append(f"period success: {per['success']}/{per['n']} schedule periods ({100 * per['rate']:.1f} %)")
    lines += executor.render(a)
    lines += realtime_lines(a["latency_ms"], a["counters"])
    if a["end_event_agrees"] is False:
        why = (" (the recorded potentials carry measurement noise, the plant counted its true fires)"
               if a.get("measurement_noise") or a.get("private") else "")
        lines.append(f"WARNING: the end event reports fires {a['end_event'].get('fires')}, the potentials give {f}{why}")
    for p in a["plots"]:
        lines.append(f"wrote {p}")
    return "\n".join(lines)


# --- figures --------------------------------------------------------------------

FORMATS = ("png", "svg")
# The paper's model is dimensionless (Izhikevich's v is "mV-like", the inputs
# have no stated unit): axes say model units rather than pretend to mV and pA.
V_UNIT = "v (model units)"
I_UNIT = "I (model units)"


# Traces drawn per module in the potentials figure, and V_ctrl inputs in the
# inputs figure; a larger module is drawn by this many neurons evenly spaced.
MAX_TRACES = 64


@dataclass
class FigureData:
    """What the figures draw, gathered in one streamed pass (the same step rules as Trajectory).

    ``v`` holds the potentials of the drawn neurons only (``cols``), every
    spike is kept as (row, neuron), and V1/V2 fires are counted per step for
    the per-period figure: no row of N potentials is held.
    """

    k0: int
    shown: tuple[np.ndarray, np.ndarray, np.ndarray]  # the neurons whose traces are drawn, per module
    cols: np.ndarray  # the neuron of each column of v
    v: np.ndarray  # (k0 + n_steps + 1, cols.size): initialisation, then k = 0 .. n_steps; NaN where none
    spike_rows: np.ndarray  # row of v (k0 + k) of every fire (v >= v_peak), every neuron
    spike_neurons: np.ndarray
    applied: np.ndarray  # (n_steps, shown[0].size) the currents applied to the drawn V_ctrl neurons
    module_fires: np.ndarray  # (n_steps + 1, 2) fires of V1 and V2 at control step k
    solve_ms: np.ndarray  # (n_steps,)


def drawn_neurons(idx: np.ndarray, limit: int = MAX_TRACES) -> np.ndarray:
    """All of ``idx`` when it has at most ``limit`` neurons, else ``limit`` of them evenly spaced."""
    idx = np.asarray(idx)
    if idx.size <= limit:
        return idx
    return idx[np.unique(np.linspace(0, idx.size - 1, limit).round().astype(np.int64))]


def figure_data(r: RecordingReader, meta: RunMeta) -> FigureData:
    cfg, net = meta.config, meta.network
    k = Keys(meta.prefix)
    k0, ns, vp = cfg.init.steps, cfg.n_steps, cfg.neuron.v_peak
    shown = tuple(drawn_neurons(idx) for idx in (net.ctrl, net.v1, net.v2))
    cols = np.concatenate(shown).astype(np.int64)
    steps = StepFilter(cfg, net.n)
    v = np.full((k0 + ns + 1, cols.size), np.nan)
    spikes: dict[int, np.ndarray] = {}  # row -> neurons that fired
    applied = np.full((ns, shown[0].size), np.nan)
    taken = {k.currents: np.zeros(ns, dtype=bool), k.applied: np.zeros(ns, dtype=bool)}
    solve = np.full(ns, np.nan)
    mods = np.zeros((ns + 1, 2), dtype=np.int64)
    in_v1, in_v2 = np.zeros(net.n, dtype=bool), np.zeros(net.n, dtype=bool)
    in_v1[net.v1], in_v2[net.v2] = True, True
    for rec, msg in r.iter_decoded([k.potentials, k.currents, k.applied]):
        if rec.topic == k.potentials and isinstance(msg, Potentials):
            at = steps.potential(msg)
            if at is None:
                continue
            row = at[1] if at[0] == "init" else k0 + at[1]
            v[row] = msg.v[cols]
            with np.errstate(invalid="ignore"):
                fired = np.flatnonzero(msg.v >= vp)
            spikes[row] = fired
            if at[0] == "control":
                mods[at[1]] = in_v1[fired].sum(), in_v2[fired].sum()
        elif rec.topic in taken and isinstance(msg, Currents):
            at = steps.currents(msg, taken[rec.topic])
            if at is None or at[0] == "init":
                continue
            if rec.topic == k.currents:
                solve[at[1]] = msg.solve_ms
            else:
                full = np.zeros(net.n)
                full[msg.neurons.astype(np.int64)] = msg.amplitude
                applied[at[1]] = full[shown[0]]
    rows = sorted(spikes)
    spike_rows = np.concatenate([np.full(spikes[x].size, x, dtype=np.int64) for x in rows]) if rows else np.zeros(0, np.int64)
    spike_neurons = np.concatenate([spikes[x] for x in rows]) if rows else np.zeros(0, np.int64)
    return FigureData(k0, shown, cols, v, spike_rows, spike_neurons, applied, mods, solve)


def _phases(meta: RunMeta):
    """(start, end, targeted module) of each schedule phase, in ms of control time."""
    t_s, t_e = meta.config.task.t_s, meta.config.task.t_e
    starts = np.arange(0.0, t_e, t_s)
    return [(a, min(a + t_s, t_e), 1 + i % 2) for i, a in enumerate(starts)]


def _figure(name: str):
    import matplotlib.pyplot as plt

    return plt.figure(figsize=FIGSIZE[name], dpi=DPI)


def _save(fig, out: Path, name: str, formats: tuple[str, ...] = ("png",)) -> list[str]:
    import matplotlib.pyplot as plt

    paths = []
    try:
        for fmt in formats:
            path = out / f"{name}.{fmt}"
            # plots() refused existing figures up front (or was told to replace
            # them); the temporary file keeps a half-drawn one from taking the name
            try:
                with Output(path, overwrite=True) as f:
                    fig.savefig(f, dpi=DPI, format=fmt)
            except OSError as exc:  # a full disk, deep inside the image library
                raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from None
            paths.append(str(path))
    finally:
        plt.close(fig)
    return paths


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


def plot_network(meta: RunMeta, out: Path, formats=("png",)) -> list[str]:
    from matplotlib.lines import Line2D

    net = meta.network
    fig = _figure("network")
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.92))
    pos = _layout(meta)
    labelled = net.n <= 60
    shrink = 7 if labelled else 2
    for j, i in zip(net.src, net.dst):
        inh = net.inhibitory[j]
        ax.annotate(
            "", xy=pos[i], xytext=pos[j],
            arrowprops=dict(arrowstyle="-|>", color="tab:purple" if inh else "0.35", lw=0.7 if inh else 0.6,
                            alpha=0.75 if inh else 0.45, linestyle="--" if inh else "-", shrinkA=shrink, shrinkB=shrink),
        )
    handles = []
    for m, idx in enumerate((net.ctrl, net.v1, net.v2)):
        exc = idx[~net.inhibitory[idx]]
        inh = idx[net.inhibitory[idx]]
        size = 220 if labelled else 20
        ax.scatter(pos[exc, 0], pos[exc, 1], s=size, c=MODULE_COLOURS[m], edgecolors="k", zorder=3)
        ax.scatter(pos[inh, 0], pos[inh, 1], s=size, c=MODULE_COLOURS[m], edgecolors="k", marker="s", zorder=3,
                   linewidths=1.8)
        handles.append(Line2D([], [], ls="", marker="o", mfc=MODULE_COLOURS[m], mec="k",
                              label=f"{MODULE_NAMES[m]} ({compact_ranges(idx)})"))
    if labelled:
        for i in range(net.n):
            ax.text(pos[i, 0], pos[i, 1], str(i), ha="center", va="center", fontsize=7, color="w", zorder=4)
    n_inh = int(net.inhibitory[net.src].sum())
    handles += [
        Line2D([], [], ls="", marker="o", mfc="w", mec="k", label="excitatory neuron"),
        Line2D([], [], ls="", marker="s", mfc="w", mec="k", mew=1.8, label="inhibitory neuron"),
        Line2D([], [], color="0.35", lw=1, label=f"excitatory synapse ({net.n_edges - n_inh}), I_ex = {net.i_ex:g}"),
        Line2D([], [], color="tab:purple", lw=1, ls="--", label=f"inhibitory synapse ({n_inh}), I_in = {net.i_in:g}"),
    ]
    ax.legend(handles=handles, loc="upper left", fontsize=7, frameon=False)
    title = (f"network: N={net.n}, a private plant: its edges were withheld" if meta.config.plant.private
             else f"network: N={net.n}, {net.n_edges} directed edges j -> i")
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal")
    ax.axis("off")
    return _save(fig, out, "network", formats)


def _mark_phases(ax, meta: RunMeta, shade: bool = True, label: bool = False) -> None:
    """T_s (and its repeats) as dotted lines; the targeted module's colour behind each phase.

    One collection per colour and one for the lines, not an artist per phase: a long run has
    thousands of phases (6,000 at --t-end 60000), and an axvspan each took minutes to draw."""
    from matplotlib.collections import LineCollection, PolyCollection

    phases = _phases(meta)
    full = ax.get_xaxis_transform()  # x in ms, y over the whole axes
    if shade:
        for m in sorted({m for _, _, m in phases}):
            boxes = [[(a, 0), (a, 1), (b, 1), (b, 0)] for a, b, mm in phases if mm == m]
            ax.add_collection(PolyCollection(boxes, facecolors=MODULE_COLOURS[m], alpha=0.06, lw=0,
                                             transform=full, zorder=0.5), autolim=False)
    lines = [[(a, 0), (a, 1)] for a, _, _ in phases if a > 0]
    if lines:
        ax.add_collection(LineCollection(lines, colors="k", linestyles=":", lw=1, transform=full), autolim=False)
    if label:
        ax.text(meta.config.task.t_s, 0.015, " T_s", transform=ax.get_xaxis_transform(), va="bottom", fontsize=8)


def plot_inputs(meta: RunMeta, data: FigureData, out: Path, formats=("png",)) -> list[str]:
    fig = _figure("inputs")
    dt = meta.config.neuron.dt
    # One value per step, held for dt: the last step is drawn to its end.
    t = np.arange(data.applied.shape[0] + 1) * dt
    ctrl = meta.network.ctrl
    drawn = data.shown[0]
    cc = meta.config.controller
    # A row per neuron while they stay readable; overlaid beyond that.
    rows = drawn.size if drawn.size <= 12 else 1
    axes = np.atleast_1d(fig.subplots(rows, 1, sharex=True, sharey=True))
    for c, i in enumerate(drawn):
        ax = axes[c if rows > 1 else 0]
        y = np.append(data.applied[:, c], data.applied[-1, c]) if data.applied.shape[0] else np.zeros(1)
        ax.step(t, y, where="post", color=MODULE_COLOURS[0], lw=1.0 if rows > 1 else 0.5, alpha=1.0 if rows > 1 else 0.4)
        if rows > 1:
            ax.fill_between(t, y, step="post", color=MODULE_COLOURS[0], alpha=0.25, lw=0)
            ax.set_ylabel(f"neuron {i}", rotation=0, ha="right", va="center", fontsize=7)
    for r, ax in enumerate(axes):
        _mark_phases(ax, meta, label=r == 0)
        ax.set_ylim(min(cc.u_min, 0.0), cc.u_max * 1.08)
        # 0 ticked, and lined where the bounds straddle it: a held neuron (below 0) reads apart from an undriven one
        ax.set_yticks(sorted({cc.u_min, 0.0, cc.u_max}) if rows > 1 else ax.get_yticks())
        if cc.u_min < 0:
            ax.axhline(0.0, color="0.6", lw=0.5, zorder=0)
        ax.tick_params(labelsize=7)
    axes[0].set_xlim(0, meta.config.task.t_e)
    axes[-1].set_xlabel("time (ms)")
    fig.supylabel(f"{I_UNIT}, per V_ctrl neuron" if rows > 1 else I_UNIT, fontsize=9)
    some = "" if drawn.size == ctrl.size else f"; {drawn.size} of {ctrl.size} drawn"
    fig.suptitle(f"currents applied to V_ctrl ({compact_ranges(ctrl)}{some}), held for each {dt:g} ms step "
                 f"(bounds [{cc.u_min:g}, {cc.u_max:g}])", fontsize=10)
    fig.tight_layout(h_pad=0.2)
    return _save(fig, out, "inputs", formats)


def plot_potentials(meta: RunMeta, data: FigureData, out: Path, formats=("png",)) -> list[str]:
    fig = _figure("potentials")
    net, cfg = meta.network, meta.config
    dt, v_peak = cfg.neuron.dt, cfg.neuron.v_peak
    k0 = data.k0
    # Initialisation included: its random current is what the control starts from.
    t = (np.arange(data.v.shape[0]) - k0) * dt
    col_of = {int(i): c for c, i in enumerate(data.cols)}
    # The Euler map overshoots far above v_peak on the step it fires (hundreds
    # of units): the trace stops at v_peak and the spike is a mark above it.
    clipped = np.minimum(data.v, v_peak)
    dense = data.v.shape[0] > 80
    spike_module = net.module_of[data.spike_neurons]
    axes = fig.subplots(3, 1, sharex=True)
    for m, (ax, idx) in enumerate(zip(axes, (net.ctrl, net.v1, net.v2))):
        drawn = [col_of[int(i)] for i in data.shown[m]]
        for c in drawn:
            ax.plot(t, clipped[:, c], lw=0.7, alpha=0.7, color=MODULE_COLOURS[m],
                    marker=None if dense else ".", ms=2.5)
        # every neuron's spikes are marked, drawn trace or not
        ks = data.spike_rows[spike_module == m]
        ax.plot(t[ks], np.full(ks.size, v_peak + 6), ls="", marker="v", ms=5, color=MODULE_COLOURS[m], mec="k",
                mew=0.4, label=f"spike (v >= v_peak = {v_peak:g}): {ks.size}")
        ax.axhline(v_peak, color="0.5", lw=0.6)
        if k0:
            ax.axvspan(t[0], 0, color="0.85", lw=0)
        _mark_phases(ax, meta, label=m == 0)
        ax.set_ylim(min(-90.0, np.nanmin(clipped[:, drawn]) - 5) if drawn else -90, v_peak + 14)
        ax.set_ylabel(V_UNIT, fontsize=8)
        some = "" if len(drawn) == idx.size else f"; {len(drawn)} of {idx.size} traces drawn"
        ax.set_title(f"membrane potentials of {MODULE_NAMES[m]} ({compact_ranges(idx)}{some})", fontsize=9)
        ax.legend(fontsize=7, loc="lower right")
    if k0:
        axes[0].text(t[0] + 0.3, 0.04, "initialisation\n(random current)", transform=axes[0].get_xaxis_transform(), fontsize=7)
    axes[-1].set_xlim(t[0], t[-1] + dt)
    axes[-1].set_xlabel(f"time (ms); samples every {dt:g} ms (the map is discrete)")
    fig.tight_layout()
    return _save(fig, out, "potentials", formats)


def plot_raster(meta: RunMeta, data: FigureData, out: Path, formats=("png",)) -> list[str]:
    fig = _figure("raster")
    ax = fig.add_subplot(111)
    net = meta.network
    # the control phase: k = 0 .. n_steps
    sel = data.spike_rows >= data.k0
    k, i = data.spike_rows[sel] - data.k0, data.spike_neurons[sel]
    mod = net.module_of[i]
    size = max(8.0, min(80.0, 2400.0 / max(net.n, 1)))
    for m in range(3):
        sel = mod == m
        ax.scatter(k[sel] * meta.config.neuron.dt, i[sel], marker="|", s=size, lw=1.5, color=MODULE_COLOURS[m],
                   label=f"{MODULE_NAMES[m]}: {int(sel.sum())} spikes")
    _mark_phases(ax, meta, label=True)
    # Module boundaries, and each module's name beside its rows.
    ticks, names = [], []
    for m, idx in enumerate((net.ctrl, net.v1, net.v2)):
        if idx.size:
            ax.axhline(idx.max() + 0.5, color="0.7", lw=0.5)
            ticks.append(idx.mean())
            names.append(MODULE_NAMES[m])
    sec = ax.secondary_yaxis("right")
    sec.set_yticks(ticks, names, fontsize=8, rotation=90, va="center")
    ax.set_xlim(-0.5, meta.config.task.t_e + 0.5)
    ax.set_ylim(-0.5, net.n - 0.5)
    ax.set_xlabel("time (ms)  (dotted: switching time T_s; shading: targeted module)")
    ax.set_ylabel("neuron")
    ax.set_title("spike raster (v >= v_peak)", fontsize=10)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.14), ncol=3, frameon=False)
    fig.tight_layout()
    return _save(fig, out, "raster", formats)


def plot_solve_time(data: FigureData | Trajectory, out: Path, formats=("png",)) -> list[str]:
    fig = _figure("solve_time")
    ax = fig.add_subplot(111)
    x = data.solve_ms[~np.isnan(data.solve_ms)]
    if x.size:
        from matplotlib.ticker import MaxNLocator

        bins = min(40, max(5, x.size // 2))
        # The first solve searches a whole period and takes 10-100x a later one:
        # a log axis keeps both visible.
        if x.min() > 0 and x.max() / x.min() > 20:
            bins = np.geomspace(x.min(), x.max(), bins + 1)
            ax.set_xscale("log")
        ax.hist(x, bins=bins, color="tab:blue", alpha=0.8)
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.axvline(np.median(x), color="k", ls="--", lw=1, label=f"median {np.median(x):.3g} ms")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no controller currents recorded", ha="center", transform=ax.transAxes)
    ax.set_xlabel("solve time per control step (ms)")
    ax.set_ylabel("steps")
    fig.tight_layout()
    return _save(fig, out, "solve_time", formats)


def module_fires(meta: RunMeta, data: FigureData | Trajectory) -> np.ndarray:
    """(n_steps + 1, 2): the fires of V1 and V2 at each control step k."""
    if isinstance(data, FigureData):
        return data.module_fires
    cfg, net = meta.config, meta.network
    with np.errstate(invalid="ignore"):
        f = np.nan_to_num(data.v, nan=-np.inf)[: cfg.n_steps + 1] >= cfg.neuron.v_peak
    return np.stack([f[:, net.v1].sum(axis=1), f[:, net.v2].sum(axis=1)], axis=1)


def period_fires(meta: RunMeta, data: FigureData | Trajectory) -> list[Fires]:
    """Table I's fire counts for each schedule period (V1 then V2 targeted, 2 T_s long)."""
    cfg = meta.config
    ks, ne = cfg.switch_step, cfg.n_steps
    c = module_fires(meta, data)
    out = []
    for a in range(0, ne, 2 * ks):
        # The run's last potential v[n_steps] closes the last interval, as in fire_counts.
        b = min(a + 2 * ks, ne)
        i1 = c[a:min(a + ks, b)].sum(axis=0)
        i2 = c[a + ks:b + 1 if b == ne else b].sum(axis=0)
        out.append(Fires(int(i1[0]), int(i1[1]), int(i2[0]), int(i2[1])))
    return out


def plot_success(meta: RunMeta, data: FigureData, out: Path, formats=("png",)) -> list[str]:
    fig = _figure("success")
    ax, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    per = period_fires(meta, data)
    p = np.arange(len(per))
    ok = np.array([x.success for x in per], dtype=bool)
    obj = np.array([x.objective for x in per])
    ax.bar(p, obj, color=np.where(ok, "tab:green", "tab:gray"), width=0.8)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_ylabel("objective of the period")
    ax.set_title(f"per-period result over {len(per)} periods of 2 T_s = {2 * meta.config.task.t_s:g} ms: "
                 f"{int(ok.sum())} successful ({100 * ok.mean():.0f} %)", fontsize=10)
    from matplotlib.patches import Patch

    ax.legend(handles=[Patch(color="tab:green", label="success (Table I criterion)"), Patch(color="tab:gray", label="no success")],
              fontsize=7, loc="upper right")
    ax2.plot(p, np.cumsum(ok) / (p + 1) * 100, color="k", lw=1.2, marker="." if len(per) <= 60 else None)
    ax2.set_ylim(-5, 105)
    ax2.set_ylabel("success so far (%)")
    ax2.set_xlabel("period")
    fig.tight_layout()
    return _save(fig, out, "success", formats)


def plots(r: RecordingReader, out: Path, formats: tuple[str, ...] = ("png",), overwrite: bool = False) -> list[str]:
    """Write every figure into ``out``; OutputError (before any is written) if one exists and not ``overwrite``."""
    import matplotlib

    meta = r.run()
    long_run = len(_phases(meta)) > 2
    for name in FIGSIZE:
        if long_run or name not in LONG_RUN_ONLY:
            for fmt in formats:
                check(out / f"{name}.{fmt}", overwrite)
    matplotlib.use("Agg")
    data = figure_data(r, meta)
    paths = [
        *plot_network(meta, out, formats),
        *plot_inputs(meta, data, out, formats),
        *plot_potentials(meta, data, out, formats),
        *plot_raster(meta, data, out, formats),
        *plot_solve_time(data, out, formats),
    ]
    if long_run:
        paths += plot_success(meta, data, out, formats)
    return paths


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="an MCAP file written by spikeloop recorder")
    p.add_argument("--plots", metavar="DIR", default=None, help="write the figures into DIR")
    p.add_argument("--format", nargs="+", choices=FORMATS, default=None, metavar="FMT",
                   help="figure formats: png, svg or both (default png)")
    p.add_argument("--overwrite", action="store_true", help="replace figures already in DIR (default: refuse)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def check_args(args: argparse.Namespace) -> str | None:
    if args.plots is None and (args.overwrite or args.format is not None):
        return f"{'--overwrite' if args.overwrite else '--format'} is about the figures: it needs --plots DIR"
    return None


def main(args: argparse.Namespace) -> int:
    try:
        r = open_recording(args.recording)
        a = analyse(r)
        if args.plots:
            a["plots"] = plots(r, Path(args.plots), tuple(dict.fromkeys(args.format or ["png"])), args.overwrite)
    except (OutputError, RecordingError) as exc:
        print(f"spikeloop report: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(a, indent=2) if args.json else render(a))
    return 0


if __name__ == "__main__":
    from spikeloop.tools.cli import main as cli_main

    sys.exit(cli_main(["report", *sys.argv[1:]]))
