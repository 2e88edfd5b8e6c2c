"""Soak: one long real-time closed loop through `spikeloop run`, checked for loss and memory growth.

Reports the recorder's continuity (potentials steps lost, i.e. sequence
gaps), the plant's late and missing inputs, and each node's resident memory
(VmRSS from /proc/<pid>/status) shortly after the first step and just before
the end.

    python benchmarks/soak.py --seconds 60 --controller random
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


NODES = ("plant", "controller", "recorder")


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def node_pids(launcher: int) -> dict[str, int]:
    out = {}
    try:
        kids = Path(f"/proc/{launcher}/task/{launcher}/children").read_text().split()
    except OSError:
        return out
    for k in kids:
        try:
            cmd = Path(f"/proc/{k}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        for n in NODES:
            if f"spikeloop.nodes.{n} " in cmd + " ":
                out[n] = int(k)
    return out


def soak(seconds: float, preset: str = "paper-n30", controller: str = "random", log=print) -> dict:
    from spikeloop.tools.recording import open_recording

    with tempfile.TemporaryDirectory(prefix="spikeloop-soak-") as d:
        path = Path(d) / "soak.mcap"
        err_path = Path(d) / "run.err"
        cmd = [sys.executable, "-m", "spikeloop", "run", preset, "--clock", "realtime", "--t-end", f"{seconds * 1000:g}",
               "--controller", controller, "--progress", "0", "--prefix", f"soak/{secrets.token_hex(4)}",
               "--out", str(path)]
        log("soak: " + " ".join(["spikeloop", *cmd[3:]]))
        with open(err_path, "w") as err:
            p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, start_new_session=True)
        start: dict[str, int] = {}
        end: dict[str, int] = {}
        pids: dict[str, int] = {}
        try:
            deadline = time.monotonic() + seconds + 120
            started_at = None
            while p.poll() is None and time.monotonic() < deadline:
                if started_at is None and "stepping:" in err_path.read_text():
                    started_at = time.monotonic()
                if started_at is not None:
                    pids = pids or node_pids(p.pid)
                    now = {n: rss_kb(pid) for n, pid in pids.items()}
                    if not start and time.monotonic() - started_at >= 2.0:
                        start = {n: v for n, v in now.items() if v}
                    # the latest sample taken while the plant still steps is the "end" figure
                    if time.monotonic() - started_at < seconds:
                        end.update({n: v for n, v in now.items() if v})
                time.sleep(0.5)
            stdout, _ = p.communicate(timeout=60)
        finally:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        rc = p.returncode
        rec = open_recording(path)
        cont = [e for e in rec.events() if e.kind == "continuity"]
        report = json.loads(cont[-1].detail) if cont else {}
        summary = rec.end_summary() or {}
    c = summary.get("counters", {})
    return {
        "command": "spikeloop " + " ".join(cmd[3:]).replace(str(path), "soak.mcap"),
        "exit": rc, "seconds": seconds, "preset": preset, "controller": controller,
        "lost_messages": sum(t.get("lost", 0) for t in report.values()) if report else None,
        "potentials_received": sum(t.get("received", 0) for t in report.values()) if report else None,
        "late_inputs": c.get("late"), "missing_inputs": c.get("missing"), "accepted_inputs": c.get("accepted"),
        "overrun_steps": c.get("overrun"), "n_steps": summary.get("n_steps"),
        "rss_kb_start": start, "rss_kb_end": end,
        "rss_growth_kb": {n: end[n] - start[n] for n in start if n in end},
        "table": stdout.strip().splitlines()[-8:] if stdout else [],
    }


def format_result(r: dict) -> str:
    lines = [
        f"soak: {r['command']} (exit {r['exit']})",
        f"  lost messages {r['lost_messages']} of {r['potentials_received']} potentials received; inputs: "
        f"{r['accepted_inputs']} accepted, {r['late_inputs']} late, {r['missing_inputs']} missing of {r['n_steps']} steps; "
        f"plant overruns {r['overrun_steps']}",
    ]
    for n in NODES:
        if n in r["rss_kb_start"]:
            lines.append(
                f"  {n:<10} RSS {r['rss_kb_start'][n] / 1024:7.1f} MiB at start, "
                f"{r['rss_kb_end'].get(n, 0) / 1024:7.1f} MiB at end ({r['rss_growth_kb'].get(n, 0):+d} kB)"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from spikeloop.nodes import options

    ap = options.Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=options.positive_arg, default=60.0)
    ap.add_argument("--preset", default="paper-n30")
    ap.add_argument("--controller", default="random", help="policy (default random: cheap, keeps up with 1 kHz)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    from spikeloop import config, controllers

    try:  # named here, not as a missing recording after a run that never started
        config.load(a.preset)
    except config.ConfigError as exc:
        ap.error(str(exc))
    if a.controller not in controllers.names():
        ap.error(f"--controller {a.controller}: unknown; known: {', '.join(controllers.names())}")
    r = soak(a.seconds, a.preset, a.controller, log=lambda m: print(m, file=sys.stderr, flush=True))
    print(json.dumps(r, indent=2) if a.json else format_result(r))
    return 0 if r["exit"] == 0 and r["lost_messages"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
