"""Controller quality and solve time over a seed range, one line per variant.

Like ``spikeloop evaluate`` but without the no-control baseline runs, so that
ablations on validation seeds stay cheap:

    python benchmarks/controller_quality.py paper-n30 --seeds 100:130 \
        --variant base= --variant no_events=controller.event_tolerance=-1

Each ``--variant NAME=FIELD=VALUE[,FIELD=VALUE..]`` is one set of overrides
(empty after the first '=' for the config as it is).  Solve times are pooled
over all steps of all seeds, as ``spikeloop evaluate`` pools them.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import torch

from spikeloop import config, episode
from spikeloop.tools.evaluate import parse_seeds
from spikeloop.nodes.options import Parser


def run_variant(preset: str, seeds: range, overrides: list[str], controller: str | None) -> dict:
    cfg = config.load(preset, overrides)
    objs, succ, times, failed = [], [], [], []
    for s in seeds:
        ep = episode.run(cfg, s, controller)
        objs.append(ep.objective)
        succ.append(ep.success)
        times.append(ep.solve_ms)
        if not ep.success:
            failed.append(s)
    t = np.concatenate(times)
    first = np.array([x[0] for x in times])
    return {
        "success": float(np.mean(succ)),
        "median_objective": float(np.median(objs)),
        "median_ms": float(np.median(t)),
        "p99_ms": float(np.percentile(t, 99)),
        "median_first_ms": float(np.median(first)),
        "failed": failed,
    }


def main(argv=None) -> int:
    ap = Parser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--seeds", default="100:130")
    ap.add_argument("--controller", default=None)
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=OVERRIDES")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    seeds = parse_seeds(args.seeds)
    for spec in args.variant or ["base="]:
        name, _, rest = spec.partition("=")
        res = run_variant(args.config, seeds, [o for o in rest.split(",") if o], args.controller)
        if args.json:
            print(json.dumps({"variant": name, **res}))
        else:
            print(
                f"{name:<24} success {100 * res['success']:5.1f} %  obj {res['median_objective']:5.1f}  "
                f"ms median {res['median_ms']:8.3f}  p99 {res['p99_ms']:8.2f}  first {res['median_first_ms']:8.1f}  "
                f"failed {res['failed']}"
            )
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
