"""Config validation and the CLI's handling of user mistakes: one line, exit code 2."""

import dataclasses
from pathlib import Path
from typing import get_args

import pytest

from fedskill.cli import main
from fedskill.config import (
    SOURCE_KEYS,
    Config,
    ConfigError,
    DataConfig,
    SepsisDataConfig,
    SourceName,
    config_from_dict,
    config_to_dict,
    load_config,
)
from fedskill.data import sepsis_mdp
from fedskill.data.source import SOURCES
from fedskill.model import ACTIVATIONS

needs_mdp = pytest.mark.needs_mdp  # skipped without the MDP (conftest.py)

ROOT = Path(__file__).resolve().parents[2]


def test_shipped_default_config_equals_builtin_defaults():
    assert load_config(ROOT / "configs" / "gridworld.yaml") == Config()


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "c.yaml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "text, message",
    [
        ("federation:\n  clients: 0\n", "'federation.clients' must be at least 1, got 0"),
        ("federation:\n  rounds: -1\n", "'federation.rounds' must be at least 1, got -1"),
        ("data:\n  segment_length: 0\n", "'data.segment_length' must be at least 1, got 0"),
        ("model:\n  prototypes: 5\n", "model.prototypes (5) is below federation.clusters (20)"),
        ("federation:\n  rounds: three\n", "'federation.rounds' must be int, got 'three'"),
        ("federation:\n  rounds: true\n", "'federation.rounds' must be int, got True"),
        ("federation:\n  clusterz: 3\n", "unknown key 'federation.clusterz'"),
        ("modle:\n  dim: 3\n", "unknown key 'modle'"),
        ("federation: 3\n", "'federation' must be a mapping"),
        ("federation:\n  algorithm: fedsgd\n", "one of fedavg, fedprox"),
        ("dp:\n  activation: sigmoid\n", "'dp.activation' must be one of relu, tanh, got 'sigmoid'"),
        ("secagg:\n  bits: 48\n", "'secagg.bits' must be one of 32, 64, got 48"),
        ("secagg:\n  bits: 64.0\n", "'secagg.bits' must be one of 32, 64, got 64.0"),
        ("dp:\n  delta: 1.5\n", "'dp.delta' must be in (0, 1), got 1.5"),
        ("secagg:\n  degree: 1\n", "'secagg.degree' must be at least 2, got 1"),
        ("data:\n  source: mimic\n", "'data.source' must be one of gridworld, sepsis, files, got 'mimic'"),
        ("data:\n  source: sepsis\n  sepsis: {actions: both}\n", "'data.sepsis.actions' must be one of iv, joint"),
        (
            "data:\n  source: sepsis\n  sepsis: {n_trajectories: 5}\n",
            "'data.sepsis.n_trajectories' must be at least 10",
        ),
        ("data:\n  source: sepsis\n  sepsis: {max_steps: 0}\n", "'data.sepsis.max_steps' must be at least 1, got 0"),
        ("data:\n  source: sepsis\n  sepsis: {stays: 9}\n", "unknown key 'data.sepsis.stays'"),
        ("data:\n  sepsis: 100\n", "'data.sepsis' must be a mapping"),
        (
            "data:\n  sepsis: {n_trajectories: 100}\n",
            "'data.sepsis' is read only with data.source sepsis, and data.source is gridworld; remove it",
        ),
        (
            "data:\n  source: sepsis\n  exploration: 0.2\n",
            "'data.exploration' is read only with data.source gridworld, and data.source is sepsis; remove it",
        ),
        (
            "data:\n  source: sepsis\n  n_trajectories: 500\n",
            "'data.n_trajectories' is read only with data.source gridworld, and data.source is sepsis",
        ),
        ("federation:\n  partition: label\n", "'federation.partition' must be one of iid, dirichlet, got 'label'"),
        (
            "federation:\n  partition: dirichlet\n  dirichlet_alpha: 0\n",
            "'federation.dirichlet_alpha' must be positive, got 0",
        ),
        (
            "federation:\n  dirichlet_alpha: 0.1\n",
            "'federation.dirichlet_alpha' is read only with federation.partition dirichlet, and "
            "federation.partition is iid; remove it or set federation.partition: dirichlet",
        ),
        ("data: [1, 2\n", "malformed YAML at line"),
        ("- 1\n- 2\n", "the top level must be a mapping"),
    ],
)
def test_bad_config_gives_one_clear_line_naming_key_and_file(tmp_path, capsys, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError, match=None) as err:
        load_config(path)
    assert message in str(err.value)
    assert main(["train", "--config", str(path), "--out", str(tmp_path / "run")]) == 2
    err_out = capsys.readouterr().err.strip().splitlines()
    assert len(err_out) == 1 and message in err_out[0] and "Traceback" not in err_out[0]
    if "unknown key" in message:
        assert str(path) in err_out[0]
    assert not (tmp_path / "run").exists()


def test_missing_config_file(tmp_path, capsys):
    assert main(["train", "--config", str(tmp_path / "nope.yaml")]) == 2
    assert "config file not found" in capsys.readouterr().err


@pytest.mark.parametrize("flag, value", [("--clients", "0"), ("--rounds", "-2")])
def test_bad_cli_values(tmp_path, capsys, flag, value):
    assert main(["train", flag, value, "--out", str(tmp_path / "run")]) == 2
    assert "command line" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_resume_of_a_non_run_directory(tmp_path, capsys):
    assert main(["train", "--resume", str(tmp_path)]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_existing_output_directory_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep").write_text("x")
    assert main(["train", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (out / "keep").read_text() == "x"


def test_the_partition_is_iid_unless_dirichlet_is_asked_for(tmp_path):
    assert (Config().federation.partition, Config().federation.dirichlet_alpha) == ("iid", 0.4)
    config = load_config(_write(tmp_path, "federation:\n  partition: dirichlet\n  dirichlet_alpha: 2\n"))
    assert (config.federation.partition, config.federation.dirichlet_alpha) == ("dirichlet", 2.0)


def test_partial_config_keeps_defaults(tmp_path):
    config = load_config(_write(tmp_path, "federation:\n  rounds: 2\n  lr: 1\n"))
    assert config.federation.rounds == 2 and config.federation.lr == 1.0
    assert config_to_dict(config)["model"] == config_to_dict(Config())["model"]


def test_the_config_accepts_exactly_the_models_activations():
    for name in ACTIVATIONS:
        config = config_from_dict({"model": {"activation": name}, "dp": {"activation": name}})
        assert (config.model.activation, config.dp.activation) == (name, name)
    with pytest.raises(ConfigError, match=f"must be one of {', '.join(ACTIVATIONS)}, got 'gelu'"):
        config_from_dict({"model": {"activation": "gelu"}})


# --- data sources -----------------------------------------------------------------------


def test_the_config_names_exactly_the_registered_sources_and_their_settings():
    """data.source's choices are SOURCES' names, and each source's keys give exactly the
    keyword arguments of its class: the settings a source is built from."""
    assert set(get_args(SourceName)) == set(SOURCES) == set(SOURCE_KEYS)
    for name, source in SOURCES.items():
        settings = DataConfig(source=name).source_settings()
        assert settings == {f.name: f.default for f in dataclasses.fields(source)}  # and its defaults


def test_the_selected_sources_settings_are_what_the_config_says():
    gridworld = config_from_dict({"data": {"n_trajectories": 500, "exploration": 0.2}}).data
    assert gridworld.source_settings() == {"n_trajectories": 500, "exploration": 0.2}
    assert gridworld.planned_trajectories == 500
    sepsis = DataConfig(source="sepsis", sepsis=SepsisDataConfig(n_trajectories=300, actions="joint", max_steps=7))
    assert sepsis.source_settings() == {"n_trajectories": 300, "actions": "joint", "max_steps": 7}
    assert sepsis.planned_trajectories == 300


@needs_mdp
def test_the_shipped_sepsis_config_selects_the_sepsis_source():
    config = load_config(ROOT / "configs" / "sepsis.yaml")
    assert config.data.source == "sepsis" and config.data.segment_length == 4
    assert config.data.source_settings() == {"n_trajectories": 11419, "actions": "iv", "max_steps": 20}
    # The grid-world's keys keep their defaults: they are not read.
    assert (config.data.n_trajectories, config.data.exploration) == (DataConfig().n_trajectories, 0.05)


def test_a_source_that_is_not_installed_is_refused_before_anything_is_written(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sepsis_mdp, "PACKAGE", "no_such_package_here")
    path = _write(tmp_path, "data:\n  source: sepsis\n")
    assert main(["train", "--config", str(path), "--out", str(tmp_path / "run")]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line == (
        f"error: {path}: data.source sepsis: the icu-sepsis MDP is not installed: "
        "pip install --no-deps -r requirements/sepsis.txt"
    )
    assert not (tmp_path / "run").exists()
