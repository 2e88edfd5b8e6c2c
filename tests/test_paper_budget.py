"""The `paper` controller's budget sweep (benchmarks/paper_budget.py): points kept and resumed, bad input refused."""

from __future__ import annotations

import pytest

from spikeloop.benchmarks import paper_budget


def test_a_point_runs_once_is_kept_and_a_figure_is_not_replaced_unasked(tmp_path, capsys):
    out, fig = tmp_path / "pts", tmp_path / "fig.png"
    point = ["--out", str(out), "--points", "paper-n15:1:0:1"]
    assert paper_budget.main([*point, "--plot", str(fig)]) == 0
    kept = out / "paper-n15_it1_s0-1.json"
    table = capsys.readouterr().out
    assert kept.exists() and fig.stat().st_size > 0 and "paper-n15" in table and "0:1" in table, table
    before = kept.stat().st_mtime_ns
    assert paper_budget.main(point) == 0  # resumed: the kept point is read, not run again
    assert kept.stat().st_mtime_ns == before and capsys.readouterr().out == table
    with pytest.raises(SystemExit) as e:
        paper_budget.main([*point, "--plot", str(fig)])
    assert e.value.code == 2 and "the file exists (--overwrite" in capsys.readouterr().err
    assert paper_budget.main([*point, "--plot", str(fig), "--overwrite"]) == 0


@pytest.mark.parametrize("bad, why", [
    ("paper-n15:x:0:1", "PRESET:ITERATIONS:A:B"), ("paper-n15:10:2:1", "0 <= A < B"),
    ("no-such-preset:10:0:1", "no-such-preset"),
])
def test_a_bad_point_is_one_line_before_anything_runs(tmp_path, capsys, bad, why):
    with pytest.raises(SystemExit) as e:
        paper_budget.main(["--out", str(tmp_path / "pts"), "--points", bad])
    err = capsys.readouterr().err
    assert e.value.code == 2 and why in err and "Traceback" not in err, err
    assert not (tmp_path / "pts").exists()
