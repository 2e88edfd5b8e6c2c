"""`spikeloop run PRESET_OR_TOML`: one closed-loop experiment as three OS processes.

The launcher picks a free loopback port (the run is private to it, so the
default prefix `spikeloop` matches the shipped Foxglove layout), starts the
plant listening on that port, then the recorder and the controller connecting
to it, prints their log lines tagged with the node's name, and at the end the
Table I layout of the run from the plant's summary.  Ctrl-C / SIGTERM stops
every node cleanly and leaves a finished MCAP file.  An existing --out file
is refused before any node starts, unless --overwrite is given.

A node that dies is reported at once, by name and exit status or signal.
Before the plant's first step that ends the run; after it, the plant applies
its [faults] policy (spikeloop.config.FaultConfig) and the launcher waits for
it to finish or stop.  Either way the launcher exits 1 and names the node
that failed first.

The same system started by hand, in three terminals:

    spikeloop plant --listen tcp/127.0.0.1:7447 --prefix demo --config paper-n15 --seed 0
    spikeloop recorder --connect tcp/127.0.0.1:7447 --prefix demo --out recordings/demo.mcap
    spikeloop controller --connect tcp/127.0.0.1:7447 --prefix demo
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from spikeloop.messages import DEFAULT_PREFIX, SUMMARY_TAG, NodeName
from spikeloop import config as cfgmod
from spikeloop import executor
from spikeloop.objective import margins_text
from spikeloop import controllers

from . import outputs
from spikeloop.nodes import console, options, runtime

PROGRESS = re.compile(r"progress (\d+)/(\d+) steps")
ORDER = (NodeName.PLANT, NodeName.RECORDER, NodeName.CONTROLLER)
# How long the others may take to wind down once the plant has finished.
WIND_DOWN_S = 15.0


_STDERR = threading.Lock()


def say(msg: str) -> None:
    """One line of the launcher's own on stderr, in one write: the nodes' relayed lines are written
    by other threads, and print() writes the newline apart, so a line of each could run together."""
    with _STDERR:
        sys.stderr.write(msg + "\n")
        sys.stderr.flush()


def port_arg(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"a port is in 1..65535, got {port}")
    return port


def port_in_use(port: int) -> str | None:
    """Why the plant could not listen on 127.0.0.1:port, or None."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # as Zenoh's listener does: the connections of a run that just ended,
        # in TIME-WAIT on this port, do not keep it from listening, a listener does
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            return exc.strerror or str(exc)
    return None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", metavar="PRESET_OR_TOML", help=f"preset ({', '.join(cfgmod.preset_names())}) or TOML file")
    p.add_argument("--out", type=Path, default=None, help="recording (default recordings/<preset>-s<seed>-<time>.mcap)")
    p.add_argument("--overwrite", action="store_true", help=outputs.OVERWRITE_HELP)
    p.add_argument("--seed", type=options.seed_arg, default=0)
    p.add_argument("--clock", choices=("lockstep", "realtime"), default=None, help="overrides clock.mode")
    p.add_argument("--controller", default=None, metavar="NAME", help="policy (default: the config's)")
    p.add_argument("--device", default=None, metavar="DEV", help="controller device: cpu or cuda (falls back to cpu)")
    p.add_argument("--t-end", type=float, default=None, metavar="MS", help="run length (task.t_e) in ms")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--prefix", type=options.prefix_arg, default=DEFAULT_PREFIX, help=f"key prefix (default {DEFAULT_PREFIX})")
    p.add_argument("--port", type=port_arg, default=None, help="loopback port of the plant (default: a free one)")
    p.add_argument("--wait-timeout", type=options.positive_arg, default=60.0, metavar="S")
    p.add_argument("--progress", type=options.count_arg, default=None, metavar="N", help="plant progress every N control steps")
    p.add_argument("--model", type=options.existing_file, default=None, metavar="MODEL.json",
                   help="the controller plans with this model (spikeloop identify) instead of the plant's network")
    p.add_argument("--plant-set", dest="plant_sets", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a field of the plant only; the controller plans with the network and neurons "
                   "without these (repeatable)")
    p.add_argument("--private", action="store_true",
                   help="the plant publishes no network, neuron parameters or seed (a controller other than "
                   "none, constant or random needs --model)")


def wait_listening(port: int, proc: subprocess.Popen, timeout_s: float) -> bool:
    """Until the plant accepts connections, so the others connect at once rather than on retry."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


try:  # prctl(2), to end the nodes with a launcher that is killed (SIGKILL leaves it no time to)
    import ctypes

    _LIBC = ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None
except OSError:
    _LIBC = None
_PR_SET_PDEATHSIG = 1


def _child_setup(launcher: int) -> None:
    """In the node's process before it runs: SIGINT ignored (see Child) and, on Linux, SIGTERM
    when the launcher dies."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM))
        if os.getppid() != launcher:  # it died before prctl took effect
            os._exit(1)


class Child:
    """A node started as a child process, its output passed through (and the plant's summary line read)."""

    def __init__(self, name: str, argv: list[str], summary: dict, bar=None, stopped=None):
        self.name = name
        self.stopped = stopped  # the launcher's stop: a Ctrl-C at a terminal reaches its nodes directly too
        self.bar = bar  # the plant's "progress k/n" lines move this bar instead (a terminal only)
        self.signalled = False
        self.stepping = False  # the plant has logged its first step
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", f"spikeloop.nodes.{name}", *argv],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
            # A terminal's Ctrl-C reaches the whole process group; a node still
            # importing would die of it with a traceback.  It starts with SIGINT
            # ignored until its own handler is installed; the launcher stops it
            # with SIGTERM meanwhile.
            preexec_fn=functools.partial(_child_setup, os.getpid()),
        )
        self.readers = [
            threading.Thread(target=self._pump, args=(self.proc.stdout, sys.stdout, summary), daemon=True),
            threading.Thread(target=self._pump, args=(self.proc.stderr, sys.stderr, summary), daemon=True),
        ]
        for t in self.readers:
            t.start()

    def _pump(self, pipe, sink, summary: dict) -> None:
        tag = f"[{self.name}] "
        for line in pipe:
            line = line.rstrip("\n")
            if line.startswith(SUMMARY_TAG + " "):
                summary.update(json.loads(line[len(SUMMARY_TAG) + 1:]))
                continue
            if line.startswith(f"{tag}stepping:"):
                self.stepping = True
            if self.bar is not None and (m := PROGRESS.match(line.removeprefix(tag))):
                self.bar.n = int(m[1])
                self.bar.refresh()
                continue
            text = f"{self.name:<10} | {line.removeprefix(tag)}"
            if self.bar is not None and sink is sys.stderr:
                console.err(text)
            else:
                # one write per line under one lock: two readers and the launcher print at once
                with _STDERR:
                    sink.write(text + "\n")
                    sink.flush()

    # SIGTERM, not SIGINT: both stop a node that runs, but SIGINT to one still
    # importing prints a KeyboardInterrupt traceback, SIGTERM ends it quietly.
    def signal(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            self.signalled = True
            self.proc.send_signal(sig)

    @property
    def failed(self) -> bool:
        rc = self.proc.returncode
        # A signal that lands before the node has set up its handler (while it
        # still imports) ends it by the signal itself: a stop, not a failure.
        stops = tuple(x for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP) for x in (-s, 128 + s))
        return rc not in (None, 0) and not ((self.signalled or self.stopped is not None and self.stopped.is_set())
                                            and rc in stops)

    @property
    def how(self) -> str:
        rc = self.proc.returncode
        if rc is not None and rc < 0:
            try:
                return f"killed by {signal.Signals(-rc).name}"
            except ValueError:
                return f"killed by signal {-rc}"
        return f"exit {rc}"


def wait_for(nodes: list[Child], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while any(nd.proc.poll() is None for nd in nodes) and time.monotonic() < deadline:
        time.sleep(0.05)


def table(summary: dict, spec_name: str) -> str:
    f, s = summary["fires"], summary.get("solve_ms", {})
    t_s, t_e = summary["t_s"], summary["t_e"]
    if abs(t_e - 2 * t_s) < 1e-9:
        h1, h2 = f"I1: 0 <= t < {t_s:g}", f"I2: {t_s:g} <= t <= {t_e:g}"
    else:  # longer runs pool the repeated phases of the schedule
        h1, h2 = "I1: V1 targeted", "I2: V2 targeted"
    lines = [
        f"Table I ({spec_name}, seed {summary['seed']}, clock {summary['clock']})",
        f"  {'':<10}{h1:>22}{h2:>22}",
        f"  {'V1 fires':<10}{f['v1_i1']:>22}{f['v1_i2']:>22}",
        f"  {'V2 fires':<10}{f['v2_i1']:>22}{f['v2_i2']:>22}",
        f"  objective {summary['objective']}   success {'yes' if summary['success'] else 'no'}",
        "  " + margins_text(f, spec_name),
    ]
    if s.get("n"):
        lines.append(
            f"  solve time over {s['n']} steps [ms]: mean {s['mean']:.2f}  median {s['median']:.2f}  "
            f"p95 {s['p95']:.2f}  max {s['max']:.2f}"
        )
    lat = summary.get("latency_ms", {})
    if lat.get("n"):
        lines.append(
            f"  answer latency over {lat['n']} answers [ms] (plant: potentials out -> currents in): "
            f"p50 {lat['p50']:.3f}  p90 {lat['p90']:.3f}  p99 {lat['p99']:.3f}  max {lat['max']:.2f}"
        )
    lines += ["  " + x for x in executor.render(summary)]
    c = summary.get("counters", {})
    if summary.get("clock") == "realtime" and summary.get("n_steps"):
        n, missing, late = summary["n_steps"], c.get("missing", 0), c.get("late", 0)
        # a late answer is one for a step already taken, and already counted missing: the benchmark's
        # goal adds the two (README "Real-time control"), which here would read as over 100 % of steps
        lines.append(f"  steps without their own input: {missing} of {n} ({100 * missing / n:.2f} %); "
                     f"late answers (to steps among those): {late}")
    per = summary.get("periods", {})
    if per.get("n", 0) > 1:
        lines.append(f"  period success: {per['success']}/{per['n']} schedule periods ({100 * per['rate']:.1f} %)")
    lines.append(f"  plant counters: {json.dumps(summary.get('counters', {}))}")
    return "\n".join(lines)


def resolve(args: argparse.Namespace) -> tuple[cfgmod.Config, list[str], Path]:
    """The run's config, its --set list and the recording's path; every refusal before any node starts."""
    sets = options.overrides(args) + ([f"clock.mode={args.clock}"] if args.clock else [])
    # the plant's resolved config names the policy, so the recording does too
    sets += [f"controller.name={args.controller}"] if args.controller else []
    cfg = cfgmod.load(args.spec, sets)
    if args.plant_sets:
        cfgmod.load(args.spec, sets + cfgmod.plant_overrides(args.plant_sets))  # the plant's own config must load too
    if args.private and args.model is None and cfg.controller.name not in ("none", "constant", "random"):
        raise cfgmod.ConfigError("--private: the controller cannot learn the network from a private plant; give --model MODEL.json")
    if args.model is not None:
        check_model(args, cfg)
    # Checked here, not by the controller node once everything else has started.
    if cfg.controller.name not in controllers.REGISTRY and cfg.controller.name not in controllers.names():
        raise cfgmod.ConfigError(f"unknown controller {cfg.controller.name!r}; known: {', '.join(controllers.names())}")
    if args.port and (why := port_in_use(args.port)):
        raise cfgmod.ConfigError(f"--port {args.port}: cannot listen on 127.0.0.1:{args.port}: {why}")
    out = args.out or Path("recordings") / f"{Path(args.spec).stem}-s{args.seed}-{time.strftime('%Y%m%d-%H%M%S')}.mcap"
    try:
        # before any node starts: a refused output must not cost a run
        outputs.check(out, args.overwrite, part=True)
    except outputs.OutputError as exc:
        raise cfgmod.ConfigError(str(exc)) from None
    return cfg, sets, out


def check_model(args: argparse.Namespace, cfg: cfgmod.Config) -> None:
    """--model is read and compared with the plant's network here, before any node starts."""
    from spikeloop import model
    from spikeloop.network import generate

    try:
        m = model.load(args.model)
    except ValueError as exc:
        raise cfgmod.ConfigError(f"--model {args.model}: {exc}") from None
    why = model.mismatch(m, generate(cfg, args.seed))
    if why:
        raise cfgmod.ConfigError(f"--model {args.model}: {why}")


def nominal_model(args: argparse.Namespace, cfg: cfgmod.Config, folder: Path) -> Path:
    """MODEL.json of the network and neurons without --plant-set: what the controller plans with then."""
    from spikeloop import model
    from spikeloop.network import generate

    path = folder / "nominal-model.json"
    model.save(model.from_network(generate(cfg, args.seed), cfg), path)
    return path


def node_argvs(args: argparse.Namespace, sets: list[str], out: Path, port: int, progress: int | None,
               model_path: Path | None) -> dict[str, list[str]]:
    bus = ["--prefix", args.prefix, "--wait-timeout", str(args.wait_timeout), *console.verbosity_args(args.verbosity)]
    here = ["--connect", f"tcp/127.0.0.1:{port}"]
    plant_sets = sets + list(args.plant_sets) + (["plant.private=true"] if args.private else [])
    cfg_args = ["--config", args.spec, "--seed", str(args.seed)] + [a for s in plant_sets for a in ("--set", s)]
    return {
        NodeName.PLANT: ["--listen", f"tcp/127.0.0.1:{port}", *bus, *cfg_args]
        + (["--progress", str(progress)] if progress is not None else []),
        NodeName.RECORDER: [*here, "--out", str(out), *bus] + (["--overwrite"] if args.overwrite else []),
        NodeName.CONTROLLER: [*here, *bus] + (["--device", args.device] if args.device else [])
        + (["--model", str(model_path)] if model_path else []),
    }


def supervise(nodes: dict[str, Child], failed: list[str], stop) -> None:
    """Watch the nodes until the run is over: the plant done (and wound down), a failure before it stepped, or a signal."""
    plant = nodes[NodeName.PLANT]
    plant_done_at = None
    while any(nd.proc.poll() is None for nd in nodes.values()):
        if stop.is_set():
            break
        for n, nd in nodes.items():
            if nd.proc.poll() is not None and nd.failed and n not in failed:
                failed.append(n)
                after = " (the plant applies its [faults] policy)" if plant.stepping and n != NodeName.PLANT else ""
                say(f"spikeloop run: {n} died ({nd.how}){after}")
        if failed and not plant.stepping:
            break
        if plant.proc.poll() is not None and plant_done_at is None:
            plant_done_at = time.monotonic()
        if plant_done_at is not None and time.monotonic() - plant_done_at > WIND_DOWN_S:
            break
        time.sleep(0.1)


def wind_down(nodes: dict[str, Child]) -> None:
    # Plant first: its "stopped" event tells the recorder to finish on its own;
    # the recorder is only signalled if it has not done so shortly after.
    for n in (NodeName.PLANT, NodeName.CONTROLLER):
        if n in nodes:
            nodes[n].signal()
    wait_for([nd for n, nd in nodes.items() if n != NodeName.RECORDER], 10.0)
    if NodeName.RECORDER in nodes:
        wait_for([nodes[NodeName.RECORDER]], 3.0)
        nodes[NodeName.RECORDER].signal()
    wait_for(list(nodes.values()), 7.0)
    for nd in nodes.values():
        if nd.proc.poll() is None:
            say(f"spikeloop run: {nd.name} did not stop, killing it")
            nd.proc.kill()
        nd.proc.wait()
        for t in nd.readers:
            t.join(timeout=2.0)


def conclude(nodes: dict[str, Child], failed: list[str], summary: dict, name: str, out: Path, before, stop) -> int:
    """Print the run's table and where its recording is; the exit status."""
    for n, nd in nodes.items():
        if nd.failed and n not in failed:
            failed.append(n)
    if summary:
        print(table(summary, name))
    rec = nodes.get(NodeName.RECORDER)
    # exit 2: the recorder refused its output before writing (another run's .part, say): what is
    # there is not this run's
    refused = rec is not None and rec.proc.returncode == 2
    if refused:
        print("recording: none (the recorder refused its output, above)" + (f"; {out} is unchanged" if before else ""))
    elif outputs.identity(out) not in (None, before):
        print(f"recording: {out}")
    elif outputs.part_path(out).exists():
        print(f"recording: unfinished in {outputs.part_path(out)} (spikeloop recover {out} FIXED.mcap reads it)")
    else:
        print("recording: none (no step was recorded)" + (f"; {out} is unchanged" if before else ""))
    if failed:
        codes = ", ".join(f"{n} ({nodes[n].how})" for n in failed)
        say(f"spikeloop run: failed: {codes}; first to fail: {failed[0]}")
        return 1
    if stop.is_set():
        say("spikeloop run: interrupted; every node stopped")
        return 128 + (runtime.signalled() or signal.SIGINT)
    if not summary:
        say("spikeloop run: the plant ended without a summary")
        return 1
    return 0


def main(args: argparse.Namespace) -> int:
    try:
        cfg, sets, out = resolve(args)
    except cfgmod.ConfigError as exc:
        say(f"spikeloop run: {exc}")
        return 2
    before = outputs.identity(out)
    port = args.port or runtime.free_port()
    name = Path(args.spec).stem
    print(f"run {name} seed {args.seed}, clock {cfg.clock.mode}, prefix {args.prefix}, port {port}, recording {out}",
          flush=True)
    # On a terminal the plant's progress lines become a bar, so it may send them often.
    bar = console.progress(total=cfg.n_steps, desc="control steps", unit="step")
    bar = None if bar.disable else bar
    progress = args.progress if args.progress is not None or bar is None else max(1, cfg.n_steps // 200)
    scratch = Path(tempfile.mkdtemp(prefix="spikeloop-run-"))
    model_path = args.model or (nominal_model(args, cfg, scratch) if args.plant_sets else None)
    argvs = node_argvs(args, sets, out, port, progress, model_path)
    stop = runtime.stop_on_signals()
    summary: dict = {}
    failed: list[str] = []
    nodes: dict[str, Child] = {}
    try:
        nodes[NodeName.PLANT] = Child(NodeName.PLANT, argvs[NodeName.PLANT], summary, bar, stop)
        if not wait_listening(port, nodes[NodeName.PLANT].proc, 30.0):
            say(f"spikeloop run: the plant is not listening on port {port}")
            failed.append(NodeName.PLANT)
        for n in ORDER[1:]:
            if not failed:
                nodes[n] = Child(n, argvs[n], summary, bar, stop)
        supervise(nodes, failed, stop)
    finally:  # whatever ends the launcher, its nodes and scratch folder go with it
        wind_down(nodes)
        shutil.rmtree(scratch, ignore_errors=True)
    if bar is not None:
        bar.close()
    if summary:
        summary["seed"] = args.seed  # a private plant withholds it; the launcher knows it
    return conclude(nodes, failed, summary, name, out, before, stop)


if __name__ == "__main__":
    from spikeloop.tools.cli import main as cli_main

    sys.exit(cli_main(["run", *sys.argv[1:]]))
