"""Real-time closed loop with the default policy: `spikeloop run PRESET --clock realtime` per seed.

For every preset and seed: one real-time run through the launcher (plant,
controller with its planner process, recorder: every process of a user's run,
on this machine's cores), read back from its recording, beside the lock-step
baseline of the same controller on the same seed (``anytime`` in-process for
``baseline_ms`` of simulated time: the lock-step node run gives the same
result, which the tests check for the deterministic controllers).

Goals (the acceptance of real-time control): exit 0, late + missing inputs at
most 0.1 % of steps, answer latency p99 at most 1 ms (measured by the plant),
period success within 10 points of lock-step.

The runs take the config's ``clock.executor`` ("auto": the plant's for the
default policy): the controller publishes plans and the plant applies them
itself, so there is no answer per step and no answer latency.  The goal in
place of the latency is the plant's own step work (a step's wall time less
its waiting) at p99 at most 1 ms, i.e. the plant keeps its clock; the row
shows the plan lead (steps a plan arrived before its first step) and the plan
age at the plant.  ``--executor controller`` runs the Currents path instead,
where the plant measures the answer latency.

    python -m spikeloop.benchmarks.realtime --seeds 0:5 --seconds 60 [--executor controller]

``--bound`` measures what bounds the real-time period success instead: the
lock-step period success with real-time plan ages against the search rounds
per period, and the CPU each costs (see ``bound``).

    python -m spikeloop.benchmarks.realtime --bound --seeds 0:5 [--delay 120]
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from spikeloop import config
from spikeloop.nodes.options import seeds_arg as parse_seeds  # the benchmarks' --seeds: A:B or one seed A

PRESETS = ("paper-n15", "paper-n30")
GOALS = {"late_missing_pct": 0.1, "latency_p99_ms": 1.0, "period_gap_points": 10.0}


def lockstep_baseline(preset: str, seed: int, t_end_ms: float, sets: tuple[str, ...] = ()) -> dict:
    from spikeloop import episode
    from spikeloop.objective import period_success

    # the run's --set too (its [controller] fields are the controller's), in lock-step and for t_end_ms
    cfg = config.load(preset, [*sets, "clock.mode=lockstep", f"task.t_e={t_end_ms:g}"])
    ep = episode.run(cfg, seed, "anytime")
    return period_success(ep.v, cfg, ep.net.v1, ep.net.v2)


def resolved_executor(preset: str, executor: str = "auto", controller: str | None = None,
                      sets: tuple[str, ...] = ()) -> str:
    """Which executor a real-time run of these options gets ("auto" resolved by the config)."""
    # the order of `spikeloop run`: --set, then --controller over them
    extra = [*sets, f"clock.executor={executor}"] + ([f"controller.name={controller}"] if controller else [])
    return config.executor_of(config.load(preset, ["clock.mode=realtime", *extra]))


def realtime_run(preset: str, seed: int, seconds: float, out: Path, log=None, executor: str = "auto",
                 controller: str | None = None, sets: tuple[str, ...] = ()) -> dict:
    from spikeloop.anytime import plan_age_stats

    cmd = [sys.executable, "-m", "spikeloop", "run", preset, "--clock", "realtime", "--t-end", f"{seconds * 1e3:g}",
           "--seed", str(seed), "--out", str(out), "--progress", "0"]
    if executor != "auto":
        cmd += ["--set", f"clock.executor={executor}"]
    if controller:
        cmd += ["--controller", controller]
    for s in sets:
        cmd += ["--set", s]
    t0 = time.monotonic()
    row: dict = {"preset": preset, "seed": seed, "executor": resolved_executor(preset, executor, controller, sets),
                 "command": " ".join(["spikeloop", *cmd[3:]])}
    # A run that hangs must cost one row, not the whole benchmark: the launcher
    # leads its own process group, so the nodes go with it.
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=3 * seconds + 180)
    except KeyboardInterrupt:  # its own session does not get the terminal's Ctrl-C: pass it on
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        raise
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        row.update(exit=None, wall_s=time.monotonic() - t0, error=f"no end within {3 * seconds + 180:g} s: killed")
        if log:
            log(f"realtime: {preset} seed {seed}: {row['error']}")
        return row
    p = subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)
    row.update(exit=p.returncode, wall_s=time.monotonic() - t0)
    if p.returncode != 0 and log:
        log(f"realtime: {preset} seed {seed} exit {p.returncode}: {p.stderr.strip().splitlines()[-1:]}")
    r = clock_of(out, row)
    if r is None:
        return row
    end = r.end_summary() or {}
    row.update(
        step_busy_ms=end.get("step_busy_ms", {}),
        plan_lead=end.get("plan_lead_steps", {}),
        periods=end.get("periods", {}),
        plan_age=plan_age_stats(r.counters().get("controller", {})),
        controller=r.counters().get("controller", {}),
    )
    row["controller"] = {k: v for k, v in row["controller"].items() if not k.startswith("plan_age.")}
    if row["executor"] == "plant" and end.get("plan_age_steps"):
        row["plan_age"] = end["plan_age_steps"]  # measured where the plan is applied
    return row


def clock_of(out: Path, row: dict):
    """The recording of a real-time run, its clock's counts (steps, late, missing, held, zeroed,
    overrun, their share, answer latency) added to `row`; None, with row["error"], when it left no
    readable file (reported, not fatal)."""
    from spikeloop.tools.recording import open_recording

    try:
        r = open_recording(out)
    except Exception as exc:  # noqa: BLE001 - whatever the run left, the row says it
        row["error"] = f"{type(exc).__name__}: {exc}"
        return None
    end = r.end_summary() or {}
    c, n = end.get("counters", {}), end.get("n_steps") or 0
    row.update(
        steps=n,
        late=c.get("late", 0), missing=c.get("missing", 0), held=c.get("held", 0), zeroed=c.get("zeroed", 0),
        overrun=c.get("overrun", 0),
        late_missing_pct=100.0 * (c.get("late", 0) + c.get("missing", 0)) / n if n else None,
        latency_ms=end.get("latency_ms", {}),
    )
    return r


def bench(seeds: range, seconds: float, baseline_ms: float = 2000.0, presets=PRESETS, log=None,
          executor: str = "auto", controller: str | None = None, sets: tuple[str, ...] = ()) -> dict:
    rows = []
    with tempfile.TemporaryDirectory(prefix="spikeloop-rt-") as tmp:
        for preset in presets:
            for seed in seeds:
                if log:
                    log(f"realtime: {preset} seed {seed}, {seconds:g} s real time, then lock-step {baseline_ms:g} ms")
                row = realtime_run(preset, seed, seconds, Path(tmp) / f"{preset}-{seed}.mcap", log, executor, controller, sets)
                row["lockstep_periods"] = lockstep_baseline(preset, seed, baseline_ms, sets)
                rows.append(row)
    for row in rows:
        rt, ls = (row.get("periods") or {}).get("rate"), row["lockstep_periods"].get("rate")
        # the plant executor answers nothing: what must fit the step is the plant's own work
        lat = (row.get("step_busy_ms" if row.get("executor") == "plant" else "latency_ms") or {}).get("p99")
        row["gap_points"] = None if rt is None or ls is None else 100.0 * (ls - rt)
        row["meets"] = bool(
            row["exit"] == 0 and row.get("late_missing_pct") is not None
            and row["late_missing_pct"] <= GOALS["late_missing_pct"]
            and lat is not None and lat <= GOALS["latency_p99_ms"]
            and row["gap_points"] is not None and row["gap_points"] <= GOALS["period_gap_points"]
        )
    return {"seconds": seconds, "baseline_ms": baseline_ms, "goals": GOALS,
            "executor": resolved_executor(presets[0], executor, controller, sets), "sets": list(sets),
            "rows": rows}


def bound(seeds: range, presets=PRESETS, delay: int = 120, rounds=(0, 1, 2, 4, 8), baseline_ms: float = 1000.0,
          log=None, sets: tuple[str, ...] = ()) -> dict:
    """Period success against search effort, in lock-step: what the planner's compute bounds.

    Every plan after the first is made `delay` steps ahead (controller.anytime_delay,
    about the plan age the real-time clock measures here), so plans commit several
    periods as they do in real time; anytime_rounds caps each period's search.
    Lock-step gives every plan all its rounds, so the only difference to real
    time left is the compute: the CPU time per period beside each row says what
    a planner must afford to reach it (one real-time period is 2 T_s of wall time).
    """
    from spikeloop import episode
    from spikeloop.objective import period_success

    rows = []
    for preset in presets:
        for d, rs in ((0, (8,)), (delay, rounds)):
            for r in rs:
                rates, cpu, periods = [], 0.0, 0
                for seed in seeds:
                    cfg = config.load(preset, [f"task.t_e={baseline_ms:g}", f"controller.anytime_rounds={r}",
                                               f"controller.anytime_delay={d}", *sets])
                    t0 = time.process_time()
                    ep = episode.run(cfg, seed, "anytime")
                    cpu += time.process_time() - t0
                    ps = period_success(ep.v, cfg, ep.net.v1, ep.net.v2)
                    rates.append(ps["rate"])
                    periods += ps["n"]
                row = {"preset": preset, "delay": d, "rounds": r, "rates": rates,
                       "rate": float(sum(rates) / len(rates)), "cpu_ms_per_period": 1e3 * cpu / max(1, periods)}
                if log:
                    log(f"bound: {preset} delay {d} rounds {r}: {100 * row['rate']:.1f} % of periods")
                rows.append(row)
    return {"seeds": [seeds.start, seeds.stop], "baseline_ms": baseline_ms, "rows": rows}


def format_bound(r: dict) -> list[str]:
    lines = [f"{'preset':<10} {'delay':>5} {'rounds':>6} {'periods':>8} {'CPU/period':>10}  per seed"]
    for x in r["rows"]:
        lines.append(f"{x['preset']:<10} {x['delay']:>5} {x['rounds']:>6} {100 * x['rate']:7.1f}% "
                     f"{x['cpu_ms_per_period']:8.1f}ms  " + " ".join(f"{100 * v:.0f}" for v in x["rates"]))
    a, b = r["seeds"]
    lines.append(f"(lock-step anytime, {r['baseline_ms']:g} ms, seeds {a}:{b}; delay: steps every plan after the first "
                 "is made ahead (0: lock-step as is); rounds: search rounds per period at most; CPU: the whole "
                 "closed loop's CPU time per period, in process)")
    return lines


def _f(x, fmt):
    return "-" if x is None else format(x, fmt)


def format_rows(r: dict) -> list[str]:
    plant = r.get("executor") == "plant"
    head = (f"{'preset':<10} {'seed':>4} {'exit':>4} {'late+miss %':>11} "
            + (f"{'work p50':>8} {'work p99':>8} {'lead p50':>8} " if plant else f"{'lat p50':>8} {'lat p99':>8} ")
            + f"{'age p50':>7} {'age p99':>7} {'periods RT':>10} {'LS':>6} {'gap':>6}  goals")
    lines = [head]
    for x in r["rows"]:
        lat, per, age = x.get("latency_ms") or {}, x.get("periods") or {}, x.get("plan_age") or {}
        if plant:
            lat = x.get("step_busy_ms") or {}
        rt = per.get("rate")
        ls = x["lockstep_periods"].get("rate")
        lines.append(
            f"{x['preset']:<10} {x['seed']:>4} {x['exit']:>4} {_f(x.get('late_missing_pct'), '11.3f')} "
            f"{_f(lat.get('p50'), '8.3f')} {_f(lat.get('p99'), '8.3f')} "
            + (f"{_f((x.get('plan_lead') or {}).get('p50'), '8.0f')} " if plant else "")
            + f"{_f(age.get('p50'), '7.0f')} "
            f"{_f(age.get('p99'), '7.0f')} {_f(None if rt is None else 100 * rt, '9.1f')}% "
            f"{_f(None if ls is None else 100 * ls, '5.1f')}% {_f(x.get('gap_points'), '6.1f')}  "
            f"{'met' if x['meets'] else 'MISSED'}" + (f"  ({x['error']})" if x.get("error") else "")
        )
    lines.append(
        f"(real time: {r['seconds']:g} s per run, executor {r.get('executor', 'controller')}"
        + "".join(f", --set {x}" for x in r.get("sets", [])) + "; LS: lock-step anytime, "
        f"{r['baseline_ms']:g} ms, same seed; "
        + ("work: the plant's step work in ms (goal: p99 in place of the latency's); lead: plan lead in steps; "
           if plant else "lat: plant-measured answer latency in ms; ")
        + f"age: plan age in steps; goals {r['goals']})"
    )
    return lines


def main(argv=None) -> int:
    from spikeloop.nodes import options

    ap = options.Parser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=parse_seeds, default=range(0, 5), metavar="A:B")
    ap.add_argument("--seconds", type=options.positive_arg, default=60.0)
    ap.add_argument("--presets", nargs="+", default=list(PRESETS))
    ap.add_argument("--executor", choices=config.EXECUTORS, default="auto",
                    help="clock.executor of the runs (auto: the plant's for the default policy)")
    ap.add_argument("--controller", default=None, help="policy (default: the config's)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="FIELD=VALUE",
                    help="config override for every run, e.g. controller.anytime_budget=0.5")
    ap.add_argument("--bound", action="store_true",
                    help="instead: period success against search rounds, in lock-step with real-time plan ages "
                         "(--set applies to its runs; --seconds does not)")
    ap.add_argument("--delay", type=int, default=120, help="--bound: steps ahead of every plan after the first")
    args = ap.parse_args(argv)
    for preset in args.presets:  # a bad preset or --set is one line before any run, not a traceback after some
        try:
            config.load(preset, list(args.sets))
        except config.ConfigError as exc:
            ap.error(str(exc))
    if args.controller is not None:
        from spikeloop import controllers

        if args.controller not in controllers.names():
            ap.error(f"unknown controller {args.controller!r}; known: {', '.join(controllers.names())}")
    if args.bound:
        if args.delay < 1:
            ap.error(f"--delay must be at least 1, got {args.delay}")
        if args.executor != "auto" or args.controller:
            ap.error("--bound runs lock-step with the anytime controller: --executor and --controller do not apply")
        b = bound(args.seeds, presets=args.presets, delay=args.delay,
                  log=lambda m: print(m, file=sys.stderr, flush=True), sets=tuple(args.sets))
        print("\n".join(format_bound(b)))
        return 0
    r = bench(args.seeds, args.seconds, presets=args.presets, log=lambda m: print(m, file=sys.stderr, flush=True),
              executor=args.executor, controller=args.controller, sets=tuple(args.sets))
    print("\n".join(format_rows(r)))
    return 0 if all(x["meets"] for x in r["rows"]) else 1


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:  # a real-time run in progress goes with its process group
        print("realtime: interrupted", file=sys.stderr)
        sys.exit(130)
