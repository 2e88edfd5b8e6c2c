"""One plant per prefix: a second one refuses to start, and nobody proceeds with two."""

from __future__ import annotations

import json

import zenoh
import pytest

from spikeloop import config
from spikeloop.messages import Keys, RunInfo, encode, zenoh_encoding
from spikeloop import __version__
from spikeloop.network import generate
from spikeloop.nodes import runtime

from .conftest import plant_run_id

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions

# Generous: other people's load on the machine slows start-up, never the verdict.
START_S = 90


def plant(spawn, prefix, seed, *endpoint, label=None, extra=()):
    return spawn.node(
        "plant", *endpoint, "--prefix", prefix, "--config", "paper-n15", "--seed", str(seed), "--no-recorder",
        "--wait-timeout", "120", *extra, label=label,
    )


def test_a_second_plant_on_a_prefix_refuses_to_start(spawn, port, prefix):
    first = plant(spawn, prefix, 0, "--listen", f"tcp/127.0.0.1:{port}", label="plant-a")
    first.wait_for_text("waiting for controller", START_S)
    second = plant(spawn, prefix, 1, "--connect", f"tcp/127.0.0.1:{port}", label="plant-b")
    assert second.wait(START_S) == 1, second.err
    line = [ln for ln in second.err.splitlines() if "error" in ln]
    assert line and "already running" in line[0] and Keys(prefix).alive("plant") in line[0], second.err
    assert "Traceback" not in second.err
    assert first.popen.poll() is None, first.err  # the first one is left alone


def test_a_plant_refuses_to_step_when_another_answers_beside_it(spawn, port, prefix):
    """A second plant this one could not see at start-up (here: this process) answers the RunInfo query."""
    k = Keys(prefix)
    cfg = config.load("paper-n15")
    net = generate(cfg, 1)
    other = encode(RunInfo(cfg.to_json(), json.dumps(net.to_dict(), sort_keys=True), net.fingerprint(), 1, __version__))
    p = plant(spawn, prefix, 0, "--listen", f"tcp/127.0.0.1:{port}")
    p.wait_for_text("waiting for controller", START_S)
    ses = zenoh.open(runtime.zenoh_config(connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        run_id = plant_run_id(ses, k)
        q = ses.declare_queryable(k.runinfo, lambda qq: qq.reply(k.runinfo, other, encoding=zenoh_encoding(RunInfo)))  # noqa: F841
        sub = ses.declare_subscriber(k.potentials, lambda s: None)  # noqa: F841
        token = ses.liveliness().declare_token(k.alive("controller", run_id))  # noqa: F841
        assert p.wait(START_S) == 1, p.err
    finally:
        ses.close()
    assert "other plant" in p.err and "refusing to step" in p.err, p.err
    assert "stepping:" not in p.err


def test_controller_and_recorder_refuse_two_plants(spawn, tmp_path, prefix):
    """Two plants that cannot see each other (own ports), both reached by the controller and the recorder."""
    ports = [runtime.free_port(), runtime.free_port()]
    plants = [plant(spawn, prefix, s, "--listen", f"tcp/127.0.0.1:{p}", label=f"plant-{s}") for s, p in enumerate(ports)]
    for pl in plants:
        pl.wait_for_text("waiting for controller", START_S)
    both = [a for p in ports for a in ("--connect", f"tcp/127.0.0.1:{p}")]
    ctl = spawn.node("controller", *both, "--prefix", prefix, "--wait-timeout", "60")
    rec = spawn.node("recorder", *both, "--prefix", prefix, "--out", str(tmp_path / "two.mcap"), "--wait-timeout", "60")
    for node in (ctl, rec):
        assert node.wait(START_S) == 1, node.err
        errors = [ln for ln in node.err.splitlines() if "error" in ln]
        assert errors and "2 plants answer" in errors[0] and "seed 0" in errors[0] and "seed 1" in errors[0], node.err
    assert "controlling network" not in ctl.err
    for pl in plants:
        assert "stepping:" not in pl.err, pl.err


def test_a_second_controller_on_a_prefix_refuses_to_start(spawn, port, prefix):
    """Two controllers would both answer every step and the plant would apply whichever came first."""
    p = plant(spawn, prefix, 0, "--listen", f"tcp/127.0.0.1:{port}", extra=("--set", "controller.name=random",
                                                                             "--t-end", "600000"))
    p.wait_for_text("waiting for controller", START_S)
    at = ("--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--wait-timeout", "60")
    first = spawn.node("controller", *at, label="controller-a")
    p.wait_for_text("stepping:", START_S)
    second = spawn.node("controller", *at, label="controller-b")
    assert second.wait(START_S) == 1, second.err
    line = [ln for ln in second.err.splitlines() if "error" in ln]
    assert line and "a controller is already running" in line[0] and Keys(prefix).alive("controller") in line[0], second.err
    assert "controlling network" not in second.err
    assert first.popen.poll() is None and p.popen.poll() is None, first.err  # the run goes on
