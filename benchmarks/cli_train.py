"""`fedskill-secure train` in a subprocess, as the benchmarks that compare whole runs start it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def train_in_subprocess(
    run_dir: Path,
    *,
    seed: int,
    config: Path | None = None,
    epsilon: float | None = None,
    rounds: int | None = None,
) -> None:
    """Trains one run into ``run_dir`` (no DP when ``epsilon`` is None), with one torch thread.

    One thread, because the thread count changes the order of float sums (so compared runs
    must share it), and because on a machine whose cores are shared with other jobs a
    descheduled intra-op thread stalls every operation.
    """
    command = [
        sys.executable,
        "-m",
        "fedskill.cli",
        "train",
        "--seed",
        str(seed),
        "--no-progress",
        "--out",
        str(run_dir),
    ]
    if config is not None:
        command += ["--config", str(config)]
    if epsilon is not None:
        command += ["--epsilon", str(epsilon)]
    if rounds is not None:
        command += ["--rounds", str(rounds)]
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
