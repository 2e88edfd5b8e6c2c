"""`spikeloop bench --only recording --quick`: the shape of its figures (no sizes or times asserted)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from spikeloop.benchmarks import recording_memory
from spikeloop.tools import bench

from .conftest import REPO


@pytest.mark.slow
def test_quick_recording_part_reports_rss_against_size_for_each_file():
    out = subprocess.run([sys.executable, "-m", "spikeloop", "bench", "--only", "recording", "--quick", "--json"],
                         capture_output=True, text=True, timeout=600, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout)
    assert set(r) == {"machine", "quick", "recording", "wall_s"} and r["quick"] is True
    rm = r["recording"]
    assert "skipped" not in rm, rm
    assert set(rm) == {"preset", "rows", "report", "info", "in_memory"}
    assert [x["seconds"] for x in rm["rows"]] == list(recording_memory.QUICK["seconds"])
    for x in rm["rows"]:
        assert set(x) == {"seconds", "steps", "n", "size_mb", "report_peak_rss_mb", "report_wall_s", "fires_agree",
                          "info_peak_rss_mb", "info_wall_s", "in_memory_peak_rss_mb", "in_memory_wall_s"}
        assert x["fires_agree"] is True
    for fit in (rm["report"], rm["info"], rm["in_memory"]):
        assert set(fit) == {"ratio_largest_smallest", "slope_mb_per_mb"}
    text = bench.render(r)
    assert "recording memory" in text and "slope" in text
