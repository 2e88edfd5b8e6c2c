"""Fixtures for tests that start nodes: ports, key prefixes, processes that never outlive a test."""

from __future__ import annotations

import os
import re
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from spikeloop import config
from spikeloop.nodes.runtime import free_port

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def prefix(request) -> str:
    """A key prefix no other test (or other person's run on this machine) uses."""
    name = re.sub(r"[^A-Za-z0-9_-]", "-", request.node.name)[:40]
    return f"test/{name}-{secrets.token_hex(4)}"


class Proc:
    """A process with its output in files; `group`: it leads a process group of its own, all of which
    close() kills (what it started too, e.g. the controller's planner)."""

    def __init__(self, name: str, argv: list[str], logdir: Path, cwd: Path = REPO, group: bool = False):
        self.name, self.group = name, group
        self.out_path, self.err_path = logdir / f"{name}.out", logdir / f"{name}.err"
        # Files, not pipes: a test that reads nothing must not stall a chatty node.
        self._out, self._err = open(self.out_path, "w"), open(self.err_path, "w")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.popen = subprocess.Popen(argv, stdout=self._out, stderr=self._err, cwd=cwd, env=env, start_new_session=group)

    @property
    def out(self) -> str:
        return self.out_path.read_text()

    @property
    def err(self) -> str:
        return self.err_path.read_text()

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name} still running after {timeout} s\n--- stderr\n{self.err[-3000:]}") from None

    def wait_for_text(self, text: str, timeout: float, stream: str = "err") -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in getattr(self, stream):
                return
            if self.popen.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{self.name}: {text!r} not seen within {timeout} s\n--- {stream}\n{getattr(self, stream)[-3000:]}")

    def interrupt(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)

    def close(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
            try:
                self.popen.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        if self.group:
            try:
                os.killpg(self.popen.pid, signal.SIGKILL)
            except ProcessLookupError:  # nothing of the group left
                pass
        self._out.close()
        self._err.close()


class Spawner:
    def __init__(self, logdir: Path):
        self.logdir = logdir
        self.procs: list[Proc] = []

    def node(self, name: str, *args: str, label: str | None = None) -> Proc:
        """`python -m spikeloop.nodes.<name> args...`, killed at teardown if still running."""
        p = Proc(label or name, [sys.executable, "-m", f"spikeloop.nodes.{name}", *args], self.logdir)
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in reversed(self.procs):
            p.close()


@pytest.fixture
def spawn(tmp_path):
    s = Spawner(tmp_path)
    try:
        yield s
    finally:
        s.close()


def launch(args: list[str], timeout: float, logdir: Path) -> tuple[int, str, str]:
    """`python -m spikeloop.tools.run args...`; on timeout its whole process group (the nodes too) is killed."""
    if "--prefix" not in args:
        args = [*args, "--prefix", f"test/run-{secrets.token_hex(4)}"]
    out, err = logdir / "run.out", logdir / "run.err"
    with open(out, "w") as fo, open(err, "w") as fe:
        p = subprocess.Popen(
            [sys.executable, "-m", "spikeloop", "run", *args], stdout=fo, stderr=fe, cwd=REPO, start_new_session=True
        )
        try:
            rc = p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
            raise AssertionError(f"spikeloop run did not finish within {timeout} s\n{err.read_text()[-3000:]}") from None
    return rc, out.read_text(), err.read_text()


# The paper presets, loaded once per test module.
@pytest.fixture(scope="module")
def n15():
    return config.load("paper-n15")


@pytest.fixture(scope="module")
def n30():
    return config.load("paper-n30")


def plant_run_id(session, keys, timeout: float = 90.0) -> str:
    """The run id of the plant on `keys`' prefix, asked as a controller does: what a test that plays
    the controller must stamp on its currents and its liveliness token to be taken for the run's."""
    from spikeloop.messages import RunInfo, decode
    from spikeloop.nodes.runinfo import runinfo_replies

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for _, payload, encoding in runinfo_replies(session, keys):
            return decode(payload, RunInfo, encoding=encoding).run_id
        time.sleep(0.1)
    raise AssertionError(f"no plant answered on {keys.runinfo} within {timeout} s")
