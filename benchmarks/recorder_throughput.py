"""How fast the recorder writes with zero loss: a stand-in plant publishes Potentials to a real recorder.

The stand-in serves the run's RunInfo (the recorder asks for it before it
records), holds the plant's liveliness token, publishes steps 0..M-1 with
BLOCK congestion control at a fixed rate, then the plant's "end" Event.  A
rate is lossless when the recorder's continuity report shows every step,
none lost, and the file holds all M messages.  The rate actually achieved by
the publisher is reported beside the one asked for.

    python benchmarks/recorder_throughput.py --n 30 --rates 1000 10000 --seconds 2
"""

from __future__ import annotations

import json
import os
import re
import secrets
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


from spikeloop.messages import Event, Keys, Potentials, RunInfo, encode, zenoh_encoding
from spikeloop import __version__
from spikeloop.nodes import runtime
from spikeloop import config
from spikeloop.network import generate

PRESET = {30: "paper-n30", 1000: "scale-1k", 10000: "scale-10k"}
FINISHED = re.compile(r"finished \(.*?\): (\d+) messages, (\d+) potentials steps lost")


def trial(n: int, rate: float, seconds: float, workdir: Path) -> dict:
    import zenoh

    cfg = config.load(PRESET[n])
    net = generate(cfg, 0)
    info = RunInfo(cfg.to_json(), json.dumps(net.to_dict(), sort_keys=True), net.fingerprint(), 0, __version__)
    k = Keys(f"bench/rec-{secrets.token_hex(4)}")
    port = runtime.free_port()
    out = workdir / f"n{n}-r{int(rate)}.mcap"
    err_path = workdir / f"n{n}-r{int(rate)}.err"
    steps = max(1, int(rate * seconds))
    with open(err_path, "w") as err:
        rec = subprocess.Popen(
            [sys.executable, "-m", "spikeloop.nodes.recorder", "--listen", f"tcp/127.0.0.1:{port}", "--prefix", k.prefix,
             "--wait-for", "none", "--out", str(out), "--grace", "1.0"],
            stdout=subprocess.DEVNULL, stderr=err, env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
    ses = zenoh.open(runtime.zenoh_config(connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        data = encode(info)
        q = ses.declare_queryable(k.runinfo, lambda qq: qq.reply(k.runinfo, data, encoding=zenoh_encoding(RunInfo)))
        token = ses.liveliness().declare_token(k.alive("plant"))
        if runtime.wait_for_tokens(ses, k, ["recorder"], 60):
            raise RuntimeError(f"the recorder did not come up: {err_path.read_text()[-500:]}")
        pot = runtime.Out(ses, k.potentials, Potentials)
        events = runtime.Out(ses, k.events, Event)
        deadline = time.monotonic() + 10
        while not pot.matched and time.monotonic() < deadline:
            time.sleep(0.01)
        v = np.random.default_rng(0).normal(-60.0, 5.0, n)
        period = 1.0 / rate
        t0 = time.perf_counter()
        for s in range(steps):
            target = t0 + s * period
            while time.perf_counter() < target:
                pass
            v[0] = s  # every payload differs, as real potentials do
            pot.put(Potentials(s, float(s), v))
        pub_s = time.perf_counter() - t0
        events.put(Event(steps, float(steps), "plant", "end", "{}"))
        rc = rec.wait(120)
        del token, q
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.wait()
        ses.close()
    text = err_path.read_text()
    m = FINISHED.search(text)
    if rc != 0 or m is None:
        raise RuntimeError(f"recorder exit {rc}: {text[-500:]}")
    lost = int(m.group(2))
    from mcap.reader import make_reader

    with open(out, "rb") as f:
        stats = make_reader(f).get_summary()
        counts = {}
        for cid, ch in stats.channels.items():
            counts[ch.topic] = stats.statistics.channel_message_counts.get(cid, 0)
    recorded = counts.get(k.potentials, 0)
    size = out.stat().st_size
    out.unlink()
    return {
        "n": n, "rate_hz": rate, "steps": steps, "achieved_hz": steps / pub_s, "recorded": recorded, "lost": lost,
        "lossless": lost == 0 and recorded == steps, "payload_bytes": len(encode(Potentials(0, 0.0, v))),
        "file_mb": size / 1e6, "mb_per_s": len(encode(Potentials(0, 0.0, v))) * steps / pub_s / 1e6,
    }


def bench(plan: dict[int, list[float]], seconds: float, log=print) -> dict:
    rows = []
    with tempfile.TemporaryDirectory(prefix="spikeloop-rec-") as d:
        for n, rates in plan.items():
            for rate in rates:
                log(f"recorder: N = {n}, {rate:g} Hz for {seconds:g} s")
                try:
                    rows.append(trial(n, rate, seconds, Path(d)))
                except RuntimeError as exc:
                    rows.append({"n": n, "rate_hz": rate, "error": str(exc)})
    best = {}
    for n in plan:
        ok = [r["achieved_hz"] for r in rows if r["n"] == n and r.get("lossless")]
        best[n] = max(ok) if ok else 0.0
    return {
        "rows": rows, "max_lossless_hz": best, "seconds": seconds,
        "goals": {"n30_10kHz_lossless": any(r.get("lossless") and r["n"] == 30 and r["rate_hz"] >= 10000 for r in rows),
                  "n10000_1kHz_lossless": any(r.get("lossless") and r["n"] == 10000 and r["rate_hz"] >= 1000 for r in rows)},
    }


def format_row(r: dict) -> str:
    if "error" in r:
        return f"N = {r['n']:>6}  {r['rate_hz']:>8g} Hz  error: {r['error'][:200]}"
    return (
        f"N = {r['n']:>6}  asked {r['rate_hz']:>8g} Hz  achieved {r['achieved_hz']:>9.0f} Hz  "
        f"{r['recorded']}/{r['steps']} recorded, {r['lost']} lost  {'lossless' if r['lossless'] else 'LOSS'}  "
        f"({r['payload_bytes']} B each, {r['mb_per_s']:.1f} MB/s)"
    )


def main(argv: list[str] | None = None) -> int:
    from spikeloop.nodes import options

    ap = options.Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[30, 10000], choices=sorted(PRESET))
    ap.add_argument("--rates", type=options.positive_arg, nargs="+", default=None, help="Hz (default: a ladder per N)")
    ap.add_argument("--seconds", type=options.positive_arg, default=2.0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    ladder = {30: [1000, 5000, 10000, 20000], 1000: [1000, 5000, 10000], 10000: [250, 500, 1000, 2000]}
    plan = {n: a.rates or ladder[n] for n in a.n}
    r = bench(plan, a.seconds, log=lambda m: print(m, file=sys.stderr, flush=True))
    print(json.dumps(r, indent=2) if a.json else "\n".join(format_row(x) for x in r["rows"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
