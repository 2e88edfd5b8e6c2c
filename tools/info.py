"""`spikeloop info REC.mcap`: what a recording holds.

Duration, steps, every topic with its message count, rate and schema, the
run's configuration in brief, the last real-time counters of each node, and
whether the file was finished or is truncated (a recorder that was killed).

The messages are streamed (one pass for the topic counts, one for the steps,
one each for the counters and the end event): memory holds the set of recorded
step numbers and the file's metadata, not its messages.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from spikeloop.messages import Keys, Potentials

from spikeloop import executor
from spikeloop.anytime import plan_age_stats

from .recording import RecordingError, open_recording, truncation
from .report import realtime_lines


def summarize(path: str) -> dict[str, Any]:
    r = open_recording(path)
    topics = {}
    for name, t in sorted(r.topics().items()):
        span = (t["last_ns"] - t["first_ns"]) / 1e9 if t["count"] > 1 else 0.0
        topics[name] = {
            "count": t["count"],
            "schema": t["schema"],
            "encoding": t["encoding"],
            # intervals per second: n samples span n - 1 intervals
            "rate_hz": (t["count"] - 1) / span if span > 0 else None,
        }
    out: dict[str, Any] = {
        "path": str(r.path),
        "finished": r.finished,
        "size_bytes": r.size,
        "lost_bytes": r.lost_bytes,
        "stopped": r.stopped,
        "library": r.header.library if r.header else None,
        "messages": r.message_count,
        "duration_s": r.duration_ns / 1e9,
        "start_ns": r.start_ns,
        "topics": topics,
        "metadata": sorted(r.metadata),
        "attachments": sorted(r.attachments),
    }
    try:
        meta = r.run()
    except RecordingError as exc:
        out["run"] = None
        out["run_error"] = str(exc)
        return out
    cfg, net = meta.config, meta.network
    private = cfg.plant.private  # its network, neurons and seed were withheld: say so, not their placeholders
    out["run"] = {
        "private": private,
        "preset": cfg.name,
        "n": net.n,
        "ctrl": len(net.ctrl),
        "v1": len(net.v1),
        "v2": len(net.v2),
        "edges": None if private else net.n_edges,
        "seed": None if private else meta.seed,
        "prefix": meta.prefix,
        "fingerprint": meta.fingerprint,
        "version": meta.version,
        "run_id": meta.run_id,
        "started_at": meta.started_at,
        "controller": cfg.controller.name,
        "synapse": None if private else cfg.synapse.model,
        "clock": cfg.clock.mode if cfg.clock.mode == "lockstep" else f"{cfg.clock.mode} x{cfg.clock.speed:g}",
        "t_s_ms": cfg.task.t_s,
        "t_e_ms": cfg.task.t_e,
        "dt_ms": cfg.neuron.dt,
        "inputs": [cfg.controller.u_min, cfg.controller.u_max],
        "source": meta.source,
    }
    steps = sorted({int(m.step) for _, m in r.iter_decoded(Keys(meta.prefix).potentials, Potentials)})
    k0 = cfg.init.steps
    control = [s - k0 for s in steps if s >= k0]
    out["steps"] = {
        "first": steps[0] if steps else None,
        "last": steps[-1] if steps else None,
        "init": sum(1 for s in steps if s < k0),
        # inputs are computed for k = 0 .. n_steps-1; the potentials of k = n_steps close the run
        "control": sum(1 for k in control if k < cfg.n_steps),
        "expected_control": cfg.n_steps,
        "missing": sorted(set(range(cfg.n_steps + 1)) - set(control)),
    }
    out["run_ids"] = r.run_ids
    out["mixed_runs"] = r.mixed_runs()
    out["counters"] = r.counters()
    out["plan_age"] = plan_age_stats(out["counters"].get("controller", {}))
    out["end"] = r.end_summary()
    return out


def render(s: dict[str, Any]) -> str:
    lines = [f"{s['path']}: {s['size_bytes']} bytes, {s['messages']} messages over {s['duration_s']:.3f} s"]
    if s["finished"]:
        lines.append("file: finished (indexed)")
    else:
        lines.append(f"file: {truncation(s['stopped'], s['lost_bytes'])} - `spikeloop recover` rewrites it")
    if s.get("mixed_runs"):
        lines.append(f"file: {s['mixed_runs']}: its numbers mix those runs")
    run = s.get("run")
    if run:
        if run.get("private"):
            lines.append(
                f"run: PRIVATE plant (network, neuron parameters and seed withheld), N={run['n']} (ctrl {run['ctrl']} / "
                f"V1 {run['v1']} / V2 {run['v2']}), controller {run['controller']}, clock {run['clock']}"
            )
        else:
            lines.append(
                f"run: preset {run['preset']}, N={run['n']} (ctrl {run['ctrl']} / V1 {run['v1']} / V2 {run['v2']}, "
                f"{run['edges']} edges), seed {run['seed']}, controller {run['controller']}, "
                f"clock {run['clock']}, synapse {run['synapse']}"
            )
        lines.append(
            f"     T_s {run['t_s_ms']:g} ms, T_e {run['t_e_ms']:g} ms, dt {run['dt_ms']:g} ms, "
            f"input bounds [{run['inputs'][0]:g}, {run['inputs'][1]:g}] (controller.u_min, u_max), "
            f"prefix {run['prefix']}, fingerprint {run['fingerprint']}, version {run['version']}"
            + (f", run {run['run_id']}" if run.get("run_id") else "")
        )
        st = s["steps"]
        missing = st["missing"]
        span = "none recorded" if st["first"] is None else f"{st['first']}..{st['last']}"
        lines.append(
            f"steps: {span} ({st['init']} init, {st['control']}/{st['expected_control']} control)"
            + (f", missing k={_short(missing)}" if missing else "")
        )
    else:
        lines.append(f"run: unknown ({s.get('run_error')})")
    lines.append("topics:")
    width = max((len(t) for t in s["topics"]), default=10)
    for name, t in s["topics"].items():
        rate = f"{t['rate_hz']:9.1f} Hz" if t["rate_hz"] else "        - "
        lines.append(f"  {name:<{width}}  {t['count']:7d}  {rate}  {t['schema'] or t['encoding']}")
    end = s.get("end") or {}
    per = end.get("periods") or {}
    if per.get("n", 0) > 1:
        lines.append(f"period success: {per['success']}/{per['n']} schedule periods ({100 * per['rate']:.1f} %)")
    lines += executor.render(end)
    lines += realtime_lines(end.get("latency_ms"), s.get("counters") or {})
    if s.get("end"):
        lines.append(f"end: {json.dumps(s['end'], sort_keys=True)}")
    return "\n".join(lines)


def _short(values: list[int]) -> str:
    return ",".join(map(str, values[:10])) + (f",... ({len(values)})" if len(values) > 10 else "")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="an MCAP file written by spikeloop recorder")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def main(args: argparse.Namespace) -> int:
    try:
        s = summarize(args.recording)
    except RecordingError as exc:
        print(f"spikeloop info: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(s, indent=2) if args.json else render(s))
    return 0


if __name__ == "__main__":
    from spikeloop.tools.cli import main as cli_main

    sys.exit(cli_main(["info", *sys.argv[1:]]))
