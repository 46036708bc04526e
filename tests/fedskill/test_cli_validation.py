"""`fedskill-secure train` refuses a bad number the way a careful CLI does: one line on
stderr naming the flag (or the file and key), exit code 2, no traceback, and no run
directory, since the configuration is validated before the run directory is made.

Every case runs through the CLI's ``main`` in this process; a few of them also start the
real executable in a subprocess, as a user would (each such start imports torch and Opacus,
which takes seconds).
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Case:
    args: tuple[str, ...]  # after `train`; {config} is the case's config file
    error: str  # the one line on stderr; {config} as above
    config: str | None = None  # the config file's text, if the case has one


DEFAULT_PLAN = "DP-SGD steps: 1440, delta 3e-05"  # the default config's: 40 x 3 x ceil(2900 / 256)
CASES = {
    # epsilon: a finite positive number, at most 100, and one the accountant can reach
    "epsilon 1e9": Case(
        ("--epsilon", "1e9"),
        "command line: --epsilon must be at most 100, got 1000000000.0: above 100 there is no meaningful "
        "privacy (e^100 = 2.7e+43); train without --epsilon instead",
    ),
    "epsilon inf": Case(("--epsilon", "inf"), "command line: --epsilon must be a finite number, got inf"),
    "epsilon nan": Case(("--epsilon", "nan"), "command line: --epsilon must be a finite number, got nan"),
    "epsilon -1": Case(("--epsilon", "-1"), "command line: --epsilon must be positive, got -1.0"),
    "epsilon 0": Case(("--epsilon", "0"), "command line: --epsilon must be positive, got 0.0"),
    "epsilon 1e-6": Case(
        ("--epsilon", "1e-6"),
        f"command line: --epsilon 1e-06 is below 0.00997, the least the prv accountant can certify for this run "
        f"({DEFAULT_PLAN}) even with noise multiplier 1e+06; ask for at least 0.0101",
    ),
    "epsilon in a file": Case(
        ("--config", "{config}"), "{config}: 'dp.epsilon' must be a finite number, got inf", "dp: {epsilon: .inf}\n"
    ),
    # delta: in (0, 1) and below 1 / the public size
    "delta 1/1000": Case(
        ("--epsilon", "8", "--delta", "0.001"),
        "command line: --delta 0.001 is not below 1/2900, one over each site's public size in privacy units "
        "('dp.public_units'): publishing one of the 2900 units, chosen at random, outright is (0, 1/2900)-DP; "
        "leave it unset for the default 3e-05",
    ),
    "delta 1": Case(("--epsilon", "8", "--delta", "1"), "command line: --delta must be in (0, 1), got 1.0"),
    # the other numeric flags
    "rounds 0": Case(("--rounds", "0"), "command line: --rounds must be at least 1, got 0"),
    "clients 0": Case(("--clients", "0"), "command line: --clients must be at least 1, got 0"),
    "max-grad-norm nan": Case(
        ("--epsilon", "8", "--max-grad-norm", "nan"), "command line: --max-grad-norm must be a finite number, got nan"
    ),
    "max-grad-norm inf": Case(
        ("--epsilon", "8", "--max-grad-norm", "inf"), "command line: --max-grad-norm must be a finite number, got inf"
    ),
    "max-grad-norm -1": Case(
        ("--epsilon", "8", "--max-grad-norm", "-1"), "command line: --max-grad-norm must be positive, got -1.0"
    ),
    "dropout-rate 1": Case(("--dropout-rate", "1"), "command line: --dropout-rate must be in [0, 1), got 1.0"),
    "dropout-rate nan": Case(
        ("--dropout-rate", "nan"), "command line: --dropout-rate must be a finite number, got nan"
    ),
    "seed -1": Case(("--seed", "-1"), "command line: --seed must be in [0, 2^64), got -1"),
    # DP settings without DP
    "delta without epsilon": Case(
        ("--delta", "1e-5"), "command line: --delta needs --epsilon: without DP there is no delta"
    ),
    "max-grad-norm without epsilon": Case(
        ("--max-grad-norm", "1"),  # the default value: given, it still says DP is wanted
        "command line: --max-grad-norm needs --epsilon: without DP there is no gradient clipping",
    ),
    "privacy-unit without epsilon": Case(
        ("--privacy-unit", "segment"),
        "command line: --privacy-unit needs --epsilon: without DP there is no privacy unit",
    ),
    "delta without epsilon in a file": Case(
        ("--config", "{config}"),
        "{config}: 'dp.delta' needs 'dp.epsilon': without DP there is no delta",
        "dp: {delta: 1.0e-5}\n",
    ),
    "delta without a dot in a file": Case(  # YAML 1.1 read 1e-5 as a string: "must be float, got '1e-5'"
        ("--config", "{config}"),
        "{config}: 'dp.delta' needs 'dp.epsilon': without DP there is no delta",
        "dp: {delta: 1e-5}\n",
    ),
}


def _train(args: list[str], where: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "fedskill.cli", "train", *args, "--no-progress"],
        cwd=where,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=300,  # the old code trained on some of these; a refusal takes seconds
    )


def _assert_refused(case: Case, where: Path, returncode: int, stdout: str, stderr: str) -> None:
    assert stderr == "error: " + case.error.format(config=where / "c.yaml") + "\n"
    assert returncode == 2
    assert "Traceback" not in stderr
    assert stdout == ""
    assert not (where / "run").exists()


def _args(case: Case, where: Path) -> list[str]:
    if case.config is not None:
        (where / "c.yaml").write_text(case.config)
    return [arg.format(config=where / "c.yaml") for arg in case.args] + ["--out", str(where / "run")]


@pytest.mark.parametrize("name", list(CASES))
def test_a_bad_value_is_refused_in_one_line_before_the_run_directory(name, tmp_path, run_cli):
    case = CASES[name]
    result = run_cli("train", *_args(case, tmp_path), "--no-progress", cwd=tmp_path)
    _assert_refused(case, tmp_path, result.returncode, result.stdout, result.stderr)


@pytest.mark.parametrize("name", ["epsilon inf", "delta without epsilon"])
def test_the_executable_refuses_the_same_way(name, tmp_path):
    case = CASES[name]
    result = _train(_args(case, tmp_path), tmp_path)
    _assert_refused(case, tmp_path, result.returncode, result.stdout, result.stderr)


def test_resuming_a_run_the_old_code_left_half_made_by_epsilon_inf_is_refused_in_one_line(tmp_path, run_cli):
    """Such a run directory holds only its config.yaml (``epsilon: .inf``, as yaml writes
    inf); resuming it crashed the same way as the run had. Now its config is refused."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text(
        "data: {n_trajectories: 120}\nmodel: {prototypes: 4}\n"
        "federation: {clients: 3, rounds: 1, local_epochs: 1, batch_size: 64, clusters: 4}\n"
        "dp: {epsilon: .inf}\n"
    )
    result = run_cli("train", "--resume", run, "--no-progress", cwd=tmp_path)
    assert result.stderr == f"error: {run / 'config.yaml'}: 'dp.epsilon' must be a finite number, got inf\n"
    assert result.returncode == 2 and result.stdout == ""
    assert sorted(p.name for p in run.iterdir()) == ["config.yaml"]


def test_more_clients_than_the_data_can_share_is_refused_before_the_run_directory(tmp_path, run_cli):
    result = run_cli("train", "--clients", "5000", "--out", tmp_path / "run", "--no-progress", cwd=tmp_path)
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr == (
        "error: federation.clients 5000: 14195 trajectories give 2839 test trajectories, fewer than one "
        "per client; ask the source for more\n"
    )
    assert list(tmp_path.iterdir()) == []
