"""`spikeloop report --plots`: the figures show the recording's data, not merely some pixels.

Each figure is taken as report draws it, before it is written, and its
artists are compared with the samples read straight from the MCAP file.
"""

from __future__ import annotations


import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.image import imread
from matplotlib.text import Annotation
from mcap.reader import make_reader

from spikeloop.tools import cli
from spikeloop.messages import Currents, Keys, Potentials, decode
from spikeloop.tools import report as report_cmd
from spikeloop.tools.recording import open_recording
from tests.test_recordings import write_recording


@pytest.fixture(scope="module")
def drawn(tmp_path_factory):
    d = tmp_path_factory.mktemp("plots")
    path = d / "r.mcap"
    made = write_recording(path, controller="random")
    figures = {}
    real_save = report_cmd._save

    def save(fig, out, name, *formats):
        figures[name] = fig
        return real_save(fig, out, name, *formats)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(report_cmd, "_save", save)
        assert cli.main(["report", str(path), "--plots", str(d / "out"), "--json"]) == 0
    cfg = made["cfg"]
    k, init = Keys("spikeloop"), cfg.init.steps
    with open(path, "rb") as f:
        msgs = [(ch.topic, m.data) for _, ch, m in make_reader(f).iter_messages()]
    pots = [decode(b, Potentials) for t, b in msgs if t == k.potentials]
    applied = [decode(b, Currents) for t, b in msgs if t == k.applied]
    currents = [decode(b, Currents) for t, b in msgs if t == k.currents]
    return {
        "figures": figures, "dir": d / "out", "cfg": cfg, "net": open_recording(path).run().network,
        "v": np.array([p.v for p in pots if p.step >= init]),
        "applied": np.array([a.amplitude for a in applied if a.step >= init]),
        "solve_ms": np.array([c.solve_ms for c in currents]),
    }


def data_lines(ax, length):
    """The plotted series (not the threshold and switching-time guides) of one axes."""
    return [ln for ln in ax.lines if len(ln.get_xdata()) == length]


def test_every_figure_is_written_at_its_size(drawn):
    assert {f"{name}.png" for name in drawn["figures"]} == set(report_cmd.PLOTS)
    for name, (w, h) in report_cmd.PLOTS.items():
        img = imread(drawn["dir"] / name)
        assert img.shape[:2] == (h, w)
        assert len(np.unique(img.reshape(-1, img.shape[-1]), axis=0)) > 10, f"{name} is blank"


def test_potentials_figure_plots_each_module_s_recorded_potentials(drawn):
    v, net, cfg = drawn["v"], drawn["net"], drawn["cfg"]
    assert v.shape == (cfg.n_steps + 1, net.n)
    axes = drawn["figures"]["potentials"].axes
    assert len(axes) == 3
    for m, (ax, idx) in enumerate(zip(axes, (net.ctrl, net.v1, net.v2))):
        # the traces, clipped at v_peak (spikes are marks of their own), over the control steps
        lines = [ln for ln in ax.lines if ln.get_marker() != "v" and len(ln.get_xdata()) >= v.shape[0]]
        got = sorted(tuple(np.asarray(ln.get_ydata(), dtype=float)[-v.shape[0]:]) for ln in lines)
        want = sorted(tuple(np.minimum(v[:, i], cfg.neuron.v_peak)) for i in idx)
        assert np.allclose(got, want), f"module {report_cmd.MODULE_NAMES[m]}"
        assert all(to_rgba(ln.get_color()) == to_rgba(report_cmd.MODULE_COLOURS[m]) for ln in lines)


def test_inputs_figure_plots_the_applied_currents(drawn):
    applied, net = drawn["applied"], drawn["net"]
    fig = drawn["figures"]["inputs"]
    lines = [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_drawstyle() == "steps-post"]
    assert len(lines) == net.ctrl.size
    for c, ln in enumerate(lines):
        # a step trace holds each 1 ms input until the next step: one more point than inputs
        np.testing.assert_array_equal(np.asarray(ln.get_ydata())[: applied.shape[0]], applied[:, c])
    assert applied.any(), "a recording with some input, so the check above means something"


def test_raster_marks_exactly_the_recorded_fires_in_module_colours(drawn):
    v, net, cfg = drawn["v"], drawn["net"], drawn["cfg"]
    (ax,) = drawn["figures"]["raster"].axes
    fires = {(k * cfg.neuron.dt, i) for k, i in zip(*np.nonzero(v >= cfg.neuron.v_peak))}
    assert fires, "a recording where something fires"
    marked = set()
    for m, (coll, idx) in enumerate(zip(ax.collections, (net.ctrl, net.v1, net.v2))):
        pts = {(float(x), int(y)) for x, y in coll.get_offsets()}
        assert {i for _, i in pts} <= set(idx.tolist()), report_cmd.MODULE_NAMES[m]
        assert np.allclose(coll.get_facecolor(), to_rgba(report_cmd.MODULE_COLOURS[m]))
        marked |= pts
    assert marked == fires


def test_solve_time_histogram_counts_every_control_step(drawn):
    solve = drawn["solve_ms"]
    (ax,) = drawn["figures"]["solve_time"].axes
    assert sum(p.get_height() for p in ax.patches) == solve.size == drawn["cfg"].n_steps
    (median,) = [ln for ln in ax.lines if ln.get_linestyle() == "--"]
    assert np.allclose(median.get_xdata(), np.median(solve))


def test_network_figure_draws_each_edge_once(drawn):
    net = drawn["net"]
    (ax,) = drawn["figures"]["network"].axes
    arrows = [t for t in ax.texts if isinstance(t, Annotation)]
    pos = report_cmd._layout(type("M", (), {"network": net})())
    at = {tuple(np.round(p, 9)): i for i, p in enumerate(pos)}
    drawn_edges = sorted((at[tuple(np.round(a.xyann, 9))], at[tuple(np.round(a.xy, 9))]) for a in arrows)
    assert drawn_edges == sorted(zip(net.src.tolist(), net.dst.tolist()))
