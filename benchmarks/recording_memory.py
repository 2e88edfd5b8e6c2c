"""Peak memory of `spikeloop report` against the length of the recording it reads.

Synthetic recordings of a scale-10k run (N = 10,000: Potentials of 10,000
float64 per step, the controller's Currents and the plant's applied Currents
over the 3,334 V_ctrl neurons, the initialisation, Diagnostics and the start
and end events) are written with the recorder's own writer
(``nodes.recorder.RecordingWriter``) for 0.5, 1 and 2 s of simulation (500 / 1,000 /
2,000 control steps; about 40 / 80 / 160 MB).  Each is reported by
``spikeloop report FILE --json`` in a fresh subprocess, whose peak RSS is
``getrusage(RUSAGE_CHILDREN).ru_maxrss`` of a small Python process that does
nothing but start it and wait.  That go-between matters: Linux carries the
peak RSS of the process that forks into the child's across exec, so a report
started straight from this (larger, writing) process would be charged with
this process's memory.  The baseline, in the same run and on the same files, is the
in-memory read the report used before it streamed: every record held
(``RecordingReader.records``), then the whole trajectory.

``spikeloop info FILE --json`` is measured the same way.

Printed: peak RSS against file size for each, the ratio largest / smallest,
and the slope in MB of RSS per MB of file (a least-squares line).  Streamed,
the slope should be about 0 and the ratio about 1; in memory, the slope is
about 2 (the records, then the potentials again as a float array).
The end event carries the fire counts computed while writing, so each row
also says whether the report's Table I agrees with them.

    python -m spikeloop.benchmarks.recording_memory [--quick] [--json]

``--quick``: N = 1,000 (scale-1k) for 0.05 / 0.1 / 0.2 s, in seconds.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from spikeloop import __version__, config
from spikeloop.messages import Currents, Diagnostics, Event, Keys, Potentials, RunInfo, encode, zenoh_encoding
from spikeloop.network import generate
from spikeloop.objective import FireCounter
from spikeloop.nodes.options import Parser

FULL = {"preset": "scale-10k", "seconds": (0.5, 1.0, 2.0)}
QUICK = {"preset": "scale-1k", "seconds": (0.05, 0.1, 0.2)}
# Of every neuron, this share is above v_peak at a step (a fire).
FIRE_RATE = 0.02
STEP_NS = 1_000_000

# The baseline: the reader's in-memory path, with the report's imports.
IN_MEMORY = """
import sys
from spikeloop.tools import report
from spikeloop.tools.recording import open_recording
r = open_recording(sys.argv[1])
records = r.records
traj = r.trajectory()
print(r.fires(traj=traj))
"""


def write(path: Path, preset: str, seconds: float, seed: int = 0) -> dict:
    """A synthetic run of ``seconds`` of simulation, written as the recorder writes it."""
    from spikeloop.nodes.recorder import RecordingWriter

    cfg = config.load(preset, [f"task.t_e={seconds * 1000:g}"])
    net = generate(cfg, seed)
    k = Keys("bench/recording")
    rng = np.random.default_rng(seed)
    info = RunInfo(cfg.to_json(), json.dumps(net.to_dict(), sort_keys=True), net.fingerprint(), seed, __version__)
    enc = {cls: str(zenoh_encoding(cls)) for cls in (Potentials, Currents, Diagnostics, Event, RunInfo)}
    rec = RecordingWriter(path, overwrite=True)
    clock = [1_700_000_000_000_000_000]

    def put(topic: str, msg) -> None:
        clock[0] += STEP_NS // 4
        rec.add(topic, enc[type(msg)], encode(msg), clock[0], clock[0] - 50_000)

    def potentials(step: int) -> np.ndarray:
        v = rng.normal(-65.0, 8.0, net.n)
        v[rng.random(net.n) < FIRE_RATE] = cfg.neuron.v_peak + 5.0
        put(k.potentials, Potentials(step, (step - k0) * cfg.neuron.dt, v))
        return v

    k0, ns = cfg.init.steps, cfg.n_steps
    rec.run_info(info, k.prefix)
    put(k.runinfo, info)
    put(k.events, Event(0, -k0 * cfg.neuron.dt, "plant", "start", ""))
    everyone = np.arange(net.n, dtype=np.uint32)
    for s in range(k0):
        potentials(s)
        put(k.applied, Currents(s, everyone, rng.uniform(0.0, cfg.init.amplitude, net.n), 0.0))
    fires = FireCounter(cfg, net.v1, net.v2)
    ctrl = net.ctrl.astype(np.uint32)
    cc = cfg.controller
    for step in range(ns):
        fires.add(step, potentials(k0 + step))
        # a plan of bang-bang inputs, as the controller's bounds make most of them
        u = np.where(rng.random(ctrl.size) < 0.5, cc.u_max, cc.u_min)
        put(k.currents, Currents(k0 + step, ctrl, u, 1.0 + 0.001 * step))
        put(k.applied, Currents(k0 + step, ctrl, u, 0.0))
        if step % 100 == 99:
            put(k.diagnostics, Diagnostics(k0 + step + 1, (step + 1) * cfg.neuron.dt, "plant",
                                           ["late", "missing"], np.zeros(2, np.uint64)))
        rec.maybe_flush()
    fires.add(ns, potentials(k0 + ns))
    put(k.events, Event(k0 + ns, ns * cfg.neuron.dt, "plant", "end",
                        json.dumps({"fires": fires.fires.as_dict(), "steps": ns})))
    if not rec.finish(lambda m: None):
        raise RuntimeError(f"the recorder's writer did not finish {path}")
    return {"steps": ns, "n": net.n, "fires": fires.fires.as_dict()}


# Starts argv[2:] with stdout into argv[1], waits, prints the child's peak RSS (KiB on Linux), wall s, status.
_MEASURE = """
import resource, subprocess, sys, time
t0 = time.perf_counter()
with open(sys.argv[1], "w") as f:
    rc = subprocess.run(sys.argv[2:], stdout=f, stderr=subprocess.STDOUT).returncode
print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, time.perf_counter() - t0, rc)
"""


def peak_rss(argv: list[str], out: Path) -> tuple[float, float, int]:
    """(peak RSS in MB, wall s, exit status) of ``argv`` in one fresh subprocess, its stdout into ``out``."""
    got = subprocess.run([sys.executable, "-c", _MEASURE, str(out), *argv], capture_output=True, text=True, check=True)
    kib, wall, rc = got.stdout.split()
    return int(kib) / 1024.0, float(wall), int(rc)


def _fit(rows: list[dict], key: str) -> dict:
    size = np.array([r["size_mb"] for r in rows])
    rss = np.array([r[key] for r in rows])
    slope = float(np.polyfit(size, rss, 1)[0]) if len(rows) > 1 else None
    return {"ratio_largest_smallest": float(rss[-1] / rss[0]), "slope_mb_per_mb": slope}


def bench(quick: bool = False, baseline: bool = True, log=lambda m: None, workdir: Path | None = None) -> dict:
    plan = QUICK if quick else FULL
    rows = []
    with tempfile.TemporaryDirectory(prefix="spikeloop-recmem-", dir=workdir) as d:
        for seconds in plan["seconds"]:
            path = Path(d) / f"run-{seconds:g}s.mcap"
            log(f"recording: writing {seconds:g} s of {plan['preset']}")
            made = write(path, plan["preset"], seconds)
            size_mb = path.stat().st_size / 1e6
            log(f"recording: {path.name} {size_mb:.1f} MB; spikeloop report")
            text = Path(d) / "report.json"
            rss, wall, rc = peak_rss([sys.executable, "-m", "spikeloop", "report", str(path), "--json"], text)
            if rc != 0:
                raise RuntimeError(f"spikeloop report {path.name} exited {rc}: {text.read_text()[-500:]}")
            out = json.loads(text.read_text())
            row = {
                "seconds": seconds, "steps": made["steps"], "n": made["n"], "size_mb": size_mb,
                "report_peak_rss_mb": rss, "report_wall_s": wall,
                "fires_agree": out["fires"] == made["fires"] and out["end_event_agrees"] is True,
            }
            log(f"recording: {path.name}: spikeloop info")
            rss_i, wall_i, rc_i = peak_rss([sys.executable, "-m", "spikeloop", "info", str(path), "--json"], text)
            if rc_i != 0:
                raise RuntimeError(f"spikeloop info {path.name} exited {rc_i}: {text.read_text()[-500:]}")
            row.update(info_peak_rss_mb=rss_i, info_wall_s=wall_i)
            if baseline:
                log(f"recording: {path.name}: the in-memory read (baseline)")
                rss0, wall0, rc0 = peak_rss([sys.executable, "-c", IN_MEMORY, str(path)], text)
                if rc0 != 0:
                    raise RuntimeError(f"in-memory read of {path.name} exited {rc0}: {text.read_text()[-500:]}")
                row.update(in_memory_peak_rss_mb=rss0, in_memory_wall_s=wall0)
            rows.append(row)
            path.unlink()
    result = {"preset": plan["preset"], "rows": rows, "report": _fit(rows, "report_peak_rss_mb"),
              "info": _fit(rows, "info_peak_rss_mb")}
    if baseline:
        result["in_memory"] = _fit(rows, "in_memory_peak_rss_mb")
    return result


def format_result(r: dict) -> str:
    lines = [f"recording memory, {r['preset']} (N = {r['rows'][0]['n']}): peak RSS of one process against file size"]
    base = "in_memory" in r
    lines.append(f"  {'simulated':>9} {'steps':>6} {'file MB':>8} {'report MB':>10} {'report s':>9} {'info MB':>8}"
                 + (f" {'in-memory MB':>13} {'in-memory s':>12}" if base else "") + "  Table I")
    for x in r["rows"]:
        lines.append(
            f"  {x['seconds']:>8g}s {x['steps']:>6} {x['size_mb']:>8.1f} {x['report_peak_rss_mb']:>10.1f} "
            f"{x['report_wall_s']:>9.2f} {x['info_peak_rss_mb']:>8.1f}"
            + (f" {x['in_memory_peak_rss_mb']:>13.1f} {x['in_memory_wall_s']:>12.2f}" if base else "")
            + f"  {'agrees' if x['fires_agree'] else 'DIFFERS'}"
        )

    def fit(name: str, f: dict) -> str:
        slope = "-" if f["slope_mb_per_mb"] is None else f"{f['slope_mb_per_mb']:.3f}"
        return f"  {name}: RSS largest / smallest {f['ratio_largest_smallest']:.2f}, slope {slope} MB per MB of file"

    lines.append(fit("spikeloop report (streamed)", r["report"]))
    lines.append(fit("spikeloop info (streamed)", r["info"]))
    if base:
        lines.append(fit("in-memory read (baseline)", r["in_memory"]))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="N = 1,000 for 0.05 / 0.1 / 0.2 s")
    ap.add_argument("--no-baseline", action="store_true", help="skip the in-memory read")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    r = bench(args.quick, not args.no_baseline, log=lambda m: print(f"[bench] {m}", file=sys.stderr, flush=True))
    print(json.dumps(r, indent=2) if args.json else format_result(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
