"""What a person at a terminal gets: -q / -v, progress bars only on a terminal, a closed pipe ends quietly."""

from __future__ import annotations

import fcntl
import os
import pty
import struct
import subprocess
import sys
import termios
import time

import pytest

from spikeloop.nodes import console, runtime

from .conftest import REPO

CLI = [sys.executable, "-m", "spikeloop"]


def test_log_levels_follow_the_message_and_quiet(capsys):
    console.setup(-1, zenoh_log=False)
    try:
        log = runtime.Log("plant")
        log("stepping: 10 init")
        log("warning: something odd")
        log("error: it broke")
        err = capsys.readouterr().err.splitlines()
        assert err == ["[plant] warning: something odd", "[plant] error: it broke"]
        console.setup(1, zenoh_log=False)
        log.debug("details")
        log("stepping again")
        assert capsys.readouterr().err.splitlines() == ["[plant] details", "[plant] stepping again"]
    finally:
        console.setup(0, zenoh_log=False)


def test_quiet_and_verbose_are_options_of_every_command():
    from spikeloop.tools import cli

    for name in cli.COMMANDS:
        parser, _ = cli.parser(name)
        assert parser.parse_args(["-q", *REQUIRED.get(name, [])]).verbosity == -1, name
        assert parser.parse_args(["-v", *REQUIRED.get(name, [])]).verbosity == 1, name


REQUIRED = {
    "run": ["paper-n15"], "recorder": ["--out", "x.mcap"], "replay": ["x.mcap"], "evaluate": ["paper-n15"],
    "info": ["x.mcap"], "report": ["x.mcap"], "recover": ["a.mcap", "b.mcap"], "layout": ["--config", "paper-n15", "--out", "x.json"],
    "secure-config": ["out"], "identify": ["x.mcap", "--out", "m.json"],
}


def test_no_progress_bar_in_a_pipe():
    p = subprocess.run([*CLI, "evaluate", "paper-n15", "--seeds", "0:2", "--controller", "none"], capture_output=True,
                       text=True, cwd=REPO, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "\r" not in p.stderr and "seed/s" not in p.stderr and "it/s" not in p.stderr, p.stderr


def _on_a_terminal(argv: list[str], timeout: float = 300) -> tuple[int, str]:
    """Run argv with stdout and stderr on a pseudo-terminal of 100 columns; (status, everything it drew)."""
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 100, 0, 0))
    p = subprocess.Popen(argv, stdout=follower, stderr=follower, stdin=subprocess.DEVNULL, cwd=REPO, close_fds=True)
    os.close(follower)
    out, deadline = b"", time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            chunk = os.read(leader, 65536)
        except OSError:  # the follower side closed: the process is done
            break
        if not chunk:
            break
        out += chunk
    os.close(leader)
    return p.wait(timeout=30), out.decode("utf-8", "replace")


@pytest.mark.slow
def test_progress_bar_on_a_terminal():
    rc, out = _on_a_terminal([*CLI, "evaluate", "paper-n15", "--seeds", "0:2", "--controller", "none"])
    assert rc == 0, out
    assert "2/2" in out and "seed" in out and "100%" in out, out
    rc, out = _on_a_terminal([*CLI, "-q", "evaluate", "paper-n15", "--seeds", "0:2", "--controller", "none"])
    assert rc == 0 and "100%" not in out, out


@pytest.mark.slow
def test_a_closed_pipe_ends_quietly_with_the_run_finished(tmp_path):
    out = tmp_path / "run.mcap"
    p = subprocess.Popen([*CLI, "run", "paper-n15", "--controller", "random", "--t-end", "60", "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO, text=True)
    p.stdout.readline()  # the first line, then the reader goes away
    p.stdout.close()
    err = p.stderr.read()
    assert p.wait(timeout=300) == 0, err
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert out.is_file(), err


@pytest.mark.slow
def test_zenohs_own_log_has_no_colour_codes_in_a_file(tmp_path):
    log = tmp_path / "router.log"
    port = runtime.free_port()
    env = {k: v for k, v in os.environ.items() if k != "NO_COLOR"} | {"RUST_LOG": "info"}
    with open(log, "w") as f:
        p = subprocess.Popen([sys.executable, "-m", "spikeloop", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                             stdout=f, stderr=subprocess.STDOUT, cwd=REPO, env=env)
        try:
            deadline = time.monotonic() + 30
            while "routing on" not in log.read_text() and time.monotonic() < deadline:
                time.sleep(0.1)
        finally:
            p.terminate()
            p.wait(timeout=30)
    text = log.read_text()
    assert "zenoh" in text and "\x1b[" not in text, text[-2000:]
