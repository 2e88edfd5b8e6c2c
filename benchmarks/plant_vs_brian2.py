"""Plant step time: spikeloop's Plant against Brian2 on the same network.

Both simulate the same edges, weights, parameters and initial state (spikeloop's
state after its seeded initialisation) for the same steps, with the paper's
discrete map and soft synapse:

    I = W @ S(v) + I_ext,  S(v) = 1 / (1 + exp(-sigma (v - v_half)))
    v >= v_peak:  v -= v_peak - c,  u += d
    otherwise:    v += (0.04 v^2 + 5 v + 140 - u + I) dt,  u += a (b v - u) dt

Brian2 gets the map as a ``run_regularly`` operation (no ODE integration) and
the synaptic drive as a summed variable over its Synapses.  Brian2 wants
numpy < 2, so it runs in its own virtualenv (benchmarks/.brian2-venv, created
on first use) as a subprocess that prints JSON.  The spikeloop side is timed
before and after Brian2 in the same invocation, next to the plant's plain
generic step (``Plant(sparse=False)``: ``W @ drive`` with scipy's operator,
dense W below network.DENSE_LIMIT) as a second baseline.

    python benchmarks/plant_vs_brian2.py [--sizes 1000 10000] [--steps 1000] [--json]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
# outside the package: an installed spikeloop may live in a read-only site-packages
VENV = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "spikeloop" / "brian2-venv"
PRESETS = {1000: "scale-1k", 10000: "scale-10k"}
# The V_ctrl neurons get a constant current so the network keeps firing.
I_CTRL = 10.0


def venv_python() -> Path:
    return VENV / "bin" / "python"


def ensure_brian2(log=print) -> tuple[Path | None, str]:
    """The Brian2 venv's python, creating it if needed; (None, why) if that fails."""
    py = venv_python()
    probe = [str(py), "-c", "import brian2, numpy; print(brian2.__version__, numpy.__version__)"]
    if py.exists() and subprocess.run(probe, capture_output=True).returncode == 0:
        return py, ""
    log(f"creating {VENV} with brian2 (first run only) ...")
    try:
        subprocess.run([sys.executable, "-m", "venv", str(VENV)], check=True, capture_output=True, timeout=300)
        subprocess.run(
            [str(py), "-m", "pip", "install", "-q", "brian2", "numpy<2", "cython", "setuptools"],
            check=True, capture_output=True, timeout=900,
        )
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as exc:
        err = getattr(exc, "stderr", b"") or b""
        return None, f"brian2 could not be installed: {exc} {err.decode(errors='replace')[-300:]}"
    if subprocess.run(probe, capture_output=True).returncode != 0:
        return None, "brian2 installed but does not import"
    return py, ""


def setup(n: int, seed: int = 0):
    """The preset's network and the plant state after initialisation."""
    from spikeloop import config, network, plant

    cfg = config.load(PRESETS[n]) if n in PRESETS else config.load(
        "scale-1k", [f"network.module_sizes={[n - 2 * (n // 3), n // 3, n // 3]}"]
    )
    net = network.generate(cfg, seed)
    pl = plant.Plant(cfg, net)
    for cur in pl.init_currents(seed):
        pl.advance(cur)
    ext = np.zeros(net.n)
    ext[net.ctrl] = I_CTRL
    return cfg, net, pl, ext


def time_plant(cfg, net, state, ext, steps: int, sparse: bool) -> tuple[float, np.ndarray]:
    """Seconds per step and fires per neuron over `steps` steps from `state`."""
    from spikeloop import plant

    pl = plant.Plant(cfg, net, sparse=sparse)
    pl.state = plant.PlantState(state.k, state.v.copy(), state.u.copy(), state.last_fire.copy())
    counts = np.zeros(net.n, dtype=np.int64)
    peak = pl.p.v_peak
    t0 = time.perf_counter()
    for _ in range(steps):
        counts += pl.state.v >= peak
        pl.advance(ext)
    dt = time.perf_counter() - t0
    return dt / steps, counts


def run_brian2(py: Path, cfg, net, state, ext, steps: int, target: str) -> dict:
    p = cfg.neuron
    from spikeloop import izhikevich

    prm = izhikevich.params_from(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "net.npz"
        np.savez(
            f, src=net.src, dst=net.dst, w=net.presyn_weight[net.src], v0=state.v, u0=state.u, ext=ext,
            prm=np.array([prm.a, prm.b, prm.c, prm.d, prm.v_peak, p.dt, cfg.synapse.sigma, cfg.synapse.v_half]),
        )
        env = dict(os.environ, BRIAN2_CACHE=str(VENV / "cache"))
        out = subprocess.run(
            [str(py), str(HERE / "_brian2_side.py"), str(f), str(steps), target],
            capture_output=True, text=True, timeout=1800, env=env,
        )
    if out.returncode != 0:
        return {"error": out.stderr[-2000:]}
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["counts"] = np.asarray(res["counts"], dtype=np.int64)
    return res


def compare(n: int, steps: int, py: Path | None, why: str, target: str, log=print) -> dict:
    cfg, net, pl, ext = setup(n)
    st = pl.state
    fast_a, counts = time_plant(cfg, net, st, ext, steps, True)
    generic, counts_generic = time_plant(cfg, net, st, ext, steps, False)
    row = {
        "n": n, "edges": net.n_edges, "steps": steps,
        "plant_step_us": None, "generic_step_us": generic * 1e6,
        "plant_fires": int(counts.sum()),
    }
    if py is None:
        fast_b, _ = time_plant(cfg, net, st, ext, steps, True)
        row["plant_step_us"] = float(np.median([fast_a, fast_b])) * 1e6
        row["brian2"] = {"skipped": why}
    else:
        b = run_brian2(py, cfg, net, st, ext, steps, target)
        fast_b, _ = time_plant(cfg, net, st, ext, steps, True)
        row["plant_step_us"] = float(np.median([fast_a, fast_b])) * 1e6
        if "error" in b:
            row["brian2"] = {"skipped": "brian2 run failed: " + b["error"][-400:]}
        else:
            bc = b.pop("counts")
            agree = _agreement(counts, bc)
            row["brian2"] = dict(b, step_us=b["step_s"] * 1e6, **agree)
            row["speedup_vs_brian2"] = b["step_s"] * 1e6 / row["plant_step_us"]
    row["speedup_vs_generic"] = row["generic_step_us"] / row["plant_step_us"]
    row["generic_same_fires"] = bool(np.array_equal(counts, counts_generic))
    return row


def _agreement(a: np.ndarray, b: np.ndarray) -> dict:
    return {
        "fires": int(b.sum()),
        "fires_rel_diff": float(abs(int(a.sum()) - int(b.sum())) / max(1, int(a.sum()))),
        "neurons_same_count": float(np.mean(a == b)),
        "first_divergent_step": None,
    }


def first_divergence(n: int, steps: int, py: Path, target: str) -> int | None:
    """First step at which the two rasters differ (None: identical for `steps`)."""
    cfg, net, pl, ext = setup(n)
    st = pl.state
    prm = pl.p
    raster = []
    pl2 = pl
    for _ in range(steps):
        raster.append(pl2.state.v >= prm.v_peak)
        pl2.advance(ext)
    raster = np.array(raster)
    cfg, net, pl, ext = setup(n)
    b = run_brian2(py, cfg, net, pl.state, ext, steps, target + ":raster")
    if "error" in b:
        return -1
    br = np.zeros_like(raster)
    t, i = np.asarray(b["spike_t"], dtype=np.int64), np.asarray(b["spike_i"], dtype=np.int64)
    br[t, i] = True
    bad = np.flatnonzero((raster != br).any(axis=1))
    return int(bad[0]) if bad.size else None


def main(argv: list[str] | None = None) -> int:
    from spikeloop.nodes import options

    ap = options.Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=options.positive_int, nargs="+", default=[1000, 10000])
    ap.add_argument("--steps", type=options.positive_int, default=1000)
    ap.add_argument("--target", choices=["cython", "numpy"], default="cython")
    ap.add_argument("--no-brian2", action="store_true", help="time spikeloop only")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rows = bench(args.sizes, args.steps, args.target, not args.no_brian2, log=lambda m: print(m, file=sys.stderr))
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            print(format_row(r))
    return 0


def bench(sizes, steps, target="cython", brian2=True, log=print) -> list[dict]:
    py, why = ensure_brian2(log) if brian2 else (None, "not requested (--no-brian2)")
    rows = []
    for n in sizes:
        row = compare(n, steps, py, why, target, log)
        if py is not None and "step_us" in row["brian2"]:
            row["brian2"]["first_divergent_step"] = first_divergence(n, min(steps, 300), py, row["brian2"]["target"])
        rows.append(row)
    return rows


def format_row(r: dict) -> str:
    s = (
        f"N={r['n']:>6} edges={r['edges']:>7} steps={r['steps']}: plant {r['plant_step_us']:8.1f} us/step | "
        f"generic step {r['generic_step_us']:8.1f} us ({r['speedup_vs_generic']:.2f}x)"
    )
    b = r["brian2"]
    if "skipped" in b:
        return s + f" | brian2 skipped: {b['skipped']}"
    return s + (
        f" | brian2 {b['target']} {b['version']} {b['step_us']:8.1f} us ({r['speedup_vs_brian2']:.1f}x); "
        f"fires {r['plant_fires']} vs {b['fires']} ({100 * b['fires_rel_diff']:.2f}% apart, "
        f"{100 * b['neurons_same_count']:.1f}% neurons same count, rasters identical "
        + ("throughout" if b["first_divergent_step"] is None else f"until step {b['first_divergent_step']}")
        + f" of the first {min(r['steps'], 300)})"
    )


if __name__ == "__main__":
    sys.exit(main())
