"""`train --engine flower`'s launcher: every party's directory laid out from the simulation's
split, and the settings the Flower engine refuses, with nothing written."""

from __future__ import annotations

import json
import stat

import numpy as np
import pytest

from audit.schema import CONFIG_FILE, DATA_FILE
from fedskill.config import config_from_dict
from fedskill.deploy.launch import SITE_DATA_DIR, prepare_flower_run
from fedskill.deploy.roster import read_roster
from fedskill.deploy.site_data import read_site_data
from fedskill.deploy.site_identity import IDENTITY_FILE, load_site
from fedskill.federation_builder import client_trajectories, load_source
from fedskill.run_dir import RunDirError

TINY = {"data": {"n_trajectories": 120}, "federation": {"clients": 3, "rounds": 1}}


def test_every_party_gets_its_directory_and_each_site_exactly_its_split(tmp_path):
    config = config_from_dict(TINY)
    run = prepare_flower_run(config, tmp_path / "out")
    assert {p.name for p in run.server_dir.iterdir()} == {CONFIG_FILE, DATA_FILE, "roster.json"}
    roster = read_roster(run.roster)
    expected = client_trajectories(load_source(config), config)
    for i, site_dir in enumerate(run.site_dirs):
        site = load_site(site_dir)
        assert roster.entries[i] == site.entry  # entry i is client i
        assert stat.S_IMODE((site_dir / IDENTITY_FILE).stat().st_mode) == 0o600
        parts, metadata = read_site_data(site_dir / SITE_DATA_DIR)
        assert metadata == load_source(config).metadata
        for read, written in zip(parts, expected[i]):
            assert [t.id for t in read] == [t.id for t in written]
            for a, b in zip(read, written):
                assert a.states.tobytes() == b.states.tobytes() and np.array_equal(a.actions, b.actions)
                assert (a.style, a.outcome, a.site) == (b.style, b.outcome, b.site)


def test_a_used_out_directory_is_refused_and_left_alone(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    with pytest.raises(RunDirError, match="not an empty directory"):
        prepare_flower_run(config_from_dict(TINY), tmp_path / "out")
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["notes.txt"]


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--no-secagg"], "--no-secagg is for --engine simulation"),
        (["--dropout-rate", "0.1"], "--dropout-rate is for --engine simulation"),
    ],
)
def test_the_flower_engine_refuses_what_it_cannot_run_in_one_line_writing_nothing(run_cli, tmp_path, flags, message):
    result = run_cli("train", "--engine", "flower", *flags, "--out", tmp_path / "out", cwd=tmp_path)
    assert result.returncode == 2
    assert result.stderr.startswith("error: ") and message in result.stderr and result.stderr.count("\n") == 1
    assert not (tmp_path / "out").exists()


def test_the_launchers_layout_is_json_and_npz_only(tmp_path):
    """No pickle anywhere a site reads its data from: every data file loads with allow_pickle=False."""
    run = prepare_flower_run(config_from_dict(TINY), tmp_path / "out")
    data_dir = run.site_dirs[0] / SITE_DATA_DIR
    for path in data_dir.iterdir():
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as arrays:
                assert all(arrays[name].dtype != object for name in arrays.files)
        else:
            json.loads(path.read_text())


def test_the_flower_engine_resumes_only_a_flower_run_and_only_with_its_own_config(run_cli, tmp_path):
    (tmp_path / "somewhere").mkdir()
    result = run_cli("train", "--engine", "flower", "--resume", tmp_path / "somewhere")
    assert (result.returncode, result.stderr.count("\n")) == (2, 1)
    assert "is not a run directory of --engine flower" in result.stderr
    result = run_cli("train", "--engine", "flower", "--resume", tmp_path / "somewhere", "--rounds", "3")
    assert (result.returncode, result.stderr) == (
        2,
        "error: --resume takes the run's own config; drop the other options\n",
    )
    assert list((tmp_path / "somewhere").iterdir()) == []
