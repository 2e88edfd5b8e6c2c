"""Brian2 half of plant_vs_brian2.py; runs in benchmarks/.brian2-venv and prints JSON.

argv: NPZ STEPS TARGET[:raster]
"""

import json
import sys
import time

import numpy as np
import brian2 as b2

path, steps, target = sys.argv[1], int(sys.argv[2]), sys.argv[3]
raster = target.endswith(":raster")
target = target.split(":")[0]
d = np.load(path)
a, b, c, dd, vpeak, dt, sigma, vhalf = (float(x) for x in d["prm"])
n = d["v0"].size

b2.prefs.codegen.target = target
used = target
if target == "cython":
    try:
        probe = b2.NeuronGroup(1, "x : 1")
        probe.run_regularly("x = x + 1.0")
        b2.Network(probe).run(1 * b2.ms)
    except Exception:  # no working compiler: fall back, and say so in the result
        used = "numpy"
        b2.prefs.codegen.target = "numpy"

b2.defaultclock.dt = dt * b2.ms
# Dimensionless state; the map's dt factor is the plain number `dt`.
G = b2.NeuronGroup(
    n,
    """
    v : 1
    u : 1
    S : 1
    I_syn : 1
    I_ext : 1 (constant)
    spk : 1
    nspk : 1
    """,
    namespace=dict(a=a, b=b, c=c, dd=dd, vpeak=vpeak, dtf=dt, sigma=sigma, vhalf=vhalf),
)
G.v = d["v0"]
G.u = d["u0"]
G.I_ext = d["ext"]
G.S = 1.0 / (1.0 + np.exp(-sigma * (d["v0"] - vhalf)))
# spk is 0 or 1: v = spk * reset + (1 - spk) * euler selects one branch exactly
# (x * 1 = x, y * 0 = 0, x + 0 = x in float64).
G.run_regularly(
    """
    spk = int(v >= vpeak)
    nspk = nspk + spk
    vn = v + (0.04 * v * v + 5.0 * v + 140.0 - u + (I_syn + I_ext)) * dtf
    un = u + (a * (b * v - u)) * dtf
    v = spk * (v - (vpeak - c)) + (1 - spk) * vn
    u = spk * (u + dd) + (1 - spk) * un
    S = 1.0 / (1.0 + exp(-sigma * (v - vhalf)))
    """,
    when="end",
)
Syn = b2.Synapses(G, G, "w : 1\nI_syn_post = w * S_pre : 1 (summed)")
Syn.connect(i=d["src"], j=d["dst"])
Syn.w = d["w"]
objs = [G, Syn]
if raster:
    mon = b2.StateMonitor(G, "spk", record=True, when="end", order=10)
    objs.append(mon)
net = b2.Network(*objs)
net.store()
net.run(1 * b2.ms)  # code generation and compilation, not timed
net.restore()
t0 = time.perf_counter()
net.run(steps * dt * b2.ms)
el = time.perf_counter() - t0
out = {"version": b2.__version__, "numpy": np.__version__, "target": used, "step_s": el / steps, "steps": steps}
if raster:
    t, i = np.nonzero(np.asarray(mon.spk).T > 0.5)
    out.update(spike_t=t.tolist(), spike_i=i.tolist())
out["counts"] = np.asarray(G.nspk, dtype=np.int64).tolist()
print(json.dumps(out))
