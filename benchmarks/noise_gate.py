"""A feedback rule in I1 under process noise: the robust controller against itself holding every input once I1 is met.

The robust controller (``controller.noise_std``) scores open-loop plans on
sampled noise paths, but it re-plans at every step.  "Drive V1 until it fires,
then stop" is a feedback policy that an open-loop score cannot represent: on
the paths where V1 fires early, the plan's later drive ignites it.  The gated
controller here adds that rule, in its sampled rollouts (every path by its
own predicted fires) and in what it sends: every input whose first effect on
V1 and V2 falls in I1 (those of the steps before T_s - GATE_LEAD: an input
reaches V_ctrl a step later and V1/V2 two; charge left in V_ctrl can act on
I2 too) is held at u_min once the run's fires so far meet I1's criterion.
Everything else is the robust controller's, which it needs: without
``controller.noise_std`` its plans would be scored without the rule.
It is an experiment, not a controller of spikeloop: measured in README.md
("The unknown plant"), it does not close the gap to the nominal plant.

With ``--into-v1`` a third column holds only the V_ctrl neurons with an
excitatory edge into V1, leaving the drive of the others (into V2) alone.

    python -m spikeloop.benchmarks.noise_gate [--presets paper-n15 paper-n30] [--seeds 0:10] [--std 1.0] [--into-v1] [--json]
"""

from __future__ import annotations

import json
import sys

import numpy as np

from spikeloop import config, controllers, episode, mpc, network
from spikeloop.objective import phase_met, targets_v1
from spikeloop.nodes.options import Parser

GATE_LEAD = 2  # an input at step s reaches V1 and V2 at s + 2


class Gated(mpc.DefaultMPC):
    """The robust controller that holds every input whose first effect falls in I1 once I1's criterion is met."""

    name = "noise-gated"

    def __init__(self, cfg, net, seed):
        if not cfg.controller.noise_std > 0:
            raise ValueError("noise-gated: needs controller.noise_std > 0 (its rule is in the robust score's rollouts)")
        super().__init__(cfg, net, seed)

    def reset(self) -> None:
        super().reset()
        self.held = self.held_neurons()

    def held_neurons(self) -> np.ndarray:
        """Which V_ctrl neurons the rule holds (a bool per plan column): all of them."""
        return np.ones(self.net.ctrl.size, dtype=bool)

    def gated_steps(self, k: int, hz: int) -> np.ndarray:
        """Which of the inputs at k..k+hz-1 first reach V1 and V2 within I1 (the rule may hold them)."""
        return (k + np.arange(hz)) < self.model.k_switch - GATE_LEAD

    def gated_fires(self, k: int, v, u, plans: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """rollout_exact's fires (B, H, 2) of plans from step k, each row holding its gated inputs at
        u_min from the step on which its fires so far (observed and its own predicted) meet I1."""
        m = self.model
        gate = self.gated_steps(k, plans.shape[1])
        in_i1 = targets_v1(k + 1 + np.arange(plans.shape[1]), m.k_switch, m.k_end)

        def rule(h, rows, fires):
            if not gate[h]:
                return rows
            c = self.seen[:2] + fires[:, in_i1[:h]].sum(1)  # the run's V1, V2 fires in I1 so far
            return np.where(phase_met(c[:, 0], c[:, 1])[:, None] & self.held, self.lo, rows)

        return m.rollout_exact(v, u, plans, keep=False, noise=noise, feedback=rule)[0]

    def path_fires(self, k: int, v, u, plans: np.ndarray, noise: np.ndarray) -> np.ndarray:
        return self.gated_fires(k, v, u, plans, noise)  # the robust score, on the gated rollout

    def act(self, k: int, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        out = super().act(k, v, u)
        if self.gated_steps(k, 1)[0] and phase_met(self.seen[0], self.seen[1]):
            out = np.where(self.held, self.lo, out)
        return out


class GatedIntoV1(Gated):
    """The same rule holding only the V_ctrl neurons with an excitatory edge into V1."""

    name = "noise-gated-v1"

    def held_neurons(self) -> np.ndarray:
        return np.isin(self.net.ctrl, network.ctrl_into(self.net, self.net.v1))


def bench(presets, seeds, std: float = 1.0, log=None, into_v1: bool = False) -> list[dict]:
    """Robust and gated (and with `into_v1` gated-v1, GatedIntoV1) on the noisy plant of every seed:
    a row per (preset, seed)."""
    rows = []
    cases = [("robust", None), ("gated", Gated)] + ([("gated-v1", GatedIntoV1)] if into_v1 else [])
    for _, cls in cases[1:]:
        controllers.register(cls.name, cls)
    try:
        for preset in presets:
            robust = config.load(preset, [f"controller.noise_std={std!r}"])
            noisy = config.load(preset, [f"noise.current_std={std!r}"])
            for seed in seeds:
                row = {"preset": preset, "seed": seed}
                for case, cls in cases:
                    ep = episode.run(robust, seed, cls and cls.name, plant_cfg=noisy)
                    row[case] = {"success": ep.success, "objective": ep.objective, "fires": ep.fires.as_dict()}
                if log:
                    log(json.dumps(row))
                rows.append(row)
    finally:
        for _, cls in cases[1:]:
            controllers.REGISTRY.pop(cls.name, None)
    return rows


def main(argv=None) -> int:
    from spikeloop.nodes.options import seeds_arg as parse_seeds

    ap = Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["paper-n15", "paper-n30"])
    ap.add_argument("--seeds", type=parse_seeds, default=range(0, 10), metavar="A:B")
    ap.add_argument("--std", type=float, default=1.0, help="noise.current_std of the noisy plant (> 0)")
    ap.add_argument("--into-v1", action="store_true",
                    help="a third column: the rule holding only the V_ctrl neurons with an excitatory edge into V1")
    ap.add_argument("--json", action="store_true", help="a JSON line per seed on stdout, not the log on stderr")
    args = ap.parse_args(argv)
    if not args.std > 0 or not np.isfinite(args.std):
        ap.error(f"--std must be a positive number, got {args.std:g}")
    for preset in args.presets:
        try:
            config.load(preset)
        except config.ConfigError as exc:
            ap.error(str(exc))
    out = sys.stdout if args.json else sys.stderr
    try:
        rows = bench(args.presets, args.seeds, args.std, log=lambda m: print(m, file=out, flush=True),
                     into_v1=args.into_v1)
    except KeyboardInterrupt:
        print("noise_gate: interrupted", file=sys.stderr)
        return 130
    if not args.json:
        for preset in args.presets:
            rs = [r for r in rows if r["preset"] == preset]
            cols = [c for c in ("robust", "gated", "gated-v1") if rs and c in rs[0]]
            print(f"{preset} seeds {args.seeds.start}:{args.seeds.stop}, noise.current_std={args.std:g}: "
                  + ", ".join(f"{c} {sum(r[c]['success'] for r in rs)}/{len(rs)}" for c in cols))
    return 0


if __name__ == "__main__":
    sys.exit(main())
