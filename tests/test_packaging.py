"""spikeloop installs under one import name, whatever the user's working folder holds."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions


def _py(code: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=60)


def test_only_spikeloop_is_importable_at_top_level(tmp_path):
    for name in ("messages", "nodes", "benchmarks"):
        r = _py(f"import {name}", tmp_path)
        assert r.returncode != 0 and "ModuleNotFoundError" in r.stderr, (name, r.stdout, r.stderr)
    r = _py("import spikeloop.tools.cli, spikeloop.messages, spikeloop.benchmarks.soak", tmp_path)
    assert r.returncode == 0, r.stderr


def test_a_users_messages_py_does_not_shadow_the_contract(tmp_path):
    # Child nodes run `python -m spikeloop.nodes.<name>` from the user's folder.
    for name in ("messages", "nodes"):
        (tmp_path / f"{name}.py").write_text("raise SystemExit('shadowed')\n")
    r = subprocess.run([sys.executable, "-m", "spikeloop.nodes.plant", "--help"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "shadowed" not in r.stderr + r.stdout, r.stderr
    r = subprocess.run([sys.executable, "-m", "spikeloop.tools.cli", "bench", "--help"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
