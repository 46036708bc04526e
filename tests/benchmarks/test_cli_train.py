"""benchmarks/cli_train.py: a training command in a subprocess reports its own wall and CPU
time, and a failing one raises with the command's error line."""

from __future__ import annotations

import subprocess
from pathlib import Path

import cli_train
import pytest
import yaml

from audit.schema import METRICS_FILE

TINY = {
    "data": {"n_trajectories": 120},
    "model": {"prototypes": 4},
    "federation": {"clients": 3, "rounds": 1, "local_epochs": 1, "batch_size": 64, "clusters": 4},
}


@pytest.mark.slow
def test_a_run_in_a_subprocess_reports_its_own_times_and_a_failure_its_error(tmp_path: Path) -> None:
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(TINY))
    times = cli_train.train_in_subprocess(tmp_path / "run", seed=3, config=config)
    assert (tmp_path / "run" / METRICS_FILE).is_file()
    # The child's own CPU time: importing torch alone takes more than a tenth of a second.
    assert 0.1 < times.cpu_s and 0.1 < times.wall_s
    with pytest.raises(subprocess.CalledProcessError) as failed:
        cli_train.run_cli_in_subprocess(cli_train.resume_arguments(tmp_path / "run"))
    assert failed.value.returncode == 2
    assert failed.value.stderr.strip().splitlines()[-1] == "error: run already finished at round 1; nothing to do"


def test_the_train_and_resume_arguments() -> None:
    run = Path("runs/x")
    assert cli_train.train_arguments(run, seed=4, config=Path("c.yaml"), epsilon=8.0) == [
        "train", "--seed", "4", "--no-progress", "--out", "runs/x", "--config", "c.yaml", "--epsilon", "8.0",
    ]  # fmt: skip
    assert cli_train.resume_arguments(run) == ["train", "--resume", "runs/x", "--no-progress"]
