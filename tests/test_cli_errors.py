"""Bad input on the command line: a one-line error naming what is wrong and a non-zero exit, never a traceback."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import pytest

from spikeloop.tools import cli as spikeloop_cli
from spikeloop import config, episode
from spikeloop.messages import SUMMARY_TAG

from .conftest import REPO, launch

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions

# Generous bounds: these only keep a broken build from hanging the suite.
CLI_S = 120


def cli(*args: str, timeout: float = CLI_S) -> tuple[int, str]:
    p = subprocess.run([sys.executable, "-m", "spikeloop", *args], capture_output=True, text=True, cwd=REPO,
                       timeout=timeout)
    return p.returncode, p.stdout + p.stderr


def out_arg(node: str) -> list[str]:
    return ["--out", "x.mcap"] if node == "recorder" else []


def refused(rc: int, out: str, *fragments: str) -> None:
    assert rc != 0, out
    assert "Traceback" not in out and "KeyboardInterrupt" not in out, out
    for f in fragments:
        assert f in out, (f, out)


@pytest.fixture
def busy_port():
    """A loopback port something else is listening on."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        yield s.getsockname()[1]


def parse_error(capsys, node: str, *argv: str) -> str:
    """The option checks themselves, in-process: argparse exits 2 with a `prog: error: ...` line."""
    parser, _ = spikeloop_cli.parser(node)
    with pytest.raises(SystemExit) as exc:
        parser.parse_args([*argv, *out_arg(node)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith(f"spikeloop {node}: error: "), err
    return err


def test_run_refuses_a_negative_seed():
    refused(*cli("run", "paper-n15", "--seed", "-1"), "--seed", "expected an integer in 0..18446744073709551615")


@pytest.mark.parametrize("text", ["-1", "18446744073709551616", "1_0", "\u0663", "+3", "3.0", ""])
def test_a_seed_is_a_uint64_in_plain_digits(text):
    """A seed travels as RunInfo's uint64: 2**64 made the plant fail with a traceback after start-up."""
    from spikeloop.nodes.options import seed_range, seed_value

    with pytest.raises(ValueError):
        seed_value(text)
    with pytest.raises(ValueError):
        seed_range(f"{text}:20" if text else ":20")
    assert seed_value("18446744073709551615") == 2**64 - 1
    assert seed_range("3") == range(3, 4) and seed_range(f"5:{2**64}") == range(5, 2**64)
    with pytest.raises(ValueError):
        seed_range(f"5:{2**64 + 1}")


@pytest.mark.parametrize("node", ["plant", "controller", "recorder"])
def test_nodes_refuse_a_negative_seed(capsys, node):
    assert "--seed" in parse_error(capsys, node, "--seed", "-1")


def test_plant_on_a_port_in_use(busy_port, prefix):
    rc, out = cli("plant", "--listen", f"tcp/127.0.0.1:{busy_port}", "--prefix", prefix, "--no-recorder", "--open-loop")
    refused(rc, out, "[plant] error", f"--listen tcp/127.0.0.1:{busy_port}", "address already in use")
    assert len(out.strip().splitlines()) == 1, out


@pytest.mark.parametrize("option", ["--listen", "--connect"])
@pytest.mark.parametrize("node", ["plant", "controller", "recorder"])
@pytest.mark.parametrize("endpoint", ["foo", "tcp/127.0.0.1:notaport", "tcp/127.0.0.1:99999", "tcp/:7447"])
def test_invalid_endpoints(capsys, node, option, endpoint):
    err = parse_error(capsys, node, option, endpoint)
    assert "invalid endpoint" in err and repr(endpoint) in err and option in err, err


def test_an_invalid_connect_endpoint_is_named_not_waited_for():
    rc, out = cli("controller", "--connect", "tcp/127.0.0.1:notaport")
    refused(rc, out, "invalid endpoint 'tcp/127.0.0.1:notaport'")
    assert "no plant answered" not in out


@pytest.mark.parametrize("node", ["plant", "controller", "recorder"])
def test_missing_zenoh_config_file(capsys, node, tmp_path):
    missing = tmp_path / "nowhere.json5"
    err = parse_error(capsys, node, "--zenoh-config", str(missing))
    assert "--zenoh-config" in err and f"no such file: {missing}" in err, err


def test_missing_zenoh_config_file_from_the_command_line(tmp_path):
    refused(*cli("plant", "--zenoh-config", str(tmp_path / "nowhere.json5")), "no such file")


def test_unusable_zenoh_config_file(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("{}")
    rc, out = cli("plant", "--zenoh-config", str(bad), "--no-recorder", "--open-loop")
    refused(rc, out, "[plant] error", "cannot open the Zenoh session", str(bad))
    assert len(out.strip().splitlines()) == 1, out


@pytest.mark.parametrize("node", ["plant", "controller", "recorder", "run"])
@pytest.mark.parametrize("bad", ["a/*/b", "a//b", "/a"])
def test_invalid_prefix(capsys, node, bad):
    argv = ["paper-n15"] if node == "run" else []
    err = parse_error(capsys, node, *argv, "--prefix", bad)
    assert "--prefix" in err and "key prefix" in err, err


def test_run_on_a_port_in_use_fails_before_starting_a_node(busy_port, tmp_path):
    t0 = time.monotonic()
    rc, out, err = launch(["paper-n15", "--port", str(busy_port), "--out", str(tmp_path / "r.mcap")], CLI_S, tmp_path)
    refused(rc, out + err, f"--port {busy_port}", "in use")
    assert "plant      |" not in out + err and not (tmp_path / "r.mcap").exists()
    assert time.monotonic() - t0 < CLI_S


def test_a_port_whose_last_connection_is_in_time_wait_is_not_in_use(busy_port):
    from spikeloop.tools.run import port_in_use

    assert "in use" in port_in_use(busy_port)
    with socket.socket() as srv:
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the plant's (Zenoh's) listener
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        port = srv.getsockname()[1]
        client = socket.create_connection(("127.0.0.1", port))
        conn, _ = srv.accept()
    conn.close()  # the plant's side closes first: its end of the connection, on `port`, goes to TIME-WAIT
    client.recv(1)
    client.close()
    assert port_in_use(port) is None


@pytest.mark.parametrize("port", ["0", "99999", "-5", "x"])
def test_run_refuses_a_port_out_of_range(capsys, port):
    assert "--port" in parse_error(capsys, "run", "paper-n15", "--port", port)


@pytest.mark.parametrize("args", [["--controller", "bogus"], ["--set", "controller.name=bogus"]])
def test_run_with_an_unknown_controller_starts_no_node(args, tmp_path):
    rc, out, err = launch(["paper-n15", *args, "--out", str(tmp_path / "r.mcap")], CLI_S, tmp_path)
    refused(rc, out + err, "unknown controller 'bogus'")
    assert "plant      |" not in out + err and not (tmp_path / "r.mcap").exists()


def test_an_early_failure_of_run_prints_no_traceback_from_a_child(tmp_path):
    """The plant gives up at once; controller and recorder are stopped while they may still be importing."""
    rc, out, err = launch(["paper-n15", "--wait-timeout", "0.05", "--out", str(tmp_path / "r.mcap")], CLI_S, tmp_path)
    refused(rc, out + err, "within 0.05 s")


def test_evaluate_refuses_negative_init_steps():
    rc, out = cli("evaluate", "paper-n15", "--set", "init.steps=-3", "--seeds", "0:1")
    refused(rc, out, "init.steps")
    assert len(out.strip().splitlines()) == 1, out


def test_controller_applies_its_own_overrides_and_refuses_the_plants(spawn, port, prefix):
    """--set controller.name=random is the controller's to apply; --set synapse.model=hard is not (the plant runs soft)."""
    plant = spawn.node("plant", "--listen", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--no-recorder",
                       "--wait-timeout", "120")
    plant.wait_for_text("waiting for controller", CLI_S)
    here = ["--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--wait-timeout", "60"]
    bad = spawn.node("controller", *here, "--set", "synapse.model=hard", label="bad-controller")
    assert bad.wait(CLI_S) == 1, bad.err
    assert "--set synapse.model=hard" in bad.err and "the plant runs synapse.model = 'soft'" in bad.err, bad.err
    wider = spawn.node("controller", *here, "--set", "controller.u_max=80", label="wide-controller")
    assert wider.wait(CLI_S) == 1, wider.err
    assert "controller.u_max = 40.0, and only the plant enforces it" in wider.err, wider.err
    ctl = spawn.node("controller", *here, "--set", "controller.name=random")
    assert plant.wait(CLI_S) == 0, plant.err
    assert ctl.wait(CLI_S) == 0, ctl.err
    assert "with random" in ctl.err, ctl.err
    line = [ln for ln in plant.out.splitlines() if ln.startswith(SUMMARY_TAG)][-1]
    summary = json.loads(line[len(SUMMARY_TAG) + 1:])
    ep = episode.run(config.load("paper-n15"), 0, "random")
    assert summary["fires"] == ep.fires.as_dict() and summary["objective"] == ep.fires.objective


@pytest.mark.parametrize("argv", [["--listen", "foo"], ["--connect", "tcp/127.0.0.1:notaport"], ["--zenoh-config", "/nowhere.json5"]])
def test_router_checks_its_options(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        spikeloop_cli.main(["router", *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1].startswith("spikeloop router: error: argument " + argv[0]), err


def test_router_on_a_port_in_use(capsys, busy_port):
    assert spikeloop_cli.main(["router", "--listen", f"tcp/127.0.0.1:{busy_port}"]) == 1
    err = capsys.readouterr().err
    assert err.strip() == f"[router] error: cannot start the router on tcp/127.0.0.1:{busy_port}: address already in use", err


def test_a_controller_whose_policy_resolves_the_executor_otherwise_is_refused(spawn, port, prefix):
    """clock.executor auto: the real-time plant of the default policy applies plans; a random controller would
    answer Currents it never reads, so it is refused in one line instead of starving the plant's watchdog."""
    plant = spawn.node("plant", "--listen", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--no-recorder",
                       "--wait-timeout", "120", "--clock", "realtime", "--t-end", "200")
    plant.wait_for_text("waiting for controller", CLI_S)
    here = ["--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--wait-timeout", "60"]
    bad = spawn.node("controller", *here, "--controller", "random", label="random-controller")
    assert bad.wait(CLI_S) == 1, bad.err
    last = [ln for ln in bad.err.splitlines() if "error:" in ln][-1]
    assert "applies published plans itself" in last and "--set controller.name=random" in last, bad.err
    assert "Traceback" not in bad.err
    plant.interrupt()


@pytest.mark.parametrize("node, argv, option", [
    *[(n, ["--wait-timeout", v], "--wait-timeout") for n in ("plant", "controller", "recorder") for v in ("-1", "0", "nan")],
    ("run", ["paper-n15", "--wait-timeout", "-1"], "--wait-timeout"),
    ("run", ["paper-n15", "--wait-timeout", "inf"], "--wait-timeout"),
    ("replay", ["x.mcap", "--end", "nan"], "--end"),
    ("replay", ["x.mcap", "--start", "-5"], "--start"),
    ("replay", ["x.mcap", "--linger", "-1"], "--linger"),
    ("replay", ["x.mcap", "--rate", "nan"], "--rate"),
    ("replay", ["x.mcap", "--step-timeout", "0"], "--step-timeout"),
    ("replay", ["x.mcap", "--wait-timeout", "abc"], "--wait-timeout"),
])
def test_times_and_rates_that_are_not_finite_or_in_range_are_refused_before_anything_starts(capsys, node, argv, option):
    err = parse_error(capsys, node, *argv)
    assert f"argument {option}: expected a number" in err, err


@pytest.mark.parametrize("node, argv, named", [
    ("controller", ["--controller", "nosuch"], "--controller nosuch: unknown"),
    ("controller", ["--set", "clock.mode=realtim"], "clock.mode must be one of"),
    ("controller", ["--set", "controller.nope=1"], "unknown field 'nope' in [controller]"),
    ("controller", ["--config", "no-such-preset"], "unknown preset 'no-such-preset'"),
    ("controller", ["--device", "tpu"], "--device tpu"),
    ("recorder", ["--config", "no-such-preset"], "unknown preset 'no-such-preset'"),
    ("recorder", ["--set", "nosection.x=1"], "unknown config section 'nosection'"),
    ("plant", ["--config", "no-such-preset"], "unknown preset 'no-such-preset'"),
    ("plant", ["--set", "clock.mode=realtim"], "clock.mode must be one of"),
])
def test_nodes_name_a_bad_config_or_policy_before_they_wait_for_a_plant(capsys, node, argv, named, tmp_path):
    """Exit 2 at once: a node that waited for a plant first would fail after --wait-timeout with exit 1."""
    rc = spikeloop_cli.main([node, *argv, "--wait-timeout", "60", "--prefix", "never/started", *out_arg(node)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and named in err and len(err.splitlines()) == 1, err


def test_a_directory_given_as_a_file_is_named_a_directory(capsys, tmp_path):
    err = parse_error(capsys, "router", "--zenoh-config", str(tmp_path))
    assert "is a directory, not a file" in err
    assert "expected an integer >= 0" in parse_error(capsys, "plant", "--progress", "-3")
