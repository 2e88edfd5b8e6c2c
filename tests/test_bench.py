"""`spikeloop bench`: one quick part through the real command, its JSON and its text."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from spikeloop.tools import bench

from .conftest import REPO

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions


@pytest.fixture(scope="module")
def controller_part():
    out = subprocess.run([sys.executable, "-m", "spikeloop", "bench", "--only", "controller", "--quick", "--json"],
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout)


def test_quick_controller_part_measures_both_controllers_against_the_paper(controller_part):
    r = controller_part
    assert r["quick"] is True and set(r) == {"machine", "quick", "controller", "wall_s"}
    c = r["controller"]
    assert c["seeds"] == [0]
    for preset, paper_s in (("paper-n15", 106.0), ("paper-n30", 353.0)):
        for ctl in ("default", "paper"):
            row = c[f"{preset}/{ctl}"]
            assert "skipped" not in row, row
            assert row["steps"] == 20, row  # one seed of 20 control steps
            assert 0 < row["median_solve_ms"] <= row["p99_solve_ms"]
            assert row["paper_solve_ms"] == paper_s * 1e3
            assert row["speedup_vs_paper"] == pytest.approx(row["paper_solve_ms"] / row["median_solve_ms"])
            assert row["success_rate"] in (0.0, 1.0)
    # README: seed 0 of paper-n15 is won by the first solve's evolutionary search (and by no other stage).
    assert c["paper-n15/default"]["success_rate"] == 1.0


def test_text_rendering_of_the_same_figures(controller_part):
    text = bench.render(controller_part)
    for key in ("paper-n15/default", "paper-n15/paper", "paper-n30/default", "paper-n30/paper"):
        v = controller_part["controller"][key]
        (line,) = [ln for ln in text.splitlines() if ln.strip().startswith(key + " ")]
        assert f"median {v['median_solve_ms']:9.1f} ms" in line and f"{v['speedup_vs_paper']:,.0f}x faster" in line
        assert f"vs paper {v['paper_solve_ms'] / 1e3:.0f} s" in line and "(20 steps)" in line


def test_the_realtime_bound_is_lockstep_with_real_time_plan_ages():
    from spikeloop.benchmarks import realtime

    r = realtime.bound(range(1, 2), presets=("paper-n15",), delay=40, rounds=(0, 2), baseline_ms=200.0)
    rows = {(x["delay"], x["rounds"]): x for x in r["rows"]}
    assert set(rows) == {(0, 8), (40, 0), (40, 2)}
    assert all(x["rates"] and 0.0 <= x["rate"] <= 1.0 and x["cpu_ms_per_period"] > 0 for x in rows.values())
    # deterministic for a seed: the same call gives the same rates
    again = realtime.bound(range(1, 2), presets=("paper-n15",), delay=40, rounds=(2,), baseline_ms=200.0)
    assert again["rows"][1]["rates"] == rows[(40, 2)]["rates"]
    text = "\n".join(realtime.format_bound(r))
    assert "paper-n15" in text and "delay" in text


def test_the_realtime_bound_refuses_a_delay_below_one(capsys):
    from spikeloop.benchmarks import realtime

    with pytest.raises(SystemExit) as e:
        realtime.main(["--bound", "--delay", "0"])
    assert e.value.code == 2 and "--delay must be at least 1" in capsys.readouterr().err
