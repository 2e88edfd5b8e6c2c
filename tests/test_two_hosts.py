"""Two hosts for real: the README's multi-host recipes across two network namespaces joined by a veth pair.

Host A (10.213.0.1) and host B (10.213.0.2) are made once for the module
(benchmarks/two_hosts.Hosts, names unique per run) and deleted after it, also
when a test fails; every node runs on one of them through `ip netns exec`,
so nothing here touches this machine's own network.  The recipes are read
from the README's code blocks that name HOST_A and run as written there,
HOST_A replaced by host A's address, from a scratch folder (their relative
paths land in it).
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
import time

import numpy as np
import pytest

from spikeloop import config, episode
from spikeloop.benchmarks import two_hosts
from spikeloop.messages import Currents, Event, Potentials, decode

from .conftest import REPO, Proc
from .test_closed_loop import by_suffix, decoded, read

WHY = two_hosts.unavailable()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(WHY is not None, reason=f"two hosts need network namespaces: {WHY}")]

CFG = config.load("paper-n15")
INIT, N = CFG.init.steps, CFG.n_steps
HOST_A = two_hosts.A_ADDR
# Seed 1, as the loopback run of tests/test_closed_loop.py: its first plan is found at once.
PLANT_EXTRA = ("--seed", "1")
FORGED = 7.0  # within bounds and for V_ctrl: only the secure profile can keep it out


def readme_recipes() -> dict[str, list[tuple[str | None, list[str]]]]:
    """The README's sh blocks that name HOST_A, by what they run ("router", "peer", "secure"): each
    command with the host ("a", "b", or None before any `# host` line) it is written under."""
    found: dict[str, list[tuple[str | None, list[str]]]] = {}
    for block in re.findall(r"```sh\n(.*?)```", (REPO / "README.md").read_text(), re.S):
        if "HOST_A" not in block:
            continue
        host, cmds = None, []
        for line in block.splitlines():
            if m := re.match(r"#\s*host ([AB])\b", line):
                host = m[1].lower()
            elif line.strip() and not line.lstrip().startswith("#"):
                cmds.append((host, shlex.split(line)))
        verbs = {argv[1] for _, argv in cmds}
        kind = "secure" if "secure-config" in verbs else "router" if "router" in verbs else "peer"
        assert kind not in found, f"two README recipes of kind {kind}"
        found[kind] = cmds
    return found


RECIPES = readme_recipes()


def test_the_readme_has_the_three_two_host_recipes():
    assert set(RECIPES) == {"router", "peer", "secure"}, RECIPES
    for kind, cmds in RECIPES.items():
        hosts = {h: {argv[1] for hh, argv in cmds if hh == h} for h in ("a", "b")}
        assert "plant" in hosts["a"] and {"controller", "recorder"} <= hosts["b"], (kind, cmds)


@pytest.fixture(scope="module")
def hosts():
    pair = two_hosts.Hosts()
    try:
        pair.__enter__()
    except two_hosts.NamespaceError as exc:
        pytest.skip(f"cannot make network namespaces here: {exc}")
    try:
        yield pair
    finally:
        pair.close()


@pytest.fixture(scope="module")
def in_process():
    """The in-process episode every recording of seed 1 must re-simulate to."""
    return episode.run(CFG, 1)


class Run:
    """Processes started on the two hosts from a scratch folder; close() kills every process group left."""

    def __init__(self, hosts, folder):
        self.hosts, self.folder, self.procs = hosts, folder, []
        (folder / "recordings").mkdir()

    def start(self, host: str, args: list[str]) -> Proc:
        """`spikeloop ARGS...` on `host`."""
        return self.spawn(host, [sys.executable, "-m", "spikeloop", *args], f"{host}-{args[0]}")

    def spawn(self, host: str, argv: list[str], label: str) -> Proc:
        p = Proc(label, self.hosts.on(host, argv), self.folder, cwd=self.folder, group=True)
        self.procs.append(p)
        return p

    def recipe(self, kind: str, then=None) -> dict[str, Proc]:
        """The README's recipe as written (HOST_A replaced), in its order; the plant also gets PLANT_EXTRA.
        `then(name, proc)` runs after each process it starts."""
        procs = {}
        for host, argv in RECIPES[kind]:
            assert argv[0] == "spikeloop", argv
            args = [a.replace("HOST_A", HOST_A) for a in argv[1:]]
            if host is None:  # files, not the network: made here
                p = subprocess.run([sys.executable, "-m", "spikeloop", *args], cwd=self.folder, capture_output=True,
                                   text=True, timeout=60)
                assert p.returncode == 0, p.stderr
                continue
            procs[args[0]] = self.start(host, args + list(PLANT_EXTRA if args[0] == "plant" else ()))
            if then is not None:
                then(args[0], procs[args[0]])
        return procs

    def close(self) -> None:
        for p in reversed(self.procs):
            p.close()


@pytest.fixture
def run(hosts, tmp_path):
    r = Run(hosts, tmp_path)
    try:
        yield r
    finally:
        r.close()


def finish(procs: dict[str, Proc]) -> None:
    """Plant, controller and recorder end their run with exit 0."""
    for name, limit in (("plant", 120), ("controller", 30), ("recorder", 30)):
        assert procs[name].wait(limit) == 0, "".join(f"\n--- {n}\n{p.err[-1500:]}" for n, p in procs.items())


def assert_resimulates(path, ep) -> dict:
    """The recording is complete, lost nothing, and its potentials and applied currents are the in-process
    episode's bit for bit (as a loopback run's are, tests/test_closed_loop.py); returns its topics."""
    summary, meta, topics = read(path)
    assert summary is not None, "the recording was not finished"
    info = meta["spikeloop.run"]
    assert info["seed"] == "1" and config.from_json(info["config_json"]) == CFG
    pots = decoded(topics, "plant/potentials", Potentials)
    assert [p.step for p in pots] == list(range(INIT + N + 1))
    assert [c.step for c in decoded(topics, "controller/currents", Currents)] == list(range(INIT, INIT + N))
    applied = decoded(topics, "plant/applied", Currents)
    assert [a.step for a in applied] == list(range(INIT + N))
    (cont,) = [e for e in decoded(topics, "events", Event) if e.kind == "continuity"]
    assert next(iter(json.loads(cont.detail).values()))["lost"] == 0
    np.testing.assert_array_equal(np.array([p.v for p in pots])[INIT:], ep.v)
    np.testing.assert_array_equal(np.array([a.amplitude for a in applied[INIT:]]), ep.i_ctrl)
    return topics


@pytest.mark.parametrize("kind", ["router", "peer"])
def test_the_readme_recipe_runs_the_experiment_across_two_hosts(run, in_process, kind):
    procs = run.recipe(kind)
    finish(procs)
    assert_resimulates(run.folder / "recordings" / "demo.mcap", in_process)


# A stranger on host B, run there: a client without a certificate (refused at once), and two peers that keep
# trying all run long (TLS without a certificate, plain TCP) while they spray forged currents for every step.
ROGUE = r"""
import json, signal, sys, threading, time
import numpy as np, zenoh
from spikeloop import config
from spikeloop.messages import Currents, Keys, encode, zenoh_encoding
from spikeloop.nodes import runtime

ca, prefix, host, port, forged = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], float(sys.argv[5])
cfg = config.load("paper-n15")
ctrl = np.array(cfg.network.ctrl, dtype=np.uint32)
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *_: stop.set())

def tls(mode):
    conf = runtime.zenoh_config(connect=[f"tls/{host}:{port}"], mode=mode)
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(ca))
    return conf

report = {}
try:
    zenoh.open(tls("client")).close()
    report["client"] = "linked"
except zenoh.ZError as exc:
    report["client"] = runtime.zenoh_reason(exc)
peers = {"tls": zenoh.open(tls("peer")), "tcp": zenoh.open(runtime.zenoh_config(connect=[f"tcp/{host}:{port}"]))}
report["links"], report["sent"] = dict.fromkeys(peers, 0), 0
print("forging", flush=True)
while not stop.is_set():
    for step in range(cfg.init.steps, cfg.init.steps + cfg.n_steps):
        data = encode(Currents(step, ctrl, np.full(ctrl.size, forged), 0.0))
        for name, s in peers.items():
            s.put(Keys(prefix).currents, data, encoding=zenoh_encoding(Currents))
            report["links"][name] = max(report["links"][name], len(s.info.peers_zid()) + len(s.info.routers_zid()))
    report["sent"] += 1
    time.sleep(0.01)
for s in peers.values():
    s.close()
print(json.dumps(report), flush=True)
"""


def test_the_secure_profile_across_hosts_accepts_the_controller_and_refuses_a_stranger(run):
    (plant_argv,) = [argv for h, argv in RECIPES["secure"] if h == "a"]
    prefix = plant_argv[plant_argv.index("--prefix") + 1]
    strangers = []

    def stranger_after_the_plant(name, proc):
        # there before the controller and the recorder, so that it races them from their first step
        if name == "plant":
            proc.wait_for_text("waiting for", 60)
            ca = str(run.folder / "secure" / "ca.pem")
            strangers.append(run.spawn("b", [sys.executable, "-c", ROGUE, ca, prefix, HOST_A, str(two_hosts.PORT),
                                             str(FORGED)], "b-rogue"))
            strangers[0].wait_for_text("forging", 60, stream="out")

    procs = run.recipe("secure", then=stranger_after_the_plant)
    finish(procs)
    (rogue,) = strangers
    rogue.interrupt()
    assert rogue.wait(20) == 0, rogue.err[-2000:]
    report = json.loads(rogue.out.strip().splitlines()[-1])
    assert "Unable to connect" in report["client"], report
    assert report["links"] == {"tls": 0, "tcp": 0} and report["sent"] > 10, report
    assert "controlling network" in procs["controller"].err
    _, _, topics = read(run.folder / "recordings" / "demo.mcap")
    sent = {int(c.step): c.amplitude for c in decoded(topics, "controller/currents", Currents)}
    applied = decoded(topics, "plant/applied", Currents)[INIT:]
    assert sorted(sent) == [int(a.step) for a in applied] == list(range(INIT, INIT + N))
    # every step took the certified controller's currents, recorded through the plant; none a forged one
    assert all(np.array_equal(a.amplitude, sent[int(a.step)]) for a in applied)
    assert not any(np.all(a.amplitude == FORGED) for a in applied)


CUT_TIMEOUT_S = 1.0  # faults.controller_timeout_s of the run below
# The watchdog's timeout, plus as long again at most in a put that Zenoh holds on the dead link before it
# closes it (the plant caps that wait at the timeout), plus a step's work and the event's way to the
# recorder on a loaded machine.
NOTICED_WITHIN_S = 2 * CUT_TIMEOUT_S + 1.5


def test_the_controllers_host_dropped_mid_run_means_zero_current_and_a_finished_recording(run, hosts):
    """The plant and the recorder on A, the controller on B; B's end of the veth goes down mid-run."""
    plant = run.start("a", ["plant", "--listen", f"tcp/0.0.0.0:{two_hosts.PORT}", "--config", "paper-n15",
                            "--clock", "realtime", "--t-end", "600000", "--set", "controller.name=constant",
                            "--set", f"faults.controller_timeout_s={CUT_TIMEOUT_S:g}", "--progress", "0"])
    rec = run.start("a", ["recorder", "--connect", f"tcp/127.0.0.1:{two_hosts.PORT}", "--out", "recordings/cut.mcap"])
    run.start("b", ["controller", "--connect", f"tcp/{HOST_A}:{two_hosts.PORT}"])
    plant.wait_for_text("stepping:", 60)
    time.sleep(1.0)
    cut_ns = time.time_ns()
    hosts.link("b", up=False)
    try:
        assert plant.wait(30) == 1, plant.err[-3000:]
        assert rec.wait(30) == 0, rec.err[-2000:]  # the plant ended the run (with an error): a finished file
    finally:
        hosts.link("b", up=True)
    assert "controller lost at step" in plant.err and "faults.on_controller_lost=stop" in plant.err, plant.err[-2000:]
    summary, _, topics = read(run.folder / "recordings" / "cut.mcap")
    assert summary is not None, "the recording was not finished"
    events = [(m.log_time, decode(m.data, Event)) for _, m in by_suffix(topics, "events")]
    (lost_at, lost), = [(t, e) for t, e in events if e.kind == "controller_lost"]
    # the input watchdog, or the token going with the link Zenoh closed after the put it held
    assert json.loads(lost.detail)["why"], lost.detail
    assert lost_at - cut_ns <= NOTICED_WITHIN_S * 1e9, (lost_at - cut_ns) / 1e9
    applied = decoded(topics, "plant/applied", Currents)
    before = [a for a in applied if INIT <= a.step <= lost.step]
    assert any(np.all(a.amplitude == CFG.controller.constant) for a in before), "the loop ran across the hosts"
    assert all(not a.amplitude.any() for a in applied if a.step > lost.step), "non-zero current after the loss"
