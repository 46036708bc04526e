"""`site init`: a site directory with its own identity key, made once, refused otherwise."""

from __future__ import annotations

import hashlib
import json
import os
import stat
from pathlib import Path

import pytest

from fedskill.deploy.site_identity import IDENTITY_FILE, PUBLIC_FILE, SITE_FILE, SiteError, init_site, load_site
from privacy.secagg import crypto


def _snapshot(root: Path) -> dict[str, tuple[int, bytes]]:
    """Every path under ``root``: its mode and, for a file, its bytes."""
    return {
        str(path.relative_to(root)): (path.stat().st_mode, path.read_bytes() if path.is_file() else b"")
        for path in sorted(root.rglob("*"))
    }


@pytest.fixture
def data_file(tmp_path: Path) -> Path:
    path = tmp_path / "trajectories.csv"
    path.write_text("trajectory,step\n")
    return path


def test_init_writes_a_private_key_file_and_prints_its_fingerprint(run_cli, tmp_path, data_file):
    previous = os.umask(0o000)  # the most permissive umask: the modes must not depend on it
    try:
        result = run_cli("site", "init", "--data", data_file, "--out", tmp_path / "sites" / "hospital-a")
    finally:
        os.umask(previous)
    assert result.returncode == 0, result.stderr
    site_dir = tmp_path / "sites" / "hospital-a"
    assert sorted(p.name for p in site_dir.iterdir()) == sorted([IDENTITY_FILE, SITE_FILE, PUBLIC_FILE])
    assert stat.S_IMODE((site_dir / IDENTITY_FILE).stat().st_mode) == 0o600
    assert stat.S_IMODE(site_dir.stat().st_mode) == 0o700

    key = crypto.identity_from_pem((site_dir / IDENTITY_FILE).read_bytes())
    public = crypto.public_bytes(key)
    printed = dict(line.split(": ", 1) for line in result.stdout.splitlines() if ": " in line)
    assert printed["public key"].strip() == public.hex()
    assert printed["fingerprint"].replace(":", "") == hashlib.sha256(public).hexdigest()
    assert key.private_bytes_raw().hex() not in result.stdout + result.stderr
    assert "site check" in result.stdout  # the next command

    record = json.loads((site_dir / SITE_FILE).read_text())
    assert record["name"] == "hospital-a" and record["data"] == str(data_file)
    assert record["public_key"] == public.hex() and record["fingerprint"] == printed["fingerprint"].strip()
    assert set(record) == {"name", "data", "public_key", "fingerprint", "created", "software_version"}
    assert json.loads((site_dir / PUBLIC_FILE).read_text()) == {
        "name": "hospital-a",
        "public_key": public.hex(),
        "fingerprint": record["fingerprint"],
    }
    assert load_site(site_dir).entry.public_key == public


def test_two_sites_get_different_keys(tmp_path, data_file):
    first, second = (init_site(tmp_path / name, data_file) for name in ("a", "b"))
    assert first.entry.public_key != second.entry.public_key


def test_init_refuses_an_existing_site_directory_and_leaves_it_byte_identical(run_cli, tmp_path, data_file):
    site_dir = tmp_path / "hospital-a"
    assert run_cli("site", "init", "--data", data_file, "--out", site_dir).returncode == 0
    before = _snapshot(tmp_path)
    again = run_cli("site", "init", "--data", data_file, "--out", site_dir, "--name", "other")
    assert again.returncode == 2
    assert again.stderr.count("\n") == 1 and "exists and is not empty" in again.stderr and again.stdout == ""
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize(
    ("data", "name", "message"),
    [
        ("missing.csv", "a", "--data missing.csv: no such file or directory"),
        ("trajectories.csv", "has space", "site name 'has space' is not"),
        ("trajectories.csv", "../escape", "site name '../escape' is not"),
    ],
)
def test_init_refuses_bad_input_writing_nothing(run_cli, tmp_path, data_file, data, name, message):
    result = run_cli("site", "init", "--data", data, "--out", "site", "--name", name, cwd=tmp_path)
    assert result.returncode == 2 and result.stderr.startswith(f"error: {message}") and result.stderr.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [data_file.name]


def test_init_refuses_a_file_as_site_directory(tmp_path, data_file):
    with pytest.raises(SiteError, match="exists and is not a directory"):
        init_site(data_file, data_file)


def test_an_empty_existing_directory_is_accepted(tmp_path, data_file):
    (tmp_path / "empty").mkdir()
    assert init_site(tmp_path / "empty", data_file).record.name == "empty"


def test_load_refuses_a_key_others_may_read_and_files_that_disagree(tmp_path, data_file):
    site = init_site(tmp_path / "a", data_file)
    (site.path / IDENTITY_FILE).chmod(0o644)
    with pytest.raises(SiteError, match="may be read by others"):
        load_site(site.path)
    (site.path / IDENTITY_FILE).chmod(0o600)
    other = init_site(tmp_path / "b", data_file)
    (site.path / PUBLIC_FILE).write_bytes((other.path / PUBLIC_FILE).read_bytes())
    with pytest.raises(SiteError, match="is not the site's"):
        load_site(site.path)
    with pytest.raises(SiteError, match="not a site directory"):
        load_site(tmp_path)
