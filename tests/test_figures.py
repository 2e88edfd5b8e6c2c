"""The figures of `report --plots` and the Foxglove layout of `spikeloop layout`, checked against the run they show."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from spikeloop.tools import cli
from spikeloop.tools import report as report_cmd
from spikeloop.tools.recording import open_recording

from .test_recordings import _png_size, write_recording

REPO = Path(__file__).resolve().parent.parent


def _indices(text: str) -> set[int]:
    return {int(x) for x in re.findall(r"\.v\[(\d+)\]", text)}


def test_layout_for_paper_n30_covers_every_neuron_on_simulation_time(tmp_path, capsys):
    out = tmp_path / "n30.json"
    assert cli.main(["layout", "--config", "paper-n30", "--out", str(out)]) == 0
    text = out.read_text()
    lay = json.loads(text)
    assert _indices(text) == set(range(30))
    pots = [c for pid, c in lay["configById"].items() if pid.startswith("Plot!v_")]
    assert len(pots) == 3
    for c in pots:
        assert c["xAxisVal"] == "custom"
        assert c["xAxisPath"]["value"] == '"spikeloop/plant/potentials".time_ms'
        assert all(s["xValuePath"].endswith(".time_ms") for s in c["paths"])
    # V_ctrl of paper-n30 is 0-9: the currents panel has its ten neurons, drawn as steps.
    cur = lay["configById"]["Plot!currents"]
    assert [s["label"] for s in cur["paths"]] == [f"I{i}" for i in range(10)]
    assert all(s["lineInterpolation"] == "step" for s in cur["paths"])
    # Every panel the layout tree names is configured, and every configured one is placed.
    placed = set(re.findall(r'"((?:Plot|StateTransitions|RawMessages)![^"]+)"', json.dumps(lay["layout"])))
    assert placed == set(lay["configById"])


def test_layout_follows_a_recording_prefix_and_refuses_to_replace(tmp_path, capsys):
    rec = tmp_path / "lab.mcap"
    write_recording(rec, prefix="lab/run7")
    out = tmp_path / "lab.json"
    assert cli.main(["layout", "--config", str(rec), "--out", str(out)]) == 0
    values = [s["value"] for c in json.loads(out.read_text())["configById"].values() for s in c.get("paths", [])]
    assert '"lab/run7/plant/potentials".v[14]' in values
    assert values and all(v.startswith('"lab/run7/') for v in values)
    out.write_text("mine")
    assert cli.main(["layout", "--config", "paper-n15", "--out", str(out)]) == 2
    assert out.read_text() == "mine"
    assert "exists" in capsys.readouterr().err
    assert cli.main(["layout", "--config", "no-such-preset", "--out", str(tmp_path / "x.json")]) == 2
    capsys.readouterr()
    for extra in (["--seed", "3"], ["--set", "neuron.dt=0.5"]):  # a recording's network is its own: not silently ignored
        with pytest.raises(SystemExit) as e:
            cli.main(["layout", "--config", str(rec), "--out", str(tmp_path / "y.json"), *extra])
        assert e.value.code == 2 and "a recording carries its own run" in capsys.readouterr().err
    assert not (tmp_path / "y.json").exists()


def test_report_refuses_figure_options_without_plots(tmp_path, capsys):
    rec = tmp_path / "r.mcap"
    write_recording(rec)
    for extra, named in ((["--overwrite"], "--overwrite"), (["--format", "svg"], "--format")):
        with pytest.raises(SystemExit) as e:
            cli.main(["report", str(rec), *extra])
        assert e.value.code == 2 and f"{named} is about the figures: it needs --plots DIR" in capsys.readouterr().err


def test_shipped_layout_is_the_generated_one(tmp_path):
    out = tmp_path / "n15.json"
    assert cli.main(["layout", "--config", "paper-n15", "--out", str(out)]) == 0
    assert json.loads(out.read_text()) == json.loads((REPO / "recordings" / "foxglove-layout.json").read_text())


@pytest.fixture(scope="module", params=["paper-n15", "paper-n30"])
def run(request, tmp_path_factory):
    path = tmp_path_factory.mktemp(request.param) / "run.mcap"
    write_recording(path, preset=request.param, seed=1, controller="default")
    return path


def _capture(monkeypatch) -> dict:
    figs: dict = {}
    real = report_cmd._save

    def save(fig, out, name, formats=("png",)):
        figs[name] = fig
        return real(fig, out, name, formats)

    monkeypatch.setattr(report_cmd, "_save", save)
    return figs


def test_every_figure_in_png_and_svg_and_what_they_draw(run, tmp_path, monkeypatch, capsys):
    figs = _capture(monkeypatch)
    out = tmp_path / "plots"
    assert cli.main(["report", str(run), "--plots", str(out), "--format", "png", "svg", "--json"]) == 0
    paths = [Path(p) for p in json.loads(capsys.readouterr().out)["plots"]]
    stems = {n[:-4] for n in report_cmd.PLOTS}
    assert {p.name for p in paths} == {f"{s}.{f}" for s in stems for f in ("png", "svg")}
    for p in paths:
        if p.suffix == ".png":
            assert _png_size(p) == report_cmd.PLOTS[p.name]
        else:
            assert p.read_text().lstrip().startswith("<?xml") and "<svg" in p.read_text()

    r = open_recording(run)
    meta, traj = r.run(), r.trajectory()
    v_peak, net = meta.config.neuron.v_peak, meta.network
    v_all = np.concatenate([traj.v_init, traj.v])

    # Potentials: traces never above v_peak, and one spike mark per recorded fire.
    pot = figs["potentials"]
    marks = 0
    for ax, idx in zip(pot.axes, (net.ctrl, net.v1, net.v2)):
        assert "model units" in ax.get_ylabel()
        for line in ax.get_lines():
            y = np.asarray(line.get_ydata(), dtype=float)
            if line.get_marker() == "v":
                marks += y.size
                assert np.all(y > v_peak)
            elif np.size(line.get_xdata()) > 2:
                assert np.nanmax(y) <= v_peak
        assert (v_all[:, idx] >= v_peak).sum() == sum(
            np.asarray(l.get_ydata()).size for l in ax.get_lines() if l.get_marker() == "v")
    assert marks == int((v_all >= v_peak).sum()) > 0

    # Currents: one step trace per V_ctrl neuron, in model units, equal to what the plant applied.
    inp = figs["inputs"]
    steps = [l for ax in inp.axes for l in ax.get_lines() if l.get_drawstyle() == "steps-post"]
    assert len(steps) == net.ctrl.size
    for c, line in enumerate(steps):
        assert np.array_equal(np.asarray(line.get_ydata())[:-1], traj.applied[:, c])
    assert "model units" in inp.get_supylabel()

    # Raster: T_s marked, one tick per fire of the control phase, coloured by module.
    ax = figs["raster"].axes[0]
    from matplotlib.collections import LineCollection, PathCollection, PolyCollection

    marked = [seg[:, 0] for c in ax.collections if isinstance(c, LineCollection) for seg in c.get_segments()]
    assert any(np.allclose(x, meta.config.task.t_s) for x in marked)
    # each phase shaded in the colour of its targeted module: one box per phase, V1's then V2's
    shaded = [len(c.get_paths()) for c in ax.collections if isinstance(c, PolyCollection)]
    phases = int(np.ceil(meta.config.task.t_e / meta.config.task.t_s))
    assert shaded == [(phases + 1) // 2, phases // 2]
    fired = traj.v >= v_peak
    counts = [len(c.get_offsets()) for c in ax.collections if isinstance(c, PathCollection) and len(c.get_offsets())]
    assert counts == [int(fired[:, idx].sum()) for idx in (net.ctrl, net.v1, net.v2) if fired[:, idx].any()]

    # Network: one arrow per edge, inhibitory ones dashed.
    arrows = [a for a in figs["network"].axes[0].texts if getattr(a, "arrow_patch", None) is not None]
    assert len(arrows) == net.n_edges
    assert sum(a.arrow_patch.get_linestyle() != "-" for a in arrows) == int(net.inhibitory[net.src].sum())


def test_long_runs_add_per_period_success(tmp_path, monkeypatch, capsys):
    rec = tmp_path / "long.mcap"
    write_recording(rec, preset="paper-n15", seed=1, controller="random", overrides=("task.t_e=100",))
    figs = _capture(monkeypatch)
    assert cli.main(["report", str(rec), "--plots", str(tmp_path / "p"), "--json"]) == 0
    a = json.loads(capsys.readouterr().out)
    names = {Path(p).name for p in a["plots"]}
    assert names == set(report_cmd.PLOTS) | set(report_cmd.LONG_RUN_PLOTS)
    assert _png_size(tmp_path / "p" / "success.png") == report_cmd.LONG_RUN_PLOTS["success.png"]
    r = open_recording(rec)
    per = report_cmd.period_fires(r.run(), r.trajectory())
    assert len(per) == 5
    # The periods partition the run: their fires add up to the run's Table I.
    total = {k: sum(p.as_dict()[k] for p in per) for k in a["fires"]}
    assert total == a["fires"]
    bars = figs["success"].axes[0].patches
    assert [b.get_height() for b in bars] == [p.objective for p in per]


def test_version_is_the_installed_one(capsys):
    import importlib.metadata

    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out == f"spikeloop {importlib.metadata.version('spikeloop')}\n"
