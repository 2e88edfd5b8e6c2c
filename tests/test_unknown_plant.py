"""The unknown plant over the bus: a private plant, identification from a recording, control with a given model."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from spikeloop.messages import RUN_METADATA
from spikeloop.tools import cli
from spikeloop.tools.recording import open_recording

from .conftest import REPO

pytestmark = pytest.mark.slow
CLI = [sys.executable, "-m", "spikeloop"]


# Seed 0's first plan is predicted to fail: without the first solve's rescue stages a run of it is
# half a minute shorter, and what the tests below compare is the same.
QUICK = ("--set", "controller.rescue_rounds=0", "--set", "controller.rescue_restarts=0", "--set", "controller.head_rounds=0",
         "--set", "controller.evolve_rounds=0")


def spikeloop(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, cwd=REPO, timeout=timeout)


@pytest.fixture(scope="module")
def exploration(tmp_path_factory):
    """300 ms of the random controller on a noiseless paper-n15 plant, recorded."""
    path = tmp_path_factory.mktemp("explore") / "explore.mcap"
    p = spikeloop("run", "paper-n15", "--controller", "random", "--t-end", "300", "--out", str(path))
    assert p.returncode == 0, p.stderr
    return path


def test_identify_recovers_the_network_of_a_noiseless_recording(exploration, tmp_path, capsys):
    out = tmp_path / "model.json"
    assert cli.main(["identify", str(exploration), "--out", str(out), "--truth", str(exploration), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    t = res["truth"]
    assert t["precision"] == 1.0 and t["recall_identifiable"] == 1.0 and t["sign_errors"] == 0, t
    assert t["weight_max_error"] < 1e-3 and max(t[f"{k}_rel_error"] for k in "abcd") < 1e-3, t
    model = json.loads(out.read_text())
    assert {"n", "ctrl", "v1", "v2", "inhibitory", "edges", "i_ex", "i_in", "weights", "neuron", "synapse"} <= set(model)
    assert len(model["weights"]) == len(model["edges"]) == t["model_edges"]
    # an existing model is not replaced unless asked
    assert cli.main(["identify", str(exploration), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert cli.main(["identify", str(exploration), "--out", str(out), "--overwrite"]) == 0
    text = capsys.readouterr().out
    assert "noise told from the residuals" in text and "controller.noise_std" not in text, text  # a noiseless plant


def test_identify_refuses_what_is_not_a_recording(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    assert cli.main(["identify", str(bad), "--out", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("spikeloop identify: "), err
    assert not (tmp_path / "m.json").exists()


@pytest.mark.parametrize("extra, what", [(["--truth-set", "neuron.jitter=0.1"], "--truth-set applies"),
                                         (["--seed", "3"], "--seed applies"),
                                         (["--truth", "REC.mcap", "--seed", "3"], "--seed applies"),
                                         (["--seed", "-1"], "argument --seed")])
def test_identify_refuses_truth_options_it_would_ignore(tmp_path, capsys, extra, what):
    with pytest.raises(SystemExit) as e:
        cli.main(["identify", "x.mcap", "--out", str(tmp_path / "m.json"), *extra])
    assert e.value.code == 2 and what in capsys.readouterr().err


def test_a_private_plant_publishes_and_records_no_network(tmp_path):
    path = tmp_path / "private.mcap"
    p = spikeloop("run", "paper-n15", "--controller", "random", "--t-end", "40", "--private", "--seed", "3",
                  "--set", "neuron.jitter=0.1", "--out", str(path))
    assert p.returncode == 0, p.stderr
    rec = open_recording(path)
    meta = rec.run()
    assert meta.config.plant.private and meta.seed == 0 and len(meta.network.src) == 0
    assert not meta.network.inhibitory.any() and meta.network.i_ex == 0.0
    md = rec.metadata[RUN_METADATA]
    cfg = json.loads(md["config_json"])
    assert not {"a", "b", "c", "d", "jitter", "type"} & set(cfg["neuron"]) and set(cfg["neuron"]) == {"v_peak", "dt"}
    assert "p_in" not in cfg["network"] and "sigma" not in cfg["synapse"]
    assert json.loads(md["network_json"])["edges"] == []
    # the summary on the bus does not give the seed away either
    end = rec.end_summary()
    assert end["seed"] == 0 and end["fingerprint"] == meta.network.fingerprint()
    # and the fires it counted are those of the real network, which has edges: something fired
    assert sum(end["fires"].values()) > 0


def test_a_private_plant_needs_a_model(tmp_path):
    p = spikeloop("run", "paper-n15", "--t-end", "20", "--private", "--out", str(tmp_path / "x.mcap"))
    assert p.returncode == 2 and "--private" in p.stderr and "--model" in p.stderr, p.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_controller_refuses_a_model_of_another_network(exploration, tmp_path):
    model = tmp_path / "n30.json"
    from spikeloop import config, model as model_mod
    from spikeloop.network import generate

    cfg = config.load("paper-n30")
    model_mod.save(model_mod.from_network(generate(cfg, 0), cfg), model)
    p = spikeloop("run", "paper-n15", "--t-end", "20", "--model", str(model), "--out", str(tmp_path / "x.mcap"))
    assert p.returncode == 2, p.stderr  # refused before any node starts
    assert "the model has 30 neurons, the plant 15" in p.stderr, p.stderr
    junk = tmp_path / "junk.json"
    junk.write_text("{}")
    p = spikeloop("run", "paper-n15", "--t-end", "20", "--model", str(junk), "--out", str(tmp_path / "y.mcap"))
    assert p.returncode == 2 and "not a network model: no field 'n'" in p.stderr, p.stderr
    bad = json.loads(model.read_text())
    bad["edges"][0] = [0, 99]
    junk.write_text(json.dumps(bad))
    p = spikeloop("run", "paper-n30", "--t-end", "20", "--model", str(junk), "--out", str(tmp_path / "z.mcap"))
    assert p.returncode == 2 and "edges name neurons outside 0..29" in p.stderr and "Traceback" not in p.stderr, p.stderr
    bad["edges"][0] = [0, 1]
    bad["weights"][0] = float("nan")
    junk.write_text(json.dumps(bad))
    p = spikeloop("run", "paper-n30", "--t-end", "20", "--model", str(junk), "--out", str(tmp_path / "z.mcap"))
    assert p.returncode == 2 and "weights must be finite" in p.stderr, p.stderr


def test_plant_set_changes_the_plant_and_not_the_controllers_model(tmp_path):
    path = tmp_path / "hard.mcap"
    p = spikeloop("run", "paper-n15", "--controller", "default", "--t-end", "20", "--plant-set", "synapse.model=hard",
                  "--out", str(path), *QUICK)
    assert p.returncode == 0, p.stderr
    assert open_recording(path).run().config.synapse.model == "hard"  # the plant ran what it was told
    assert "planning with the model" in p.stderr and "nominal-model.json" in p.stderr, p.stderr


def test_control_with_an_identified_model_over_the_bus(exploration, tmp_path):
    """The whole loop: identify from the exploration, then control a private plant with the model."""
    model = tmp_path / "model.json"
    assert spikeloop("identify", str(exploration), "--out", str(model)).returncode == 0
    out = tmp_path / "controlled.mcap"
    p = spikeloop("run", "paper-n15", "--t-end", "20", "--private", "--model", str(model), "--out", str(out), *QUICK)
    assert p.returncode == 0, p.stderr
    # noiselessly identified, the model is the network: the run is the exact-model run, step for step
    q = spikeloop("run", "paper-n15", "--t-end", "20", "--out", str(tmp_path / "exact.mcap"), *QUICK)
    assert q.returncode == 0, q.stderr
    a, b = (open_recording(f).trajectory() for f in (out, tmp_path / "exact.mcap"))
    assert np.allclose(a.applied, b.applied, atol=1e-6), (a.applied, b.applied)
