"""A user's file is never lost: every command given an existing output refuses it
unless told --overwrite, writes beside the final name and renames only a
complete file into place, and leaves nothing behind when it fails.

Bad output paths (a directory, a missing or unwritable folder) get a one-line
error and a non-zero exit, never a traceback.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from spikeloop.tools import cli
from spikeloop.tools import report as report_cmd

from .conftest import REPO, launch
from .test_recordings import write_recording

pytestmark = pytest.mark.slow  # starts processes or Zenoh sessions

PRECIOUS = b"a user's file, not to be lost\n"


def spikeloop(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "spikeloop", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def precious(path: Path) -> Path:
    path.write_bytes(PRECIOUS)
    return path


def one_line_error(text: str, *needles: str) -> None:
    assert "Traceback" not in text, text
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert lines and all(n in lines[-1] for n in needles), text


def leftovers(folder: Path) -> list[str]:
    """Temporary files an output may have left in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".part"))


@pytest.fixture
def unwritable(tmp_path):
    """A folder no new file can be created in, for whoever runs the tests."""
    d = tmp_path / "read-only"
    d.mkdir()
    d.chmod(0o500)
    try:
        try:
            (d / "probe").touch()
        except PermissionError:
            yield d
            return
        (d / "probe").unlink()
        # root ignores file modes; sysfs refuses new files even to root
        sysfs = Path("/sys/kernel")
        try:
            (sysfs / "spikeloop-probe").touch()
        except OSError:
            yield sysfs
            return
        pytest.skip("no folder here refuses new files to this user")
    finally:
        d.chmod(0o700)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("src") / "run.mcap"
    write_recording(path, chunk_size=2048)
    return path


# --- recorder -------------------------------------------------------------------


def test_recorder_refuses_an_existing_output_even_when_no_plant_answers(tmp_path, prefix):
    out = precious(tmp_path / "e.mcap")
    p = spikeloop("recorder", "--out", str(out), "--prefix", prefix, "--wait-timeout", "1", timeout=60)
    assert p.returncode != 0
    one_line_error(p.stderr, str(out), "exists", "--overwrite")
    assert out.read_bytes() == PRECIOUS
    assert leftovers(tmp_path) == []


def test_recorder_that_records_no_step_leaves_no_file(tmp_path, prefix):
    out = tmp_path / "sub" / "n.mcap"
    p = spikeloop("recorder", "--out", str(out), "--prefix", prefix, "--wait-timeout", "1", timeout=60)
    assert p.returncode == 1, p.stderr
    assert "no plant answered" in p.stderr
    assert not out.exists() and leftovers(out.parent) == []


def test_recorder_refuses_a_killed_recorders_unfinished_file(tmp_path, prefix):
    out = tmp_path / "k.mcap"
    part = precious(tmp_path / "k.mcap.part")
    p = spikeloop("recorder", "--out", str(out), "--prefix", prefix, "--wait-timeout", "1", timeout=60)
    assert p.returncode != 0
    one_line_error(p.stderr, str(part), "spikeloop recover")
    assert part.read_bytes() == PRECIOUS and not out.exists()


# --- run ------------------------------------------------------------------------


def test_run_refuses_an_existing_output_before_starting_any_node(tmp_path):
    out = precious(tmp_path / "e.mcap")
    rc, stdout, stderr = launch(["paper-n15", "--controller", "constant", "--out", str(out)], 60, tmp_path)
    assert rc == 2
    one_line_error(stderr, str(out), "exists", "--overwrite")
    assert "plant " not in stdout + stderr, "a node was started"
    assert out.read_bytes() == PRECIOUS
    assert leftovers(tmp_path) == []


def test_failed_run_with_overwrite_keeps_the_existing_file(tmp_path):
    # --overwrite allows replacing the file by a recording, and a run that
    # fails before its first step has none (the controller refuses the device
    # when it starts, after the plant and the recorder have)
    out = precious(tmp_path / "e.mcap")
    rc, stdout, stderr = launch(["paper-n15", "--device", "no-such-device", "--out", str(out), "--overwrite"],
                                90, tmp_path)
    assert rc == 1 and "first to fail: controller" in stderr, stderr[-3000:]
    assert out.read_bytes() == PRECIOUS
    assert leftovers(tmp_path) == []
    assert f"recording: none (no step was recorded); {out} is unchanged" in stdout


def test_successful_run_replaces_a_file_only_with_overwrite(tmp_path):
    out = precious(tmp_path / "e.mcap")
    rc, stdout, stderr = launch(["paper-n15", "--controller", "constant", "--out", str(out), "--overwrite"],
                                120, tmp_path)
    assert rc == 0, stderr[-3000:]
    assert f"recording: {out}" in stdout
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 0
    assert leftovers(tmp_path) == []


# --- recover --------------------------------------------------------------------


def broken_copy(recording: Path, path: Path) -> Path:
    whole = recording.read_bytes()
    path.write_bytes(whole[: len(whole) * 2 // 3])
    return path


def test_recover_refuses_an_existing_output(recording, tmp_path, capsys):
    broken = broken_copy(recording, tmp_path / "b.mcap")
    out = precious(tmp_path / "e.mcap")
    assert cli.main(["recover", str(broken), str(out)]) == 2
    one_line_error(capsys.readouterr().err, str(out), "exists", "--overwrite")
    assert out.read_bytes() == PRECIOUS
    # a 100-byte input recovers to nothing: still no reason to lose the file
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(recording.read_bytes()[:100])
    assert cli.main(["recover", str(tiny), str(out)]) == 2
    assert out.read_bytes() == PRECIOUS
    assert leftovers(tmp_path) == []


def test_recover_with_overwrite_replaces_the_output(recording, tmp_path, capsys):
    broken = broken_copy(recording, tmp_path / "b.mcap")
    out = precious(tmp_path / "e.mcap")
    assert cli.main(["recover", str(broken), str(out), "--overwrite"]) == 0
    with open(out, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count > 0
    assert leftovers(tmp_path) == []


def test_recover_reads_the_unfinished_file_a_killed_recorder_left(recording, tmp_path, capsys):
    name = tmp_path / "k.mcap"
    broken_copy(recording, tmp_path / "k.mcap.part")
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(name), str(fixed)]) == 0
    assert "k.mcap.part" in capsys.readouterr().out
    with open(fixed, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count > 0
    # the natural next step: recover it under the name the recorder would have given it
    assert cli.main(["recover", str(name), str(name)]) == 0
    assert name.read_bytes() == fixed.read_bytes()


def test_recover_into_a_missing_folder_creates_it(recording, tmp_path, capsys):
    out = tmp_path / "new" / "folder" / "f.mcap"
    assert cli.main(["recover", str(recording), str(out)]) == 0
    with open(out, "rb") as f:
        assert make_reader(f).get_summary() is not None


def test_recover_onto_a_directory_is_a_one_line_error_and_leaves_nothing(recording, tmp_path, capsys):
    target = tmp_path / "dir.mcap"
    target.mkdir()
    p = spikeloop("recover", str(recording), str(target), timeout=60)
    assert p.returncode == 2
    one_line_error(p.stderr, str(target), "is a directory")
    assert leftovers(tmp_path) == [] and list(target.iterdir()) == []


def test_recover_into_an_unwritable_folder_is_a_one_line_error(recording, unwritable, tmp_path):
    for out in (unwritable / "f.mcap", unwritable / "sub" / "f.mcap"):
        p = spikeloop("recover", str(recording), str(out), timeout=60)
        assert p.returncode != 0
        one_line_error(p.stderr, str(unwritable))
        assert not out.exists()


def test_recover_under_a_file_as_folder_is_a_one_line_error(recording, tmp_path):
    out = precious(tmp_path / "plain") / "f.mcap"
    p = spikeloop("recover", str(recording), str(out), timeout=60)
    assert p.returncode == 2
    one_line_error(p.stderr, str(tmp_path / "plain"), "not a folder")
    assert (tmp_path / "plain").read_bytes() == PRECIOUS


def test_recover_keeps_each_attachments_own_times(tmp_path, capsys):
    src = tmp_path / "att.mcap"
    with open(src, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        w.add_attachment(create_time=111, log_time=222_000, name="a.txt", media_type="text/plain", data=b"a")
        w.add_attachment(create_time=333_000, log_time=44, name="b.txt", media_type="text/plain", data=b"b")
    # no finish(): a truncated file, as a killed recorder leaves it
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(src), str(fixed)]) == 0
    with open(fixed, "rb") as f:
        got = {a.name: (a.create_time, a.log_time, bytes(a.data)) for a in make_reader(f).iter_attachments()}
    assert got == {"a.txt": (111, 222_000, b"a"), "b.txt": (333_000, 44, b"b")}


# --- report --plots ---------------------------------------------------------------


def test_report_plots_refuse_to_replace_existing_figures(recording, tmp_path, capsys):
    plots = tmp_path / "plots"
    plots.mkdir()
    kept = precious(plots / "raster.png")
    assert cli.main(["report", str(recording), "--plots", str(plots)]) == 2
    one_line_error(capsys.readouterr().err, str(kept), "exists", "--overwrite")
    assert kept.read_bytes() == PRECIOUS
    assert sorted(p.name for p in plots.iterdir()) == ["raster.png"], "nothing written beside a refused figure"
    assert cli.main(["report", str(recording), "--plots", str(plots), "--overwrite", "--json"]) == 0
    written = json.loads(capsys.readouterr().out)["plots"]
    assert sorted(Path(p).name for p in written) == sorted(report_cmd.PLOTS)
    assert kept.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in plots.iterdir()) == sorted(report_cmd.PLOTS), "no temporary file left"


def test_report_plots_into_an_unwritable_folder_is_a_one_line_error(recording, unwritable):
    for plots in (unwritable, unwritable / "plots"):
        p = spikeloop("report", str(recording), "--plots", str(plots), timeout=120)
        assert p.returncode == 2
        one_line_error(p.stderr, str(unwritable))
        assert not (plots / "network.png").exists()


def test_report_plots_into_a_file_is_a_one_line_error(recording, tmp_path):
    plots = precious(tmp_path / "plots")
    p = spikeloop("report", str(recording), "--plots", str(plots), timeout=120)
    assert p.returncode == 2
    one_line_error(p.stderr, str(plots), "not a folder")
    assert plots.read_bytes() == PRECIOUS


# --- a full disk ----------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """A file system of 300 kB of its own (a tmpfs): a disk that fills up."""
    d = tmp_path / "small"
    d.mkdir()
    try:
        p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(d)], capture_output=True, text=True)
    except FileNotFoundError:
        pytest.skip("no mount command here")
    if p.returncode:
        pytest.skip(f"mounting a tmpfs is not permitted here: {p.stderr.strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], check=True)


def fill(folder: Path) -> None:
    fd = os.open(folder / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        while os.write(fd, bytes(65536)):
            pass
    except OSError:
        pass
    finally:
        os.close(fd)


def test_a_recorder_on_a_full_disk_ends_in_one_line_and_leaves_what_it_wrote_to_recover(small_disk, tmp_path, capsys):
    out = small_disk / "x.mcap"
    # far longer than 300 kB of recording; the plant stops when the recorder goes
    rc, stdout, stderr = launch(["paper-n15", "--controller", "random", "--t-end", "100000", "--out", str(out),
                                 "--set", "faults.on_recorder_lost=stop"], 120, tmp_path)
    assert rc == 1 and "Traceback" not in stdout + stderr, stderr[-3000:]
    said = [ln for ln in stderr.splitlines() if ln.startswith("recorder   | error:")]
    assert len(said) == 1 and "No space left on device" in said[0] and "spikeloop recover" in said[0], stderr[-3000:]
    assert "first to fail: recorder" in stderr
    assert cli.main(["recover", str(out), str(tmp_path / "fixed.mcap")]) == 0
    assert "plant/potentials" in capsys.readouterr().out


def test_identify_and_report_on_a_full_disk_say_so_in_one_line_and_leave_nothing(recording, small_disk, capsys):
    fill(small_disk)
    assert cli.main(["identify", str(recording), "--out", str(small_disk / "m.json")]) == 2
    one_line_error(capsys.readouterr().err, str(small_disk / "m.json"), "No space left on device")
    assert cli.main(["report", str(recording), "--plots", str(small_disk / "plots")]) == 2
    one_line_error(capsys.readouterr().err, "No space left on device")
    assert sorted(p.name for p in small_disk.rglob("*")) == ["filler", "plots"]


# --- replay of an MCAP file spikeloop did not write ---------------------------------


def foreign_recording(path: Path) -> Path:
    """A ROS 2 style recording: topics with a leading '/', which are not Zenoh keys, and one that is."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="elsewhere")
        sid = w.register_schema(name="std_msgs/msg/String", encoding="ros2msg", data=b"string data")
        for topic in ("/foo", "bar"):
            cid = w.register_channel(topic=topic, message_encoding="cdr", schema_id=sid)
            for i in range(3):
                w.add_message(channel_id=cid, log_time=1_000 + i, publish_time=1_000 + i,
                              data=b"\x00\x01\x00\x00\x02\x00\x00\x00a\x00")
        w.finish()
    return path


def test_replay_of_a_foreign_recording_names_the_topic_zenoh_refuses(tmp_path):
    path = foreign_recording(tmp_path / "ros.mcap")
    p = spikeloop("replay", str(path), "--no-wait", "--linger", "0", timeout=60)
    assert p.returncode == 2
    one_line_error(p.stderr, "'/foo'", "not a Zenoh key", "--topics")
    ok = spikeloop("replay", str(path), "--no-wait", "--linger", "0", "--topics", "bar", timeout=60)
    assert ok.returncode == 0, ok.stderr
    assert "replayed 3 samples on 1 keys" in ok.stderr


# --- the shared helper --------------------------------------------------------------


def test_a_file_that_appears_while_an_output_is_written_is_not_replaced(tmp_path):
    from spikeloop.tools.outputs import Output, OutputError

    target = tmp_path / "o.mcap"
    out = Output(target)
    with pytest.raises(OutputError, match="appeared while it was being written"):
        with out as f:
            f.write(b"new data")
            precious(target)  # another program, between the check and the rename
    assert target.read_bytes() == PRECIOUS
    assert out.tmp is not None and out.tmp.read_bytes() == b"new data", "the new data is kept, and named"


def test_an_output_that_fails_while_written_leaves_nothing(tmp_path):
    from spikeloop.tools.outputs import Output

    target = tmp_path / "o.mcap"
    with pytest.raises(RuntimeError):
        with Output(target) as f:
            f.write(b"half")
            raise RuntimeError("the writer failed")
    assert list(tmp_path.iterdir()) == []


def test_a_second_recorder_with_overwrite_refuses_the_file_a_running_one_writes(tmp_path):
    from spikeloop.tools.outputs import Output, OutputError, check

    target = tmp_path / "c.mcap"
    first = Output(target, fixed_part=True)
    first.open().write(b"the first recording")
    for second in (lambda: check(target, True, part=True), lambda: Output(target, True, fixed_part=True).open()):
        with pytest.raises(OutputError, match="being written by another recorder"):
            second()
    assert first.commit() == target and target.read_bytes() == b"the first recording"
    # a killed recorder's part holds no lock: --overwrite takes it over
    precious(tmp_path / "k.mcap.part")
    with Output(tmp_path / "k.mcap", True, fixed_part=True) as f:
        f.write(b"new")
    assert (tmp_path / "k.mcap").read_bytes() == b"new" and leftovers(tmp_path) == []


def test_info_on_a_killed_recorders_name_points_at_its_unfinished_file(recording, tmp_path):
    name = tmp_path / "k.mcap"
    broken_copy(recording, tmp_path / "k.mcap.part")
    p = spikeloop("info", str(name), timeout=60)
    assert p.returncode == 2
    one_line_error(p.stderr, f"{name}.part", "spikeloop recover")


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs /proc")
def test_a_folder_that_takes_no_file_is_refused_before_any_node_starts(tmp_path):
    """access() says yes to root on /proc; the check tries to create a file there instead."""
    from spikeloop.tools import outputs

    with pytest.raises(outputs.OutputError, match="cannot write into /proc"):
        outputs.check(Path("/proc/x.mcap"))
    outputs.check(tmp_path / "fine.mcap")
    assert list(tmp_path.iterdir()) == []  # the probe is gone
