"""Per-step loop time with and without `spikeloop view` and a Foxglove client attached.

Each trial is the real plant and ``none`` controller nodes in lock step
(``spikeloop plant --no-recorder``; the plant's wall time / steps).  With the
viewer, a ``spikeloop view`` process is linked to the plant's session and a
WebSocket client subscribes to every channel it advertises and reads every
frame.  Trials alternate (without, with, without, ...) so both see the same
machine load; the same run, config and length in each.

    python benchmarks/view_overhead.py [--t-end 2000] [--reps 2] [--json]
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time

from spikeloop.benchmarks.zenoh_loop import plant_summary

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


class Client(threading.Thread):
    """A Foxglove WebSocket client that subscribes to every channel and counts the frames it reads."""

    def __init__(self, url: str):
        super().__init__(daemon=True)
        self.url, self.frames, self.ready, self.stop = url, 0, threading.Event(), threading.Event()
        self.error: str | None = None

    def run(self) -> None:
        try:
            asyncio.run(self._main())
        except Exception as exc:  # noqa: BLE001 - reported with the figures, not raised in a thread
            self.error = f"{type(exc).__name__}: {exc}"
            self.ready.set()

    async def _main(self) -> None:
        import websockets

        deadline = time.monotonic() + 30
        while True:
            try:
                ws = await websockets.connect(self.url, subprotocols=SUBPROTOCOLS, max_size=None)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.1)
        async with ws:
            self.ready.set()
            sub = 0
            while not self.stop.is_set():
                try:
                    raw = await asyncio.wait_for(ws.recv(), 0.2)
                except asyncio.TimeoutError:
                    continue
                if isinstance(raw, str):
                    msg = json.loads(raw)
                    if msg.get("op") == "advertise":
                        subs = [{"id": sub + i, "channelId": ch["id"]} for i, ch in enumerate(msg["channels"])]
                        sub += len(subs)
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif raw[:1] == b"\x01":
                    self.frames += 1


def trial(config: str, t_end_ms: float, viewer: bool) -> dict:
    from spikeloop.nodes.runtime import free_port

    port, prefix = free_port(), f"bench/view-{os.getpid()}-{int(viewer)}-{time.monotonic_ns()}"
    cli = [sys.executable, "-m", "spikeloop"]
    bus = ["--prefix", prefix]
    procs, client, links = [], None, []
    try:
        if viewer:
            vport, wsport = free_port(), free_port()
            view = subprocess.Popen(cli + ["view", *bus, "--listen", f"tcp/127.0.0.1:{vport}", "--port", str(wsport)],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            procs.append(view)
            client = Client(f"ws://127.0.0.1:{wsport}")
            client.start()
            if not client.ready.wait(60) or client.error:
                return {"skipped": f"no WebSocket connection to the viewer: {client.error or 'timeout'}"}
            links = ["--connect", f"tcp/127.0.0.1:{vport}"]
        procs.append(subprocess.Popen(
            cli + ["controller", "--connect", f"tcp/127.0.0.1:{port}", *bus, "--controller", "none"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        ))
        pl = subprocess.run(
            cli + ["plant", "--listen", f"tcp/127.0.0.1:{port}", *links, *bus, "--no-recorder", "--config", config,
                   "--t-end", str(t_end_ms), "--progress", "0"],
            capture_output=True, text=True, timeout=600,
        )
        if client is not None:
            time.sleep(0.3)  # the last frames still in flight
    finally:
        if client is not None:
            client.stop.set()
            client.join(5)
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    summ = plant_summary(pl)
    if "skipped" in summ:
        return summ
    steps = summ["n_steps"] + summ["init_steps"]
    out = {"steps": steps, "mean_step_us": summ["wall_s"] / steps * 1e6}
    if client is not None:
        out["frames_read"] = client.frames
    return out


def bench(config: str = "paper-n30", t_end_ms: float = 2000.0, reps: int = 2, log=None) -> dict:
    try:
        import foxglove  # noqa: F401
        import websockets  # noqa: F401
    except ImportError as exc:
        return {"skipped": f"needs foxglove-sdk and websockets (pip install 'spikeloop[test]'): {exc}"}
    rows: dict[str, list[dict]] = {"without": [], "with": []}
    for r in range(reps):
        for viewer in (False, True):
            if log:
                log(f"view: {config}, {t_end_ms:g} ms, {'with' if viewer else 'without'} viewer ({r + 1}/{reps})")
            res = trial(config, t_end_ms, viewer)
            if "skipped" in res:
                return res
            rows["with" if viewer else "without"].append(res)
    mean = {k: sum(x["mean_step_us"] for x in v) / len(v) for k, v in rows.items()}
    return {
        "config": config, "t_end_ms": t_end_ms, "reps": reps, "trials": rows,
        "mean_step_us_without": mean["without"], "mean_step_us_with": mean["with"],
        "with_over_without": mean["with"] / mean["without"],
        "frames_read_per_trial": [x["frames_read"] for x in rows["with"]],
    }


def format_result(r: dict) -> str:
    return (f"view: {r['config']} lock step, {r['t_end_ms']:g} ms x {r['reps']}: mean {r['mean_step_us_without']:.1f} us "
            f"per step without a viewer, {r['mean_step_us_with']:.1f} us with view + a client reading every channel "
            f"= {r['with_over_without']:.2f}x (client read {r['frames_read_per_trial']} frames)")


def main(argv=None) -> int:
    from spikeloop.nodes import options

    ap = options.Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="paper-n30")
    ap.add_argument("--t-end", type=options.positive_arg, default=2000.0)
    ap.add_argument("--reps", type=options.positive_int, default=2)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    from spikeloop import config

    try:
        config.load(a.config)
    except config.ConfigError as exc:
        ap.error(str(exc))
    r = bench(a.config, a.t_end, a.reps, log=lambda m: print(m, file=sys.stderr))
    print(json.dumps(r, indent=2) if a.json else (r.get("skipped") or format_result(r)))
    # a run that failed is a failure; an optional dependency that is not installed is not
    return 1 if "skipped" in r and not r["skipped"].startswith("needs ") else 0


if __name__ == "__main__":
    sys.exit(main())
