"""Closed-loop transport overhead over Zenoh, against a raw ping-pong.

Two Zenoh peer sessions in two processes on loopback TCP, BLOCK congestion
control, express publishers.  Per round trip, interleaved in blocks so both
see the same machine load:

* raw:  a pre-encoded Potentials payload (N float64) out, a pre-encoded
  5-current Currents payload back: the transport alone.
* thin: the same exchange doing what the closed loop does per step on both
  sides: the plant side encodes Potentials and decodes the reply, the
  controller side decodes, updates the u observer, asks the ``none``
  controller and encodes Currents.

``real`` then runs the actual nodes (``spikeloop plant --no-recorder`` and
``spikeloop controller --controller none``) in lock step and reports the
plant's wall time per step (mean only: the plant's summary has no per-step
times).

    python benchmarks/zenoh_loop.py [--n 30] [--trips 2000] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

N_CURRENTS = 5


def _session(listen=None, connect=None):
    from spikeloop.nodes.runtime import zenoh_config
    import zenoh

    return zenoh.open(zenoh_config(listen=listen, connect=connect))


def _pub(session, key):
    import zenoh

    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)


def pong(port: int, n: int, prefix: str) -> None:
    """Controller-side process: answers raw and thin pings until stdin closes."""
    from spikeloop.messages import Currents, Potentials, decode, encode
    from spikeloop import izhikevich as izh
    from spikeloop.controllers import NoControl
    from spikeloop.observer import UObserver

    s = _session(listen=[f"tcp/127.0.0.1:{port}"])
    raw_reply = encode(Currents(0, np.arange(N_CURRENTS, dtype=np.uint32), np.zeros(N_CURRENTS), 0.0))
    pub_raw, pub_thin = _pub(s, f"{prefix}/raw/pong"), _pub(s, f"{prefix}/thin/pong")
    obs = UObserver(n, izh.params_for("fast_spiking"))
    ctl = NoControl.__new__(NoControl)
    ctl.nc = N_CURRENTS
    neurons = np.arange(N_CURRENTS, dtype=np.uint32)

    def on_raw(sample):
        pub_raw.put(raw_reply)

    def on_thin(sample):
        m = decode(sample.payload.to_bytes(), Potentials)
        u = obs.observe(m.step, m.v)
        pub_thin.put(encode(Currents(m.step, neurons, ctl.act(m.step, m.v, u), 0.0)))

    subs = [s.declare_subscriber(f"{prefix}/raw/ping", on_raw), s.declare_subscriber(f"{prefix}/thin/ping", on_thin)]
    print("ready", flush=True)
    sys.stdin.read()
    del subs
    s.close()


def ping_pong(n: int = 30, trips: int = 2000, block: int = 100) -> dict:
    from spikeloop.messages import Currents, Potentials, decode, encode
    from spikeloop.nodes.runtime import free_port

    port, prefix = free_port(), f"bench/{os.getpid()}"
    proc = subprocess.Popen(
        [sys.executable, __file__, "--pong", str(port), "--n", str(n), "--prefix", prefix],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        s = _session(connect=[f"tcp/127.0.0.1:{port}"])
        pubs = {m: _pub(s, f"{prefix}/{m}/ping") for m in ("raw", "thin")}
        subs = {m: s.declare_subscriber(f"{prefix}/{m}/pong") for m in ("raw", "thin")}
        v = np.random.default_rng(0).uniform(-70.0, 30.0, n)
        raw_payload = encode(Potentials(0, 0.0, v))

        def trip(mode: str, step: int) -> float:
            t0 = time.perf_counter_ns()
            if mode == "raw":
                pubs["raw"].put(raw_payload)
                subs["raw"].recv()
            else:
                pubs["thin"].put(encode(Potentials(step, float(step), v)))
                decode(subs["thin"].recv().payload.to_bytes(), Currents)
            return (time.perf_counter_ns() - t0) / 1e3

        # the route is there once a reply comes back; then warm both paths
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            pubs["raw"].put(raw_payload)
            if subs["raw"].try_recv() is not None or _wait(subs["raw"], 0.2):
                break
        for m in ("raw", "thin"):
            for i in range(200):
                trip(m, i)
        times = {"raw": [], "thin": []}
        step = 0
        while len(times["raw"]) < trips:
            for m in ("raw", "thin"):
                for _ in range(block):
                    times[m].append(trip(m, step))
                    step += 1
        s.close()
    finally:
        proc.stdin.close()
        proc.wait(timeout=10)
    out = {"n": n, "trips": trips}
    for m, t in times.items():
        a = np.asarray(t)
        out[m] = {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "mean_us": float(a.mean())}
    out["thin_over_raw_median"] = out["thin"]["median_us"] / out["raw"]["median_us"]
    out["thin_over_raw_p99"] = out["thin"]["p99_us"] / out["raw"]["p99_us"]
    return out


def _wait(sub, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if sub.try_recv() is not None:
            return True
        time.sleep(0.002)
    return False


def plant_summary(pl: subprocess.CompletedProcess) -> dict:
    """The summary line a finished plant printed, or {"skipped": why} when it did not finish."""
    line = [x for x in pl.stdout.splitlines() if x.startswith("SPIKELOOP_SUMMARY ")]
    if pl.returncode != 0 or not line:
        return {"skipped": f"plant exited {pl.returncode}: {pl.stderr.strip()[-300:]}"}
    return json.loads(line[-1].split(" ", 1)[1])


def real_nodes(config: str = "paper-n30", t_end_ms: float = 2000.0) -> dict:
    """Plant + `none` controller nodes in lock step: the plant's wall time per step."""
    from spikeloop.nodes.runtime import free_port

    port, prefix = free_port(), f"bench/real-{os.getpid()}"
    cli = [sys.executable, "-m", "spikeloop"]
    bus = ["--prefix", prefix]
    ctl = subprocess.Popen(
        cli + ["controller", "--connect", f"tcp/127.0.0.1:{port}", *bus, "--controller", "none"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        pl = subprocess.run(
            cli + ["plant", "--listen", f"tcp/127.0.0.1:{port}", *bus, "--no-recorder", "--config", config,
                   "--t-end", str(t_end_ms), "--progress", "0"],
            capture_output=True, text=True, timeout=600,
        )
    finally:
        ctl.terminate()
        try:
            ctl.wait(timeout=10)
        except subprocess.TimeoutExpired:
            ctl.kill()
    summ = plant_summary(pl)
    if "skipped" in summ:
        return summ
    steps = summ["n_steps"] + summ["init_steps"]
    return {
        "config": config, "steps": steps, "mean_step_us": summ["wall_s"] / steps * 1e6,
        "solve_ms_median": summ["solve_ms"].get("median"), "counters": summ["counters"],
    }


def bench(n: int = 30, trips: int = 2000, real: bool = True, t_end_ms: float = 2000.0) -> dict:
    out = {"pingpong": ping_pong(n, trips)}
    if real:
        out["real"] = real_nodes("paper-n30" if n == 30 else "paper-n15", t_end_ms)
        if "mean_step_us" in out["real"]:
            out["real"]["over_raw_mean"] = out["real"]["mean_step_us"] / out["pingpong"]["raw"]["mean_us"]
    return out


def main(argv=None) -> int:
    from spikeloop.nodes import options

    ap = options.Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=options.positive_int, default=30)
    ap.add_argument("--trips", type=options.positive_int, default=2000)
    ap.add_argument("--t-end", type=options.positive_arg, default=2000.0, help="real-node run length in ms (steps)")
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--pong", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--prefix", default="bench", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.pong is not None:
        pong(a.pong, a.n, a.prefix)
        return 0
    r = bench(a.n, a.trips, not a.no_real, a.t_end)
    if a.json:
        print(json.dumps(r, indent=2))
    else:
        p = r["pingpong"]
        print(f"N={a.n}: raw ping-pong median {p['raw']['median_us']:.1f} us p99 {p['raw']['p99_us']:.1f} us")
        print(f"      thin loop     median {p['thin']['median_us']:.1f} us p99 {p['thin']['p99_us']:.1f} us "
              f"({p['thin_over_raw_median']:.2f}x / {p['thin_over_raw_p99']:.2f}x raw)")
        if "real" in r:
            print(f"      real nodes: {json.dumps(r['real'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
