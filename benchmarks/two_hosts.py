"""The real-time clock across two hosts: the plant on one, the controller and the recorder on the other.

The two hosts are two Linux network namespaces joined by a veth pair (host A
10.213.0.1, host B 10.213.0.2; :class:`Hosts`, which tests/test_two_hosts.py
runs the README's recipes on too), made for the run and torn down after it.
The plant listens on host A and the others connect to it from host B (the
README's recipe without a router); then the same three commands run on host
A's own loopback.  Both run paper-n15 on the real-time clock for --seconds;
the rows are the plant's late + missing inputs and the answer latency it
measured (potentials out -> currents in), read from each recording.

    sudo python -m spikeloop.benchmarks.two_hosts [--seconds 20] [--controller random]

The default policy publishes plans that the plant applies itself (no answer
per step, so no answer latency): the benchmark runs a reactive policy, which
answers every step with Currents, `random` unless told otherwise.  Needs root
and `ip` (iproute2).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from . import realtime

A_ADDR, B_ADDR = "10.213.0.1", "10.213.0.2"
PORT = 7447


class NamespaceError(Exception):
    """An `ip` command that failed, as one line."""


def unavailable() -> str | None:
    """Why this machine cannot make the two hosts, or None."""
    if not sys.platform.startswith("linux"):
        return "network namespaces are a Linux feature"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) on PATH"
    if os.geteuid() != 0:
        return "creating network namespaces needs root"
    return None


def _ip(*args: str) -> None:
    p = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if p.returncode != 0:
        raise NamespaceError(f"ip {' '.join(args)}: {' '.join(p.stderr.split()) or f'exit {p.returncode}'}")


class Hosts:
    """Host A and host B: two network namespaces, each with its loopback and one end of a veth pair.

    Names carry a random tag, so a pair left behind by a killed run never
    collides with a new one; leaving the `with` block deletes both namespaces
    (and the veth pair with them), also after a failure.
    """

    def __init__(self) -> None:
        tag = secrets.token_hex(3)
        self.ns = {"a": f"spikeloop-a-{tag}", "b": f"spikeloop-b-{tag}"}
        self.veth = {"a": f"sla{tag}", "b": f"slb{tag}"}  # interface names: 15 characters at most
        self.addr = {"a": A_ADDR, "b": B_ADDR}

    def __enter__(self) -> "Hosts":
        try:
            for h in "ab":
                _ip("netns", "add", self.ns[h])
            _ip("link", "add", self.veth["a"], "type", "veth", "peer", "name", self.veth["b"])
            for h in "ab":
                _ip("link", "set", self.veth[h], "netns", self.ns[h])
                _ip("-n", self.ns[h], "addr", "add", f"{self.addr[h]}/24", "dev", self.veth[h])
                _ip("-n", self.ns[h], "link", "set", self.veth[h], "up")
                _ip("-n", self.ns[h], "link", "set", "lo", "up")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for h in "ab":
            subprocess.run(["ip", "netns", "del", self.ns[h]], capture_output=True, timeout=30)
        # a veth pair that never reached its namespaces is still in this one
        subprocess.run(["ip", "link", "del", self.veth["a"]], capture_output=True, timeout=30)

    def on(self, host: str, argv: list[str]) -> list[str]:
        """`argv` run on host "a" or "b"."""
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def link(self, host: str, up: bool) -> None:
        """Bring `host`'s end of the veth up or down (down: the host drops off the network)."""
        _ip("-n", self.ns[host], "link", "set", self.veth[host], "up" if up else "down")


def spikeloop(*args: str) -> list[str]:
    return [sys.executable, "-m", "spikeloop", *args]


def loop_commands(seconds: float, controller: str, out: Path, host_a: str) -> dict[str, list[str]]:
    """The three-terminal recipe on the real-time clock, the others connecting to tcp/HOST_A:PORT."""
    listen = "0.0.0.0" if host_a != "127.0.0.1" else host_a
    return {
        "plant": spikeloop("plant", "--listen", f"tcp/{listen}:{PORT}", "--config", "paper-n15", "--clock", "realtime",
                           "--t-end", f"{seconds * 1e3:g}", "--set", f"controller.name={controller}", "--progress", "0"),
        "recorder": spikeloop("recorder", "--connect", f"tcp/{host_a}:{PORT}", "--out", str(out)),
        "controller": spikeloop("controller", "--connect", f"tcp/{host_a}:{PORT}"),
    }


def run_loop(hosts: Hosts, where: dict[str, str], seconds: float, controller: str, out: Path, log=None) -> dict:
    """One run with each node on the host `where` names; the row read back from its recording."""
    across = where["controller"] != where["plant"]
    cmds = loop_commands(seconds, controller, out, A_ADDR if across else "127.0.0.1")
    row: dict = {"hosts": "A -> B (veth)" if across else "A (loopback)",
                 "command": "; ".join(f"{where[n]}: spikeloop {' '.join(c[3:])}" for n, c in cmds.items())}
    procs, errs, t0 = {}, {}, time.monotonic()
    try:
        for name, cmd in cmds.items():
            errs[name] = open(out.with_suffix(f".{name}.err"), "w+")
            procs[name] = subprocess.Popen(hosts.on(where[name], cmd), stdout=subprocess.DEVNULL, stderr=errs[name],
                                           start_new_session=True)
        limit = time.monotonic() + 3 * seconds + 120
        for name in ("plant", "controller", "recorder"):
            row[f"exit_{name}"] = procs[name].wait(timeout=max(1.0, limit - time.monotonic()))
    except subprocess.TimeoutExpired:
        row["error"] = f"no end within {3 * seconds + 120:g} s: killed"
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for f in errs.values():
            f.close()
    row["wall_s"] = time.monotonic() - t0
    if log and any(row.get(f"exit_{n}") for n in cmds):
        log(f"two_hosts: {row['hosts']}: exits " + ", ".join(f"{n} {row.get(f'exit_{n}')}" for n in cmds)
            + "; plant: " + " | ".join(out.with_suffix(".plant.err").read_text().strip().splitlines()[-2:]))
    r = realtime.clock_of(out, row)
    if r is None:
        return row
    cont = [json.loads(e.detail) for e in r.events() if e.kind == "continuity"]
    row["lost"] = sum(t["lost"] for t in cont[0].values()) if cont else None
    return row


def bench(seconds: float, controller: str = "random", log=None) -> dict:
    rows = []
    with tempfile.TemporaryDirectory(prefix="spikeloop-2h-") as tmp, Hosts() as hosts:
        for label, where in (("across", {"plant": "a", "recorder": "b", "controller": "b"}),
                             ("loopback", {"plant": "a", "recorder": "a", "controller": "a"})):
            if log:
                log(f"two_hosts: {label}, {seconds:g} s of paper-n15 real time, controller {controller}")
            rows.append(run_loop(hosts, where, seconds, controller, Path(tmp) / f"{label}.mcap", log))
    return {"seconds": seconds, "controller": controller, "rows": rows}


def _f(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def format_rows(r: dict) -> list[str]:
    lines = [f"{'hosts':<14} {'exit':>4} {'steps':>6} {'lost':>4} {'late':>5} {'missing':>7} {'late+miss %':>11} "
             f"{'lat p50':>8} {'lat p90':>8} {'lat p99':>8} {'lat max':>8}"]
    for x in r["rows"]:
        lat = x.get("latency_ms") or {}
        lines.append(
            f"{x['hosts']:<14} {_f(x.get('exit_plant'), '4d')} {_f(x.get('steps'), '6d')} {_f(x.get('lost'), '4d')} "
            f"{_f(x.get('late'), '5d')} "
            f"{_f(x.get('missing'), '7d')} {_f(x.get('late_missing_pct'), '11.3f')} "
            + " ".join(_f(lat.get(k), "8.3f") for k in ("p50", "p90", "p99", "max"))
            + (f"  ({x['error']})" if x.get("error") else "")
        )
    lines.append(f"(paper-n15, --clock realtime, {r['seconds']:g} s, controller {r['controller']}; lost: potentials "
                 "steps the recorder missed; lat: the plant's "
                 "answer latency in ms, potentials out -> currents in; plant on A, controller and recorder on B, "
                 "or all three on A's loopback)")
    lines += [f"  {x['hosts']}: {x['command']}" for x in r["rows"]]
    return lines


def main(argv=None) -> int:
    from spikeloop import controllers
    from spikeloop.nodes import options

    ap = options.Parser(prog="python -m spikeloop.benchmarks.two_hosts", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=options.positive_arg, default=20.0)
    ap.add_argument("--controller", default="random", help="a policy that answers every step (default random)")
    args = ap.parse_args(argv)
    if args.controller not in controllers.names():
        ap.error(f"unknown controller {args.controller!r}; known: {', '.join(controllers.names())}")
    why = unavailable()
    if why:
        ap.exit(2, f"{ap.prog}: error: {why}\n")
    try:
        r = bench(args.seconds, args.controller, log=lambda m: print(m, file=sys.stderr, flush=True))
    except NamespaceError as exc:
        ap.exit(1, f"{ap.prog}: error: {exc}\n")
    print("\n".join(format_rows(r)))
    return 0 if all(x.get("exit_plant") == 0 and not x.get("error") for x in r["rows"]) else 1


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("two_hosts: interrupted", file=sys.stderr)
        sys.exit(130)
