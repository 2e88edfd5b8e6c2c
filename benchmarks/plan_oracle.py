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
    python -m spikeloop.benchmarks.plan_oracle PRESET --seeds A:B --grid J[,J ...]|into-v1 [--levels L] [--set FIELD=VALUE ...] [--json]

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
succeed with each continuation and with any.  Exhaustive over that grid, so
where it finds no success, none exists among those plans; other neurons,
levels or continuations stay untried.  It scans one I1 and one I2 (task.t_e =
2 task.t_s, as in the paper) and refuses other schedules.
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
from spikeloop.nodes import console
from spikeloop.nodes.options import Parser

PLANS = 512
PULSE_LEVELS = 501
ELITE = 64
BATCH = 256  # plans a rollout
GRID_MAX = 1 << 22  # plans a grid scan may try (about a minute a seed at N = 30)
GRID_CHUNK = 4096
# What the V_ctrl neurons do in I2 after a grid plan: which of them are driven at u_max, the rest held
# at u_min (below rest: an inhibiting input, not none)
CONTINUATIONS = ("held at u_min", "into V2", "all but into V1", "all")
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


class ScanError(ValueError):
    """What a search or scan cannot do, in one line."""


class GridTooLarge(ScanError):
    pass


def refusal(cfg: config.Config) -> str | None:
    """Why the search cannot rank plans on this plant, or None."""
    differs = [f"{k}={v:g}" for k, v in (("neuron.jitter", cfg.neuron.jitter), ("noise.current_std", cfg.noise.current_std),
                                          ("noise.v_std", cfg.noise.v_std)) if v]
    if differs:
        return f"{', '.join(differs)}: the search ranks plans on the noiseless nominal model, which is not this plant"
    return None


def start_state(cfg: config.Config, net: network.Network, seed: int):
    """The model, the plant's state at t = 0, the V1 and V2 fires seen there (they fall in I1, as the run
    counts them: (V1, V2, 0, 0)) and which predicted steps, v[1..n_steps], fall in I1."""
    plant, _ = episode.initialise(cfg, net, seed)
    v0, u0 = plant.state.v.copy(), plant.state.u.copy()
    m = Model(cfg, net)
    f0 = v0 >= cfg.neuron.v_peak
    seen = np.array([f0[net.v1].sum(), f0[net.v2].sum(), 0, 0], float)
    return m, v0, u0, seen, targets_v1(1 + np.arange(cfg.n_steps), m.k_switch, m.k_end)


def fires_dict(counts: np.ndarray) -> dict[str, int]:
    """One plan's whole-run counts (4,) as Fires.as_dict() names them."""
    return dict(zip(("v1_i1", "v2_i1", "v1_i2", "v2_i2"), counts.astype(int).tolist()))


def search(cfg: config.Config, seed: int, generations: int, restart: int = 0) -> dict:
    """The best plan found for `seed` in `generations` (fewer where one succeeds), its fires and
    its input ("plan", (steps, V_ctrl), to replay it)."""
    if (why := refusal(cfg)) is not None:
        raise ScanError(why)
    net = network.generate(cfg, seed)
    m, v0, u0, seen, in_i1 = start_state(cfg, net, seed)
    h, lo, hi = cfg.n_steps, cfg.controller.u_min, cfg.controller.u_max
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
            "generations": g, "fires": fires_dict(c[i]),
            "reachable": network.reachable(net), "seconds": round(time.perf_counter() - t0, 1), "plan": pop[i]}


def pulse_scan(cfg: config.Config, seed: int, neuron: int) -> dict:
    """Every single pulse into V_ctrl `neuron` (see the module docstring): its I1 fires, tallied, and for
    each pulse that meets I1's criterion the V1 neurons it fires there, its I2 fires (V1, V2) and the
    V1 neurons that fire first in I2 (none where V1 stays silent there)."""
    if (why := refusal(cfg)) is not None:
        raise ScanError(why)
    net = network.generate(cfg, seed)
    if neuron not in net.ctrl:
        raise ScanError(f"--pulses {neuron}: not a V_ctrl neuron (V_ctrl is {net.ctrl.tolist()})")
    m, v0, u0, seen4, i1 = start_state(cfg, net, seed)
    h, lo, hi = cfg.n_steps, cfg.controller.u_min, cfg.controller.u_max
    col = int(np.flatnonzero(net.ctrl == neuron)[0])
    starts = range(max(0, min(m.k_switch, h) - 2))
    if not starts:
        raise ScanError(f"task.t_s = {cfg.task.t_s:g}: no input reaches V1 or V2 within I1 (it takes two steps)")
    shapes = [(k, w, a) for k in starts for w in range(1, 5) for a in np.linspace(lo, hi, PULSE_LEVELS)]
    seen = (int(seen4[0]), int(seen4[1]))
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


def continuations(net: network.Network) -> dict[str, list[int]]:
    """CONTINUATIONS: name -> the V_ctrl neurons driven at u_max in I2 ("into V2": those with an
    excitatory edge into V2; "all but into V1": all but those with one into V1)."""
    v1, ctrl = network.ctrl_into(net, net.v1).tolist(), net.ctrl.tolist()
    driven = ([], network.ctrl_into(net, net.v2).tolist(), [j for j in ctrl if j not in v1], ctrl)
    return dict(zip(CONTINUATIONS, driven))


def grid_scan(cfg: config.Config, seed: int, neurons: list[int] | str, levels: int | None = None) -> dict:
    """Every plan of V_ctrl `neurons` (or INTO_V1) on `levels` levels (None: the most up to 6 within
    GRID_MAX) over the steps whose first effect falls in I1, each with every continuation in I2 (see
    the module docstring): the I1 fires tallied, how many plans meet I1, how many of those succeed
    with each continuation and with any ("successes", "any"), and the best of them, a success where
    there is one and then the largest I2 margin (V2 - 2 V1), with its plan ("best"; None where no
    plan meets I1)."""
    if (why := refusal(cfg)) is not None:
        raise ScanError(why)
    net = network.generate(cfg, seed)
    if neurons == INTO_V1:
        neurons = network.ctrl_into(net, net.v1)[:2].tolist()
        if not neurons:
            raise ScanError(f"--grid {INTO_V1}: no excitatory edge from V_ctrl into V1")
    bad = [j for j in neurons if j not in net.ctrl]
    if bad or len(set(neurons)) != len(neurons) or not neurons:
        raise ScanError(f"--grid {','.join(map(str, neurons))}: distinct V_ctrl neurons, please "
                        f"(V_ctrl is {net.ctrl.tolist()})")
    m, v0, u0, seen, in_i1 = start_state(cfg, net, seed)
    h, lo, hi = cfg.n_steps, cfg.controller.u_min, cfg.controller.u_max
    if h != 2 * m.k_switch:  # with more phases a continuation would drive a later I1 too
        raise ScanError(f"--grid scans one I1 and one I2: task.t_e must be twice task.t_s "
                        f"(here {cfg.task.t_s:g} and {cfg.task.t_e:g})")
    k = m.k_switch - 2
    if k <= 0:
        raise ScanError(f"task.t_s = {cfg.task.t_s:g}: no input reaches V1 or V2 within I1 (it takes two steps)")
    digits = k * len(neurons)
    if levels is None:
        levels = max([2] + [n for n in range(2, 7) if n ** digits <= GRID_MAX])
    if levels < 2:
        raise ScanError(f"--levels {levels}: at least 2 (u_min and u_max)")
    n = levels ** digits
    if n > GRID_MAX:
        size = f"{n:,}" if n < 10 ** 15 else "over 10^15"
        raise GridTooLarge(f"--grid V_ctrl {neurons} at {levels} levels over {k} steps: {levels}^{digits} = {size} "
                           f"plans, over {GRID_MAX:,}: fewer neurons" + ("" if levels == 2 else " or levels"))
    col = {int(j): i for i, j in enumerate(net.ctrl)}
    vals = np.linspace(lo, hi, levels)
    conts = continuations(net)
    tally: dict[tuple[int, int], int] = {}
    met, wins, anyway, best = 0, dict.fromkeys(conts, 0), 0, None
    for start in range(0, n, GRID_CHUNK):
        idx = np.arange(start, min(n, start + GRID_CHUNK))
        grid = vals[(idx[:, None] // levels ** np.arange(digits)) % levels].reshape(-1, k, len(neurons))
        plans = np.full((idx.size, h, net.ctrl.size), lo)
        plans[:, :k, [col[j] for j in neurons]] = grid
        c = whole_run_counts(seen, m.fires_exact(v0, u0, plans), in_i1)
        for key, cnt in zip(*np.unique(c[:, :2].astype(int), axis=0, return_counts=True)):
            tally[tuple(key)] = tally.get(tuple(key), 0) + int(cnt)
        ok = phase_met(c[:, 0], c[:, 1])
        met += int(ok.sum())
        won = np.zeros(int(ok.sum()), bool)
        for name, driven in conts.items():  # inputs from step k on act on I2 only: I1's counts stay
            p2 = plans[ok]
            p2[:, k:, [col[j] for j in driven]] = hi
            c2 = c[ok] if not driven else whole_run_counts(seen, m.fires_exact(v0, u0, p2), in_i1)
            good = meets_criterion(c2)
            wins[name] += int(good.sum())
            won |= good
            if c2.size:
                margin = c2[:, 3] - 2 * c2[:, 2]
                i = int(np.argmax(good * 10 ** 6 + margin))  # a success first, then the largest margin
                if best is None or (bool(good[i]), margin[i]) > (best["success"], best["i2_margin"]):
                    best = {"success": bool(good[i]), "i2_margin": int(margin[i]), "continuation": name,
                            "fires": fires_dict(c2[i]), "plan": p2[i]}
        anyway += int(won.sum())
    return {"preset": cfg.name, "seed": seed, "neurons": neurons, "levels": vals.tolist(), "steps": k,
            "plans": n, "i1_fires": {f"{a}/{b}": c for (a, b), c in sorted(tally.items())}, "i1_met": met,
            "continuations": conts, "successes": wins, "any": anyway, "best": best}


def _neurons(text: str) -> list[int] | str:
    if text == INTO_V1:
        return text
    try:
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: V_ctrl neurons, comma-separated (e.g. 7,0), or {INTO_V1}") from None


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: a whole number") from None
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
    console.survive_closed_pipe()  # `plan_oracle ... | head` ends quietly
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
    except ScanError as exc:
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
        try:
            r = grid_scan(cfg, seed, a.grid, a.levels)
        except ScanError as exc:  # into-v1 picks other neurons per seed: this seed's, not the scan's
            net = network.generate(cfg, seed)
            ways = network.ctrl_into(net, net.v1)[:2].tolist()
            if a.grid != INTO_V1 or (ways and not isinstance(exc, GridTooLarge)):
                raise
            empty = {"preset": cfg.name, "seed": seed, "neurons": ways, "levels": [], "steps": 0,
                     "plans": 0, "i1_fires": {}, "i1_met": 0, "continuations": {}, "successes": {}, "any": 0,
                     "best": None, "not_scanned": str(exc)}
            return json.dumps(empty) if a.json else f"seed {seed}: not scanned: {exc}"
        best = r.pop("best")
        if a.json:
            return json.dumps({**r, "best": best and {**best, "plan": best["plan"].tolist()}})
        text = ", ".join(f"{k} {n}" for k, n in r["i1_fires"].items())
        line = (f"seed {seed}: {r['plans']:,} plans of V_ctrl {r['neurons']} over steps 0-{r['steps'] - 1} "
                f"({len(r['levels'])} levels), V1/V2 fires in I1: {text}; {r['i1_met']:,} meet I1")
        if best is not None:
            wins = ", ".join(f"{name} {r['continuations'][name]}: {w}" for name, w in r["successes"].items())
            f = best["fires"]
            line += (f"; successes, by what V_ctrl does in I2 (driven at u_max): {wins}; with any: {r['any']:,}; "
                     f"best V2 - 2 V1 in I2 {best['i2_margin']} (V1 {f['v1_i2']}, V2 {f['v2_i2']}; "
                     f"{best['continuation']})")
        return line

    return _each_seed(a, line_of)


if __name__ == "__main__":
    sys.exit(main())
