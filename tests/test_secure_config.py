"""`spikeloop secure-config`: never replaces credentials unasked, writes every file 0600, checks options first."""

from __future__ import annotations

import hashlib
import os
import stat

import pytest

from spikeloop.tools import cli
from spikeloop.tools import secure_config


def snapshot(folder):
    return {p.name: (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


def mode(path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def run(capsys, *argv: str) -> tuple[int, str]:
    rc = cli.main(["secure-config", *argv])
    cap = capsys.readouterr()
    return rc, cap.out + cap.err


def test_rerunning_into_a_folder_with_credentials_is_refused_and_keeps_them(capsys, tmp_path):
    out = tmp_path / "sec"
    assert run(capsys, str(out), "--prefix", "demo")[0] == 0
    before = snapshot(out)
    assert sorted(before) == sorted(secure_config.file_names())
    rc, text = run(capsys, str(out), "--prefix", "demo")
    assert rc == 2 and "--force" in text and "already holds credentials" in text, text
    assert len(text.strip().splitlines()) == 1, text
    assert snapshot(out) == before
    rc, text = run(capsys, str(out), "--prefix", "demo", "--force")
    assert rc == 0, text
    after = snapshot(out)
    assert all(after[n][0] != before[n][0] for n in ("ca.pem", "plant.key", "users.txt"))


@pytest.mark.parametrize("name", ["plant.json5", "ca.pem", "users.txt"])
def test_one_existing_file_is_enough_to_refuse(capsys, tmp_path, name):
    out = tmp_path / "sec"
    out.mkdir()
    (out / name).write_text("mine\n")
    rc, text = run(capsys, str(out))
    assert rc != 0 and name in text, text
    assert [p.name for p in out.iterdir()] == [name] and (out / name).read_text() == "mine\n"


def test_every_file_is_0600_even_where_one_was_world_readable(capsys, tmp_path):
    out = tmp_path / "sec"
    out.mkdir()
    (out / "plant.json5").write_text("{}")
    os.chmod(out / "plant.json5", 0o644)
    old = os.umask(0)
    try:
        assert run(capsys, str(out), "--force")[0] == 0
    finally:
        os.umask(old)
    modes = {p.name: oct(mode(p)) for p in out.iterdir()}
    assert modes == {n: "0o600" for n in secure_config.file_names()}, modes
    assert "password" in (out / "plant.json5").read_text()
    assert mode(out) == 0o700


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--port", "99999"], "--port"),
        (["--port", "0"], "--port"),
        (["--port", "-1"], "--port"),
        (["--days", "-1"], "--days"),
        (["--days", "0"], "--days"),
        (["--days", "99999999"], "--days"),
        (["--prefix", "a/*"], "prefix"),
        (["--host", "lab host"], "--host"),
        (["--host", "HOST_A"], "--host"),  # the README's placeholder, left in
    ],
)
def test_bad_options_are_refused_before_anything_is_created(capsys, tmp_path, argv, fragment):
    out = tmp_path / "sec"
    rc, text = run(capsys, str(out), *argv)
    assert rc == 2 and fragment in text and "Traceback" not in text, text
    assert len(text.strip().splitlines()) == 1, text
    assert not out.exists()


def test_a_file_in_place_of_the_folder_is_refused(capsys, tmp_path):
    out = tmp_path / "sec"
    out.write_text("not a folder")
    rc, text = run(capsys, str(out))
    assert rc != 0 and "not a folder" in text, text
    assert out.read_text() == "not a folder"


def test_a_host_of_the_lab_is_in_every_certificate_and_the_plant_listens_beyond_loopback(tmp_path):
    from cryptography import x509

    paths = secure_config.generate(tmp_path / "sec", "demo", 7447, host="10.213.0.1")
    for node in secure_config.NODES:
        cert = x509.load_pem_x509_certificate((tmp_path / "sec" / f"{node}.pem").read_bytes())
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert {str(a) for a in sans.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.213.0.1"}
    text = {node: path.read_text() for node, path in paths.items()}
    assert '"tls/0.0.0.0:7447"' in text["plant"]
    assert all('"tls/10.213.0.1:7447"' in text[n] for n in ("controller", "recorder"))
