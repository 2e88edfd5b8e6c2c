"""`spikeloop identify REC.mcap --out MODEL.json`: a network model from what a recording measured.

The model (edges, a weight per edge, a, b, c, d per neuron) is estimated from
the recorded potentials and applied currents alone (spikeloop.identify); of
the recording's metadata only the task's definition is used: the number of
neurons, V_ctrl, V1 and V2, v_peak, dt and the synapse's sigma and v_half,
which are not estimated.  The last --holdout of the steps is left out of the
fit and predicts v one step ahead, the fit quality printed.  With --truth
(a recording of a plant that is not private, or a preset with --seed) the
model is compared with the true network: edge precision and recall, weight
and parameter errors.  MODEL.json is what ``spikeloop controller --model``
and ``spikeloop run --model`` plan with.  A recording its recorder did not
finish (`info` says TRUNCATED) is refused unless --allow-truncated is given:
its model would come from the part of the run before the cut.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from spikeloop import config, identify, izhikevich
from spikeloop.messages import Currents, Keys, Potentials
from spikeloop.network import generate
from spikeloop.nodes import console, options
from spikeloop.plant import jittered_params

from .outputs import OVERWRITE_HELP, Output, OutputError
from .recording import RecordingError, StepFilter, open_recording


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="an MCAP file written by spikeloop recorder (e.g. of `spikeloop run PRESET --controller random`)")
    p.add_argument("--out", required=True, type=Path, metavar="MODEL.json", help="model to write")
    p.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    p.add_argument("--holdout", type=float, default=0.2, metavar="F", help="fraction of the steps held out (default 0.2)")
    p.add_argument("--truth", default=None, metavar="REC_OR_PRESET", help="compare with this network (evaluation only)")
    p.add_argument("--seed", type=options.seed_arg, default=None, help="--truth PRESET: its network seed (default 0)")
    p.add_argument("--truth-set", dest="truth_sets", action="append", default=[], metavar="FIELD=VALUE",
                   help="--truth PRESET: the plant's --set overrides (e.g. neuron.jitter=0.1), so its neurons are the plant's")
    p.add_argument("--allow-truncated", action="store_true",
                   help="fit a recording its recorder did not finish (a killed recorder, a cut copy): the steps it holds")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def check_args(args: argparse.Namespace) -> str | None:
    if not 0 <= args.holdout < 0.9:
        return f"--holdout {args.holdout:g}: must be in [0, 0.9)"
    given = [o for o, v in (("--seed", args.seed is not None), ("--truth-set", args.truth_sets)) if v]
    if given and (args.truth is None or args.truth.endswith(".mcap")):
        # a recording names its own network and neurons: these would be ignored without a word
        return f"{' and '.join(given)} appl{'y' if len(given) > 1 else 'ies'} to --truth PRESET only"
    return None


def measured(rec) -> tuple[np.ndarray, np.ndarray, object]:
    """v (T + 1, n) and the external currents (T, n) of every step from the start, up to the first gap."""
    meta = rec.run()
    cfg, net, keys = meta.config, meta.network, Keys(meta.prefix)
    k0, n = cfg.init.steps, net.n
    total = k0 + cfg.n_steps
    v = np.full((total + 1, n), np.nan)
    i_ext = np.full((total, n), np.nan)
    steps = StepFilter(cfg, n)
    bar = console.progress(total=rec.message_count, desc="reading", unit="msg")  # every message is read past
    for r, msg in rec.iter_decoded([keys.potentials, keys.applied]):
        bar.update(1)
        if isinstance(msg, Potentials) and (at := steps.potential(msg)) is not None:
            v[at[1] if at[0] == "init" else k0 + at[1]] = msg.v
        elif isinstance(msg, Currents) and 0 <= int(msg.step) < total and np.isnan(i_ext[int(msg.step), 0]):
            row = i_ext[int(msg.step)]
            row[:] = 0.0  # the plant applies nothing to a neuron a Currents message does not name
            row[msg.neurons.astype(np.int64)] = msg.amplitude
    bar.n = bar.total or bar.n
    bar.close()
    complete = np.isfinite(v).all(1)[:-1] & np.isfinite(i_ext).all(1) & np.isfinite(v).all(1)[1:]
    end = int(np.argmin(complete)) if not complete.all() else total
    if end < 20:
        raise RecordingError(f"{rec.path}: only {end} complete steps from the start (potentials and applied currents); "
                             "identification needs a run of at least 20")
    return v[: end + 1], i_ext[:end], meta


def truth_of(args: argparse.Namespace, n: int):
    """The true network and neuron parameters named by --truth."""
    if args.truth.endswith(".mcap"):
        meta = open_recording(args.truth).run()
        if meta.config.plant.private:
            raise RecordingError(f"{args.truth}: a private plant's recording holds no network; give --truth PRESET --seed S")
        cfg, net, seed = meta.config, meta.network, int(meta.seed)
    else:
        cfg, seed = config.load(args.truth, args.truth_sets), 0 if args.seed is None else args.seed
        net = generate(cfg, seed)
    if net.n != n:
        raise config.ConfigError(f"--truth {args.truth}: {net.n} neurons, the recording {n}")
    return net, jittered_params(cfg, n, seed)


def render(out: dict) -> str:
    q = out["fit"]
    lines = [f"model of {out['n']} neurons from {out['steps']} steps: {q['edges']} edges "
             f"(fitted on {q['fit_steps']} steps), written to {out['model']}"]
    if out.get("truncated"):
        lines.append(f"the recording is {out['truncated']}: the steps before the cut only")
    if "holdout_rmse_mv" not in q:
        why = ("--holdout 0" if "holdout_steps" not in q else
               f"its {q['holdout_steps']} held-out steps are too few: the model's u needs 100 to settle")
        lines.append(f"held-out one-step prediction of v: none ({why})")
    else:
        lines.append(f"held-out one-step prediction of v over {q['holdout_steps']} steps: RMSE {q['holdout_rmse_mv']:.3g}, "
                     f"median |error| {q['holdout_median_abs_mv']:.3g} (holding v instead: RMSE {q['holdout_rmse_hold_mv']:.3g})")
    if q["silent_neurons"]:
        lines.append(f"silent neurons (too few fires: their out-edges cannot be identified): {q['silent_neurons']}"
                     + ("" if out.get("stimulated_start") else "; a recording whose start drives every neuron finds them: "
                        + " ".join(f"--set {o}" for o in identify.STIMULATED_START)))
    if "current_noise_std" in q:
        cur, vs = q["current_noise_std"], q["v_noise_std"]
        if cur > identify.V_NOISE_LEAK * vs + 0.05:
            hint = f" (to plan against the current's: --set controller.noise_std={cur:.2g})"
        elif cur > 0.05:
            hint = " (measurement noise alone reads as a current std this large: no process noise is told)"
        else:
            hint = ""
        lines.append(f"noise told from the residuals: current std {cur:.2g}, v std {vs:.2g}{hint}")
    else:
        lines.append(f"noise: not told from {q['fit_steps']} fitted steps (it takes {identify.NOISE_MIN_STEPS})")
    if "truth" in out:
        t = out["truth"]
        lines.append(f"against {out['truth_of']}: precision {t['precision']:.3f}, recall {t['recall']:.3f}"
                     + (f" (of identifiable edges {t['recall_identifiable']:.3f})" if "recall_identifiable" in t else "")
                     + (f", weight error mean {t['weight_mae']:.3g} max {t['weight_max_error']:.3g}" if "weight_mae" in t else "")
                     + "".join(f", {k[0]} {t[k] * 100:.2g} %" for k in ("a_rel_error", "b_rel_error", "c_rel_error", "d_rel_error") if k in t))
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    try:
        if Path(args.out).resolve() == Path(args.recording).resolve():
            raise OutputError("--out must not be the recording it reads")
        output = Output(args.out, args.overwrite)
        rec = open_recording(args.recording)
        if rec.truncated and not args.allow_truncated:
            raise RecordingError(f"{rec.path} is {rec.truncated}: a model of the part of the run it holds; "
                                 "pass --allow-truncated to fit that")
        v, i_ext, meta = measured(rec)
        cfg, net = meta.config, meta.network
        fit = identify.identify(v, i_ext, net.ctrl, net.v1, net.v2, v_peak=cfg.neuron.v_peak, dt=cfg.neuron.dt,
                                synapse=izhikevich.synapse_from(cfg), holdout=args.holdout)
        out = {"model": str(args.out), "n": int(net.n), "steps": int(i_ext.shape[0]), "fit": fit.quality,
               "stimulated_start": identify.stimulated_start(cfg.init), "truncated": rec.truncated}
        if args.truth:
            truth, params = truth_of(args, net.n)
            out["truth_of"] = args.truth
            out["truth"] = identify.compare(fit.model, truth, params, min_fires=3, fires=fit.fires)
        d = fit.model.to_dict()
        d["fit"] = fit.quality
        try:
            with output as f:
                f.write((json.dumps(d, indent=1, sort_keys=True) + "\n").encode())
        except OSError as exc:  # a full disk: the half-written model went with its temporary file
            raise OutputError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    except (OutputError, RecordingError, config.ConfigError, ValueError) as exc:
        print(f"spikeloop identify: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2) if args.json else render(out))
    return 0


if __name__ == "__main__":
    from spikeloop.tools.cli import main as cli_main

    sys.exit(cli_main(["identify", *sys.argv[1:]]))
