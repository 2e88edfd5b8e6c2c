"""Is a network winnable?  An offline search of whole plans, on the noiseless nominal plant.

For every seed it searches the input to V_ctrl over the whole run at once,
open loop from the plant's true state at t = 0 and on the plant's own map
(spikeloop.mpc.Model.fires_exact), for a plan that meets Table I's criterion,
for as many generations as it is told.  It is of the same kind as the
default controller's evolutionary search (which also plans the whole run on
the exact model from the true state, on the lock-step clock), run alone,
from other starts and ranked on I1's margin first: a second opinion, not an
independent one.  Its 512 plans start sparse (every input at u_min but a few
entries), bang-bang and uniform; every generation draws 512 copies of the
best 64 and mutates each in one to three entries (to u_max, to u_min, moved
by N(0, 8), or a V_ctrl row rotated a step), and the best 512 of old and new
go on.  They are ranked by success, then I1's criterion, then the margins
(V1 - 2 V2 in I1 while it is not met, V2 - 2 V1 in I2 once it is).

A win shows a successful input exists; a loss shows only that this search
did not find one.  Run it on networks a controller wins too: where it
misses those, its losses bound nothing.  A plant that differs from the
nominal model (neuron.jitter, noise) is refused: the search would rank plans
on a model that is not the plant.

    python -m spikeloop.benchmarks.plan_oracle PRESET --seeds A:B [--generations 1000] [--restart 0] [--set FIELD=VALUE ...] [--json]
    python -m spikeloop.benchmarks.plan_oracle PRESET --seeds A:B --pulses J [--set FIELD=VALUE ...] [--json]
    python -m spikeloop.benchmarks.plan_oracle PRESET --seeds A:B --grid J[,J ...]|into-v1 [--levels L] [--json]

With ``--pulses J`` it scans instead every single pulse into V_ctrl neuron J
(starting at any step 0 .. T_s - 3, whose first effect on V1 and V2, two
steps on, falls in I1; 1-4 steps long; PULSE_LEVELS amplitudes over the
input range; all other inputs at u_min, and nothing after): the fires each
leaves in I1 (those at t = 0 included), and for the pulses that meet I1's
criterion, what follows in I2 with no further input (a success needs I2's
criterion on top of it).

With ``--grid J,...`` it tries instead every plan of those V_ctrl neurons on
L levels from u_min to u_max (``--levels``; by default the most, up to 6,
that keep the grid within GRID_MAX plans: 6 for one neuron, 2 for two, at
T_s = 10; ``--grid into-v1``: the V_ctrl neurons with an excitatory edge into
V1, the first two where there are more) over the same steps
(0 .. T_s - 3), all other inputs at u_min, each followed in I2 by each of
CONTINUATIONS (from step T_s - 2 on, where the first effect falls in I2): the
fires each leaves in I1, how many meet I1's criterion, and how many of those
succeed.  Exhaustive over that grid, so where it finds no success, none
exists among those plans; other neurons, levels or continuations stay
untried.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from spikeloop import config, episode, network
from spikeloop.mpc import Model, whole_run_counts
from spikeloop.objective import meets_criterion, phase_met, targets_v1
from spikeloop.nodes.options import Parser

PLANS = 512
PULSE_LEVELS = 501
ELITE = 64
BATCH = 256  # plans a rollout
GRID_MAX = 1 << 22  # plans a grid scan may try (about 2 minutes at N = 30)
GRID_CHUNK = 4096
# What the V_ctrl neurons do in I2 after a grid plan: which of them are driven at u_max (the rest held)
CONTINUATIONS = ("held", "into V2", "all but into V1", "all")
INTO_V1 = "into-v1"


def counts_and_scores(m: Model, v0, u0, seen, in_i1, plans, rng):
    """(V1, V2 in I1, V1, V2 in I2) of every plan, with the fires already seen at t = 0, and its rank score."""
    c = np.concatenate([whole_run_counts(seen, m.fires_exact(v0, u0, plans[i:i + BATCH]), in_i1)
                        for i in range(0, len(plans), BATCH)])
    i1 = phase_met(c[:, 0], c[:, 1])
    margin = np.where(i1, c[:, 3] - 2 * c[:, 2], 5 * (c[:, 0] - 2 * c[:, 1]) + 0.1 * (c[:, 3] - 2 * c[:, 2]))
    # lexicographic at any size: a margin is at most 10.2 times the fires possible, so two differ by less than span
    span = 21 * ((m.net.v1.size + m.net.v2.size) * len(in_i1) + seen.sum()) + 1
    score = span * (2 * meets_criterion(c) + i1) + margin
    return c, score + 1e-3 * rng.random(len(c))  # ties broken at random


def first_plans(rng, shape, lo, hi):
    h, nc = shape
    plans = np.full((PLANS, h, nc), lo)
    for b in range(PLANS):
        kind = b % 3
        if kind == 0:
            for _ in range(rng.integers(1, 12)):
                plans[b, rng.integers(h), rng.integers(nc)] = rng.uniform(lo, hi) if rng.random() < 0.5 else hi
        elif kind == 1:
            plans[b] = np.where(rng.random((h, nc)) < rng.uniform(0.1, 0.9), hi, lo)
        else:
            plans[b] = rng.uniform(lo, hi, (h, nc))
    return plans


def mutate(rng, kids, lo, hi):
    b, h, nc = kids.shape
    for i in range(b):
        for _ in range(rng.integers(1, 4)):
            r, k, j = rng.random(), rng.integers(h), rng.integers(nc)
            if r < 0.3:
                kids[i, k, j] = hi
            elif r < 0.6:
                kids[i, k, j] = lo
            elif r < 0.85:
                kids[i, k, j] = np.clip(kids[i, k, j] + rng.normal(0, 8), lo, hi)
            else:
                kids[i, :, j] = np.roll(kids[i, :, j], rng.choice([-1, 1]))
    return kids


def refusal(cfg: config.Config) -> str | None:
    """Why the search cannot rank plans on this plant, or None."""
    differs = [f"{k}={v:g}" for k, v in (("neuron.jitter", cfg.neuron.jitter), ("noise.current_std", cfg.noise.current_std),
                                          ("noise.v_std", cfg.noise.v_std)) if v]
    if differs:
        return f"{', '.join(differs)}: the search ranks plans on the noiseless nominal model, which is not this plant"
    return None


def search(cfg: config.Config, seed: int, generations: int, restart: int = 0) -> dict:
    """The best plan found for `seed` in `generations` (fewer where one succeeds), its fires and
    its input ("plan", (steps, V_ctrl), to replay it)."""
    if (why := refusal(cfg)) is not None:
        raise ValueError(why)
    net = network.generate(cfg, seed)
    plant, _ = episode.initialise(cfg, net, seed)
    v0, u0 = plant.state.v.copy(), plant.state.u.copy()
    m = Model(cfg, net)
    h, lo, hi = cfg.n_steps, cfg.controller.u_min, cfg.controller.u_max
    in_i1 = targets_v1(1 + np.arange(h), m.k_switch, m.k_end)
    f0 = v0 >= cfg.neuron.v_peak
    seen = np.array([f0[net.v1].sum(), f0[net.v2].sum(), 0, 0], float)  # the fires at t = 0 fall in I1
    rng = np.random.default_rng([seed, restart, 7])
    t0 = time.perf_counter()
    pop = first_plans(rng, (h, net.ctrl.size), lo, hi)
    c, s = counts_and_scores(m, v0, u0, seen, in_i1, pop, rng)
    g = 0
    while g < generations and not meets_criterion(c[np.argmax(s)][None])[0]:
        kids = mutate(rng, pop[np.argsort(-s)[:ELITE]][rng.integers(ELITE, size=PLANS)], lo, hi)
        kc, ks = counts_and_scores(m, v0, u0, seen, in_i1, kids, rng)
        order = np.argsort(-np.concatenate([s, ks]))[:PLANS]
        pop, s, c = np.concatenate([pop, kids])[order], np.concatenate([s, ks])[order], np.concatenate([c, kc])[order]
        g += 1
    i = int(np.argmax(s))
    return {"preset": cfg.name, "seed": seed, "restart": restart, "success": bool(meets_criterion(c[i][None])[0]),
            "generations": g, "fires": dict(zip(("v1_i1", "v2_i1", "v1_i2", "v2_i2"), c[i].astype(int).tolist())),
            "reachable": network.reachable(net), "seconds": round(time.perf_counter() - t0, 1), "plan": pop[i]}


def pulse_scan(cfg: config.Config, seed: int, neuron: int) -> dict:
    """Every single pulse into V_ctrl `neuron` (see the module docstring): its I1 fires, tallied, and for
    each pulse that meets I1's criterion the V1 neurons it fires there, its I2 fires (V1, V2) and the
    V1 neurons that fire first in I2 (none where V1 stays silent there)."""
    if (why := refusal(cfg)) is not None:
        raise ValueError(why)
    net = network.generate(cfg, seed)
    if neuron not in net.ctrl:
        raise ValueError(f"--pulses {neuron}: not a V_ctrl neuron (V_ctrl is {net.ctrl.tolist()})")
    plant, _ = episode.initialise(cfg, net, seed)
    v0, u0 = plant.state.v.copy(), plant.state.u.copy()
    m = Model(cfg, net)
    h, lo, hi = cfg.n_steps, cfg.controller.u_min, cfg.controller.u_max
    col = int(np.flatnonzero(net.ctrl == neuron)[0])
    starts = range(max(0, min(m.k_switch, h) - 2))
    if not starts:
        raise ValueError(f"task.t_s = {cfg.task.t_s:g}: no input reaches V1 or V2 within I1 (it takes two steps)")
    shapes = [(k, w, a) for k in starts for w in range(1, 5) for a in np.linspace(lo, hi, PULSE_LEVELS)]
    i1 = targets_v1(1 + np.arange(h), m.k_switch, m.k_end)  # the fires at v[1..h] in I1
    f0 = v0 >= cfg.neuron.v_peak  # the fires at t = 0 fall in I1, as the run counts them
    seen = (int(f0[net.v1].sum()), int(f0[net.v2].sum()))
    tally: dict[tuple[int, int], int] = {}
    heads = []
    for i in range(0, len(shapes), BATCH):
        plans = np.full((len(shapes[i:i + BATCH]), h, net.ctrl.size), lo)
        for b, (k, w, a) in enumerate(shapes[i:i + BATCH]):
            plans[b, k:k + w, col] = a
        _, vs, _ = m.rollout_exact(v0, u0, plans, keep=True)
        fired = vs >= cfg.neuron.v_peak
        for b in range(len(plans)):
            f1, f2 = fired[b, i1], fired[b, ~i1]
            c = (seen[0] + int(f1[:, net.v1].sum()), seen[1] + int(f1[:, net.v2].sum()))
            tally[c] = tally.get(c, 0) + 1
            if phase_met(*c):
                steps = np.flatnonzero(f2[:, net.v1].any(1))
                heads.append({"pulse": [shapes[i + b][0], shapes[i + b][1], round(float(shapes[i + b][2]), 3)],
                              "v1_i1": net.v1[f1[:, net.v1].any(0)].tolist(),
                              "i2": [int(f2[:, net.v1].sum()), int(f2[:, net.v2].sum())],
                              "v1_first_i2": net.v1[f2[steps[0], net.v1]].tolist() if steps.size else []})
    return {"preset": cfg.name, "seed": seed, "neuron": neuron, "pulses": len(shapes),
            "i1_fires": {f"{a}/{b}": n for (a, b), n in sorted(tally.items())}, "i1_met": heads}


def into(net: network.Network, module: np.ndarray) -> list[int]:
    """The V_ctrl neurons with an excitatory edge into `module`."""
    ex = ~net.inhibitory[net.src] & np.isin(net.src, net.ctrl) & np.isin(net.dst, module)
    return sorted(set(net.src[ex].tolist()))


def continuations(net: network.Network) -> dict[str, list[int]]:
    """CONTINUATIONS: name -> the V_ctrl neurons driven at u_max in I2 ("into V2": those with an
    excitatory edge into V2; "all but into V1": all but those with one into V1)."""
    v1, ctrl = into(net, net.v1), net.ctrl.tolist()
    return {"held": [], "into V2": into(net, net.v2), "all but into V1": [j for j in ctrl if j not in v1], "all": ctrl}


def grid_scan(cfg: config.Config, seed: int, neurons: list[int] | str, levels: int | None = None) -> dict:
    """Every plan of V_ctrl `neurons` (or INTO_V1) on `levels` levels (None: the most up to 6 within
    GRID_MAX) over the steps whose first effect falls in I1, each with every continuation in I2 (see
    the module docstring): the I1 fires tallied, how many plans meet I1, the successes per
    continuation and the best I2 margin (V2 - 2 V1) among those that meet I1, with its plan ("best";
    None where none meets I1)."""
    if (why := refusal(cfg)) is not None:
        raise ValueError(why)
    net = network.generate(cfg, seed)
    if neurons == INTO_V1:
        neurons = into(net, net.v1)[:2]
        if not neurons:
            raise ValueError(f"--grid {INTO_V1}: seed {seed} has no excitatory edge from V_ctrl into V1")
    bad = [j for j in neurons if j not in net.ctrl]
    if bad or len(set(neurons)) != len(neurons) or not neurons:
        raise ValueError(f"--grid {','.join(map(str, neurons))}: distinct V_ctrl neurons, please "
                         f"(V_ctrl is {net.ctrl.tolist()})")
    m = Model(cfg, net)
    h, lo, hi = cfg.n_steps, cfg.controller.u_min, cfg.controller.u_max
    k = min(m.k_switch, h) - 2
    if k <= 0:
        raise ValueError(f"task.t_s = {cfg.task.t_s:g}: no input reaches V1 or V2 within I1 (it takes two steps)")
    digits = k * len(neurons)
    if levels is None:
        levels = max([2] + [n for n in range(2, 7) if n ** digits <= GRID_MAX])
    if levels < 2:
        raise ValueError(f"--levels {levels}: at least 2 (u_min and u_max)")
    if levels ** digits > GRID_MAX:
        raise ValueError(f"--grid: {levels}^{digits} = {levels ** digits:,} plans, over {GRID_MAX:,}: "
                         "fewer neurons or levels")
    plant, _ = episode.initialise(cfg, net, seed)
    v0, u0 = plant.state.v.copy(), plant.state.u.copy()
    in_i1 = targets_v1(1 + np.arange(h), m.k_switch, m.k_end)
    f0 = v0 >= cfg.neuron.v_peak
    seen = np.array([f0[net.v1].sum(), f0[net.v2].sum(), 0, 0], float)  # the fires at t = 0 fall in I1
    col = {int(j): i for i, j in enumerate(net.ctrl)}
    cols = [col[j] for j in neurons]
    vals = np.linspace(lo, hi, levels)
    conts = continuations(net)
    n = levels ** digits
    tally: dict[tuple[int, int], int] = {}
    met, wins, best = 0, dict.fromkeys(conts, 0), None
    for start in range(0, n, GRID_CHUNK):
        idx = np.arange(start, min(n, start + GRID_CHUNK))
        grid = vals[(idx[:, None] // levels ** np.arange(digits)) % levels].reshape(-1, k, len(neurons))
        plans = np.full((idx.size, h, net.ctrl.size), lo)
        plans[:, :k, cols] = grid
        c = whole_run_counts(seen, m.fires_exact(v0, u0, plans), in_i1)
        for key, cnt in zip(*np.unique(c[:, :2].astype(int), axis=0, return_counts=True)):
            tally[tuple(key)] = tally.get(tuple(key), 0) + int(cnt)
        ok = phase_met(c[:, 0], c[:, 1])
        met += int(ok.sum())
        for name, driven in conts.items():  # inputs from step k on act on I2 only: I1's counts stay
            p2 = plans[ok]
            p2[:, k:, [col[j] for j in driven]] = hi
            c2 = whole_run_counts(seen, m.fires_exact(v0, u0, p2), in_i1)
            wins[name] += int(meets_criterion(c2).sum())
            if c2.size:
                i = int(np.argmax(c2[:, 3] - 2 * c2[:, 2]))
                margin = int(c2[i, 3] - 2 * c2[i, 2])
                if best is None or margin > best["i2_margin"]:
                    best = {"i2_margin": margin, "continuation": name,
                            "fires": dict(zip(("v1_i1", "v2_i1", "v1_i2", "v2_i2"), c2[i].astype(int).tolist())),
                            "plan": p2[i]}
    return {"preset": cfg.name, "seed": seed, "neurons": neurons, "levels": vals.tolist(), "steps": k,
            "plans": n, "i1_fires": {f"{a}/{b}": c for (a, b), c in sorted(tally.items())}, "i1_met": met,
            "continuations": conts, "successes": wins, "best": best}


def _neurons(text: str) -> list[int] | str:
    if text == INTO_V1:
        return text
    try:
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: V_ctrl neurons, comma-separated (e.g. 7,0), or {INTO_V1}") from None


def _count(text: str) -> int:
    n = int(text)
    if n < 0:
        raise argparse.ArgumentTypeError(f"{text}: must be 0 or more")
    return n


def main(argv=None) -> int:
    from spikeloop.nodes.options import seeds_arg as parse_seeds

    ap = Parser(description=__doc__.split("\n")[0])
    ap.add_argument("preset")
    ap.add_argument("--seeds", type=parse_seeds, default=range(0, 20), metavar="A:B", help="seed range (default 0:20)")
    ap.add_argument("--generations", type=_count, help="at most this many (default 1000)")
    ap.add_argument("--restart", type=_count, help="another random start: the rng's second seed (default 0)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE")
    ap.add_argument("--pulses", type=int, metavar="J", help="scan the single pulses into V_ctrl neuron J instead")
    ap.add_argument("--grid", type=_neurons, metavar="J[,J...]",
                    help=f"try every plan of these V_ctrl neurons over I1 instead ({INTO_V1}: those with an "
                         "excitatory edge into V1, the first two)")
    ap.add_argument("--levels", type=_count,
                    help="--grid: input levels from u_min to u_max (default: the most, up to 6, within "
                         f"{GRID_MAX:,} plans)")
    ap.add_argument("--json", action="store_true", help="one JSON object per seed")
    a = ap.parse_args(argv)
    try:
        cfg = config.load(a.preset, a.overrides)
    except config.ConfigError as exc:
        ap.error(str(exc))
    if (why := refusal(cfg)) is not None:
        ap.error(why)
    if a.pulses is not None and a.grid is not None:
        ap.error("--pulses and --grid are two scans: give one")
    if a.levels is not None and a.grid is None:
        ap.error("--levels is the grid scan's (--grid)")
    if a.pulses is not None or a.grid is not None:
        given = [f for f in ("generations", "restart") if getattr(a, f) is not None]
        if given:
            scan = "--pulses" if a.pulses is not None else "--grid"
            ap.error(f"--{given[0]} is the search's, not the {'pulse' if scan == '--pulses' else 'grid'} scan's ({scan})")
        return _scan(cfg, a) if a.pulses is not None else _grid(cfg, a)
    a.generations = 1000 if a.generations is None else a.generations
    a.restart = 0 if a.restart is None else a.restart
    wins = done = 0
    try:
        for seed in a.seeds:
            r = search(cfg, seed, a.generations, a.restart)
            del r["plan"]
            wins, done = wins + r["success"], done + 1
            f = r["fires"]
            print(json.dumps(r) if a.json else
                  f"seed {seed}: {'won' if r['success'] else 'not won'} after {r['generations']} generations "
                  f"({r['seconds']:g} s), fires I1 V1/V2 {f['v1_i1']}/{f['v2_i1']}, I2 {f['v1_i2']}/{f['v2_i2']}"
                  + ("" if r["reachable"] else " (unreachable)"), flush=True)
    except KeyboardInterrupt:  # the seeds printed stand; the one in progress is dropped
        print(f"plan_oracle: interrupted after {done} of {len(a.seeds)} seeds", file=sys.stderr)
        return 130
    if not a.json:
        print(f"won {wins} of {len(a.seeds)}")
    return 0


def _each_seed(a, line_of) -> int:
    """Print line_of(seed) for every seed: a scan it cannot make is one line (exit 2), and on Ctrl-C the
    seeds printed stand."""
    done = 0
    try:
        for seed in a.seeds:
            print(line_of(seed), flush=True)
            done += 1
    except ValueError as exc:
        print(f"plan_oracle: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"plan_oracle: interrupted after {done} of {len(a.seeds)} seeds", file=sys.stderr)
        return 130
    return 0


def _scan(cfg: config.Config, a) -> int:
    def line_of(seed: int) -> str:
        r = pulse_scan(cfg, seed, a.pulses)
        if a.json:
            return json.dumps(r)
        heads = r["i1_met"]
        text = ", ".join(f"{k} {n}" for k, n in r["i1_fires"].items())
        line = f"seed {seed}: {r['pulses']} pulses into V_ctrl {a.pulses}, V1/V2 fires in I1: {text}"
        if heads:
            i2 = np.array([x["i2"] for x in heads])
            firsts = sorted({n for x in heads for n in x["v1_first_i2"]})
            quiet = sum(not x["v1_first_i2"] for x in heads)
            fired = sorted({n for x in heads for n in x["v1_i1"]})
            line += (f"; the {len(heads)} that meet I1 (firing V1 {fired} there) leave V1 "
                     f"{i2[:, 0].min()}-{i2[:, 0].max()} and V2 {i2[:, 1].min()}-{i2[:, 1].max()} fires in I2 "
                     f"(best V2 - 2 V1: {int((i2[:, 1] - 2 * i2[:, 0]).max())}); V1 {firsts} fire first there"
                     + (f", and on {quiet} V1 stays silent there" if quiet else ""))
        return line

    return _each_seed(a, line_of)


def _grid(cfg: config.Config, a) -> int:
    def line_of(seed: int) -> str:
        if a.grid == INTO_V1 and not into(net := network.generate(cfg, seed), net.v1):
            return (json.dumps({"preset": cfg.name, "seed": seed, "neurons": [], "plans": 0}) if a.json else
                    f"seed {seed}: no excitatory edge from V_ctrl into V1, no grid to scan")
        r = grid_scan(cfg, seed, a.grid, a.levels)
        best = r.pop("best")
        if a.json:
            return json.dumps({**r, "best": best and {**best, "plan": best["plan"].tolist()}})
        text = ", ".join(f"{k} {n}" for k, n in r["i1_fires"].items())
        line = (f"seed {seed}: {r['plans']:,} plans of V_ctrl {r['neurons']} over steps 0-{r['steps'] - 1} "
                f"({len(r['levels'])} levels), V1/V2 fires in I1: {text}; {r['i1_met']:,} meet I1")
        if best is not None:
            wins = ", ".join(f"{name} {r['continuations'][name]}: {w}" for name, w in r["successes"].items())
            f = best["fires"]
            line += (f"; successes, by what V_ctrl does in I2 (driven at u_max): {wins}; best V2 - 2 V1 in I2 "
                     f"{best['i2_margin']} (V1 {f['v1_i2']}, V2 {f['v2_i2']}; {best['continuation']})")
        return line

    return _each_seed(a, line_of)


if __name__ == "__main__":
    sys.exit(main())
