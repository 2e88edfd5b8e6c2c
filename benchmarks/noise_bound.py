"""What bounds control under process noise: the default controller against one that knows the noise.

For every seed, the default controller (exact network, in-process) on three
plants: the nominal one; the plant with process noise (``noise.current_std``),
planning as on the nominal one and planning against the noise's std
(``controller.noise_std``, "robust"); and the same noisy plant with a
**clairvoyant** controller, the default one told at every step the noise the
plant will add over its horizon.  A
clairvoyant controller cannot be built; it is a bound.  Where it succeeds and
the real one fails, a successful input existed for that very noise
realisation, and what the real controller lacks is the future noise, not a
model or a search; where it fails too, the noisy network itself leaves the
task out of reach, whatever the controller.

The robust run also rates, at every step, the plan it commits to on 256 noise
paths of its own that it never planned on: that plan's chance of success
were it followed open loop from there ("chance" below, at t = 0 and at the
switch to I2).  It reads nothing back into the controller, whose plans stay
bit-identical.  A re-planning controller can do better than the open-loop
chance of its plans, but where that chance is near 0 from t = 0 the
robust controller knew of no plan likely to succeed.

    python -m spikeloop.benchmarks.noise_bound [--presets paper-n15 paper-n30] [--seeds 0:10] [--std 1.0] [--set FIELD=VALUE ...]
"""

from __future__ import annotations

import sys

import numpy as np

from spikeloop import config, controllers, episode, mpc
from spikeloop.config import Config
from spikeloop.network import Network
from spikeloop.objective import meets_criterion
from spikeloop.plant import process_noise_rng
from spikeloop.nodes.options import Parser

HELD_OUT_PATHS = 256
PROBE_STREAM = 0x70726F62  # the held-out paths' own stream, apart from the controller's


def future_noise(plant_cfg: Config, n: int, seed: int) -> np.ndarray:
    """The process noise the plant of `seed` adds at each of its steps, initialisation included: (steps, n)."""
    rng = process_noise_rng(plant_cfg, seed)
    std = plant_cfg.noise.current_std
    return np.array([rng.normal(0.0, std, n) for _ in range(plant_cfg.init.steps + plant_cfg.n_steps)])


class Clairvoyant(mpc.DefaultMPC):
    """The default controller, scoring every plan on the noise the plant will add (a bound, not a controller)."""

    name = "clairvoyant"

    def __init__(self, cfg: Config, net: Network, seed: int, plant_cfg: Config):
        super().__init__(cfg, net, seed)
        self.noise = future_noise(plant_cfg, net.n, seed)
        self.k0 = plant_cfg.init.steps

    def predict(self, k: int, v, u, plans: np.ndarray) -> np.ndarray:
        noise = self.noise[self.k0 + k:self.k0 + k + plans.shape[1]]
        return self.model.rollout_exact(v, u, plans, keep=False, noise=noise)[0]


class Probed(mpc.DefaultMPC):
    """The default controller, unchanged, that also rates the plan it commits to at every step on
    HELD_OUT_PATHS noise paths of its own (std `std`): `chances`, one per step."""

    name = "probed"

    def __init__(self, cfg: Config, net: Network, seed: int, std: float, runs: list):
        super().__init__(cfg, net, seed)
        self.std = std
        runs.append(self)  # where the benchmark reads `chances` back after the episode

    def reset(self) -> None:
        super().reset()
        self.chances: list[float] = []
        self.probe_rng = np.random.default_rng([*self.seed, PROBE_STREAM])

    def act(self, k: int, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        out = super().act(k, v, u)
        hz = self.plan.shape[0]
        noise = self.probe_rng.normal(0.0, self.std, (hz, HELD_OUT_PATHS, v.size))
        plans = np.broadcast_to(self.plan, (HELD_OUT_PATHS, *self.plan.shape))
        fires = self.model.rollout_exact(np.asarray(v, np.float64), np.asarray(u, np.float64), plans,
                                         keep=False, noise=noise)[0]
        self.chances.append(float(meets_criterion(self.counts(k, fires)).mean()))
        return out


def bench(presets, seeds: range, std: float = 1.0, log=None, sets=()) -> dict:
    """sets: config overrides (FIELD=VALUE) of every run, the plant's and the controller's."""
    rows = []
    for preset in presets:
        cfg = config.load(preset, list(sets))
        noisy = config.load(preset, list(sets) + [f"noise.current_std={std!r}"])
        robust = config.load(preset, list(sets) + [f"controller.noise_std={std!r}"])
        probes: list[Probed] = []
        controllers.register("clairvoyant", lambda c, net, seed, noisy=noisy: Clairvoyant(c, net, seed, noisy))
        controllers.register("probed", lambda c, net, seed: Probed(c, net, seed, std, probes))
        try:
            rows += [run_seed(preset, seed, cfg, noisy, robust, log, probes) for seed in seeds]
        finally:
            controllers.REGISTRY.pop("clairvoyant", None)
            controllers.REGISTRY.pop("probed", None)
    return {"std": std, "rows": rows}


CASES = ("nominal", "noisy", "robust", "clairvoyant")


def run_seed(preset: str, seed: int, cfg: Config, noisy: Config, robust: Config, log=None,
             probes: list | None = None) -> dict:
    """One seed's runs: nominal plant; noisy plant, with the controller planning as on the nominal one,
    with it planning against the noise (robust: its config, its plans rated on held-out paths where
    `probes` is given, "probed" registered) and with the clairvoyant controller."""
    row = {"preset": preset, "seed": seed}
    runs = (("nominal", cfg, None, None), ("noisy", cfg, noisy, None),
            ("robust", robust, noisy, None if probes is None else "probed"), ("clairvoyant", cfg, noisy, "clairvoyant"))
    for case, ctl_cfg, plant_cfg, name in runs:
        ep = episode.run(ctl_cfg, seed, name, plant_cfg=plant_cfg)
        row[case] = {"success": ep.success, "objective": ep.objective, "fires": ep.fires.as_dict()}
        if name == "probed":
            row[case]["chance"] = probes.pop().chances
            row[case]["switch_step"] = ctl_cfg.switch_step
    if log:
        log(f"noise_bound: {preset} seed {seed}: " + ", ".join(
            f"{c} {'yes' if row[c]['success'] else 'no'} ({row[c]['objective']})" for c in CASES))
    return row


def format_rows(r: dict) -> list[str]:
    lines = [f"process noise current_std = {r['std']:g}: success (objective) per seed; chance: the open-loop "
             f"chance of success of the robust controller's plan on {HELD_OUT_PATHS} held-out paths, at t = 0 "
             "and at the switch to I2",
             f"{'preset':<10} {'seed':>4}" + "".join(f"  {c:>11}" for c in CASES) + f"  {'chance':>11}"]
    for x in r["rows"]:
        cells = [f"{'yes' if x[c]['success'] else 'no'} ({x[c]['objective']})" for c in CASES]
        ch = x["robust"].get("chance")
        at = min(x["robust"].get("switch_step", 0), len(ch) - 1) if ch else 0
        cells.append(f"{ch[0]:.2f} / {ch[at]:.2f}" if ch else "-")
        lines.append(f"{x['preset']:<10} {x['seed']:>4}" + "".join(f"  {c:>11}" for c in cells))
    for preset in dict.fromkeys(x["preset"] for x in r["rows"]):
        rs = [x for x in r["rows"] if x["preset"] == preset]
        tot = "  ".join(f"{c} {sum(x[c]['success'] for x in rs)}/{len(rs)}" for c in CASES)
        lines.append(f"{preset}: {tot}")
    return lines


def main(argv=None) -> int:
    from spikeloop.nodes.options import seeds_arg as parse_seeds

    ap = Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["paper-n15", "paper-n30"])
    ap.add_argument("--seeds", type=parse_seeds, default=range(0, 10), metavar="A:B")
    ap.add_argument("--std", type=float, default=1.0, help="noise.current_std of the noisy plant (> 0)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a config override of every run, the plant's and the controller's (repeatable)")
    args = ap.parse_args(argv)
    if not args.std > 0 or not np.isfinite(args.std):
        ap.error(f"--std must be a positive number, got {args.std:g}")
    for item in args.set:  # the columns are defined by these: a --set of them would blur them
        field = item.split("=", 1)[0].strip()
        if field in ("noise.current_std", "controller.noise_std"):
            ap.error(f"--set {field}: the columns set it (from --std)")
    for preset in args.presets:  # a bad preset is one line before any run
        try:
            config.load(preset, args.set)
        except config.ConfigError as exc:
            ap.error(str(exc))
    try:
        r = bench(args.presets, args.seeds, args.std, log=lambda m: print(m, file=sys.stderr, flush=True),
                  sets=args.set)
    except KeyboardInterrupt:
        print("noise_bound: interrupted", file=sys.stderr)
        return 130
    print("\n".join(format_rows(r)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
