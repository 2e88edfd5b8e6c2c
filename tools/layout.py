"""`spikeloop layout --config PRESET_OR_REC --out F.json`: the Foxglove layout that fits a run.

The network decides the panels: one potentials plot per module (V_ctrl, V1,
V2) with a series per neuron, one spike-state panel per module (a row per
neuron, marked while v >= v_peak), the applied currents of V_ctrl as steps,
the controller's solve time, and raw views of diagnostics and events.  Plots
put the simulation time ``time_ms`` of the Potentials on their x axis; the
Currents carry no time_ms, so their plots use the plant ``step``
(``time_ms = step - init.steps`` at dt = 1 ms).  State panels can only run on
message time (Foxglove's timeline).

Given a recording, its config, network and prefix are used; given a preset or
TOML, the network of ``--seed`` under ``--prefix``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from spikeloop.messages import DEFAULT_PREFIX, Keys
from spikeloop.nodes import options

# More series than this in one panel is unreadable and slows Foxglove down: big
# networks show their first neurons, and the panel title says so.
MAX_SERIES = 64
MODULES = (("ctrl", "V_ctrl", "#1f77b4"), ("v1", "V1", "#2ca02c"), ("v2", "V2", "#d62728"))


def _q(key: str, field: str) -> str:
    # Our topics have no leading slash, so Foxglove needs them quoted in a path.
    return f'"{key}".{field}'


def _shown(idx: np.ndarray) -> tuple[np.ndarray, str]:
    from .recording import compact_ranges

    if idx.size <= MAX_SERIES:
        return idx, compact_ranges(idx)
    return idx[:MAX_SERIES], f"first {MAX_SERIES} of {idx.size}: {compact_ranges(idx[:MAX_SERIES])}"


def _plot(title: str, series: list[dict], x_path: str | None, x_label: str, y_label: str, **extra) -> dict:
    cfg: dict[str, Any] = {
        "title": title, "paths": series, "showXAxisLabels": True, "showYAxisLabels": True,
        "showLegend": len(series) <= 16, "legendDisplay": "floating", "showPlotValuesInLegend": False,
        "xAxisLabel": x_label, "yAxisLabel": y_label,
    }
    if x_path is None:
        cfg.update(xAxisVal="timestamp", isSynced=True)
    else:
        cfg.update(xAxisVal="custom", xAxisPath={"value": x_path, "enabled": True}, timeRange="all")
    cfg.update(extra)
    return cfg


def _split(items: list, direction: str) -> Any:
    """A Foxglove mosaic tree giving each item an equal share."""
    if len(items) == 1:
        return items[0]
    half = len(items) // 2
    return {"direction": direction, "first": _split(items[:half], direction), "second": _split(items[half:], direction),
            "splitPercentage": 100 * half / len(items)}


def build(cfg, net, prefix: str) -> dict:
    keys = Keys(prefix)
    v_peak, k0, dt = cfg.neuron.v_peak, cfg.init.steps, cfg.neuron.dt
    time_x = _q(keys.potentials, "time_ms")
    step_label = f"plant step (time_ms = (step - {k0}) x {dt:g} ms)"
    panels: dict[str, dict] = {}
    v_ids, state_ids = [], []
    for attr, name, colour in MODULES:
        idx, shown = _shown(getattr(net, attr))
        pid = f"Plot!v_{attr}"
        panels[pid] = _plot(
            f"membrane potential v of {name} ({shown})",
            [{"value": _q(keys.potentials, f"v[{int(i)}]"), "enabled": True, "label": f"v{int(i)}",
              "xValuePath": time_x, "showLine": True, "lineSize": 1} for i in idx],
            time_x, "simulation time time_ms (ms)", "v (model units, mV)",
            maxYValue=v_peak + 5,
        )
        v_ids.append(pid)
        sid = f"StateTransitions!spikes_{attr}"
        panels[sid] = {
            "title": f"spikes of {name} ({shown}): v >= v_peak = {v_peak:g}",
            "paths": [{"value": _q(keys.potentials, f"v[{int(i)}]"), "label": f"{int(i)}", "enabled": True,
                       "timestampMethod": "receiveTime",
                       "customStates": {"type": "range", "states": [{"value": v_peak, "operator": ">=", "label": "spike", "color": colour}],
                                        "otherwise": {"label": "", "color": "#00000000"}}}
                      for i in idx],
            "isSynced": True, "showPoints": False,
        }
        state_ids.append(sid)
    ctrl = net.ctrl
    # `applied` lists all N neurons during initialisation and V_ctrl (in ctrl
    # order) afterwards: amplitude[j] is neuron j in both only when V_ctrl is 0..m-1.
    in_order = bool(np.array_equal(ctrl, np.arange(ctrl.size)))
    cur_key = keys.applied if in_order else keys.currents
    idx, shown = _shown(np.arange(ctrl.size))
    panels["Plot!currents"] = _plot(
        f"{'applied' if in_order else 'requested'} current I of V_ctrl ({_shown(ctrl)[1]}), {cur_key}",
        [{"value": _q(cur_key, f"amplitude[{int(j)}]"), "enabled": True, "label": f"I{int(ctrl[j])}",
          "xValuePath": _q(cur_key, "step"), "lineInterpolation": "step", "lineSize": 1} for j in idx],
        _q(cur_key, "step"), step_label, "I (model units)",
    )
    panels["Plot!solve"] = _plot(
        "controller solve time per step",
        [{"value": _q(keys.currents, "solve_ms"), "enabled": True, "label": "solve_ms", "xValuePath": _q(keys.currents, "step")}],
        _q(keys.currents, "step"), step_label, "solve time (ms)",
    )
    for pid, key in (("RawMessages!diagnostics", keys.diagnostics), ("RawMessages!events", keys.events)):
        panels[pid] = {"topicPath": f'"{key}"', "diffEnabled": False, "diffMethod": "custom",
                       "diffTopicPath": "", "showFullMessageForDiff": False, "expansion": "all"}
    left = _split([*v_ids, "Plot!currents"], "column")
    middle = _split(state_ids, "column")
    right = _split(["Plot!solve", "RawMessages!diagnostics", "RawMessages!events"], "column")
    return {
        "configById": panels,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": {"direction": "row", "first": left, "second": {"direction": "row", "first": middle, "second": right,
                                                                   "splitPercentage": 50}, "splitPercentage": 50},
    }


def run_of(spec: str, seed: int, overrides: list[str], prefix: str | None):
    """(config, network, prefix) of a recording or of a preset / TOML file."""
    from spikeloop import config as cfgmod
    from spikeloop.network import generate

    if spec.endswith(".mcap"):
        from .recording import open_recording

        meta = open_recording(spec).run()
        return meta.config, meta.network, prefix or meta.prefix
    cfg = cfgmod.load(spec, overrides)
    return cfg, generate(cfg, seed), prefix or DEFAULT_PREFIX


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, metavar="PRESET_OR_REC", help="preset name, TOML file or .mcap recording")
    p.add_argument("--out", required=True, type=Path, metavar="F.json", help="layout file to write")
    p.add_argument("--seed", type=options.seed_arg, default=None, help="network seed for a preset (default 0)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--prefix", default=None, help=f"key prefix (default: the recording's, else {DEFAULT_PREFIX})")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def check_args(args: argparse.Namespace) -> str | None:
    if args.config.endswith(".mcap") and (args.seed is not None or args.overrides):
        return "--seed and --set are for a preset or TOML file: a recording carries its own run's network and config"
    return None


def main(args: argparse.Namespace) -> int:
    from spikeloop.config import ConfigError

    from .outputs import Output, OutputError
    from .recording import RecordingError

    try:
        out = Output(args.out, args.overwrite)
        cfg, net, prefix = run_of(args.config, 0 if args.seed is None else args.seed, args.overrides, args.prefix)
        layout = build(cfg, net, prefix)
    except (ConfigError, RecordingError, OutputError, ValueError) as exc:
        print(f"spikeloop layout: {exc}", file=sys.stderr)
        return 2
    try:
        with out as f:
            f.write((json.dumps(layout, indent=2) + "\n").encode())
    except OutputError as exc:
        print(f"spikeloop layout: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"spikeloop layout: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    print(f"wrote {args.out}: N={net.n}, prefix {prefix}")
    return 0


if __name__ == "__main__":
    from spikeloop.tools.cli import main as cli_main

    sys.exit(cli_main(["layout", *sys.argv[1:]]))
