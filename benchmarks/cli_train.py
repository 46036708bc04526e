"""`fedskill-secure train` as the benchmarks that compare whole runs start it: in a subprocess
with one torch thread (``train_in_subprocess``), or, for a smoke test that cannot afford an
interpreter start per run, the same command line in this process (``run_cli_in_process``)."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RunTimes:
    """What one training command cost: wall-clock and CPU (user + system) seconds."""

    wall_s: float
    cpu_s: float


def train_arguments(
    run_dir: Path,
    *,
    seed: int,
    config: Path | None = None,
    epsilon: float | None = None,
    rounds: int | None = None,
) -> list[str]:
    """The ``fedskill-secure`` arguments that train one run into ``run_dir`` (no DP when ``epsilon`` is None)."""
    arguments = ["train", "--seed", str(seed), "--no-progress", "--out", str(run_dir)]
    if config is not None:
        arguments += ["--config", str(config)]
    if epsilon is not None:
        arguments += ["--epsilon", str(epsilon)]
    if rounds is not None:
        arguments += ["--rounds", str(rounds)]
    return arguments


def resume_arguments(run_dir: Path) -> list[str]:
    """The ``fedskill-secure`` arguments that continue the unfinished run in ``run_dir``."""
    return ["train", "--resume", str(run_dir), "--no-progress"]


def run_cli_in_subprocess(arguments: list[str]) -> RunTimes:
    """``python -m fedskill.cli ARGUMENTS`` with one torch thread; its own wall and CPU time.

    One thread, because the thread count changes the order of float sums (so compared runs
    must share it), and because on a machine whose cores are shared with other jobs a
    descheduled intra-op thread stalls every operation. The CPU time is this child's alone
    (``os.wait4``), so it holds when several runs go on at once. A failing command raises
    ``subprocess.CalledProcessError`` carrying its standard error, which is also passed on.
    """
    command = [sys.executable, "-m", "fedskill.cli", *arguments]
    start = time.perf_counter()
    child = subprocess.Popen(
        command,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert child.stderr is not None  # stderr=PIPE
    errors = child.stderr.read()  # the only pipe: reading it to the end cannot block the child
    _, status, usage = os.wait4(child.pid, 0)
    child.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - start
    if errors:
        sys.stderr.write(errors)
    if child.returncode != 0:
        raise subprocess.CalledProcessError(child.returncode, command, stderr=errors)
    return RunTimes(wall_s=wall, cpu_s=usage.ru_utime + usage.ru_stime)


def run_cli_in_process(arguments: list[str]) -> RunTimes:
    """``fedskill.cli.main(ARGUMENTS)`` in this process with one torch thread, its output
    discarded; the same failures as ``run_cli_in_subprocess``. One run at a time: training
    seeds torch's global generator."""
    import torch

    from fedskill.cli import main

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    errors = io.StringIO()
    start, cpu_start = time.perf_counter(), time.process_time()
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(errors):
            code = main(arguments)
    finally:
        torch.set_num_threads(threads)
    times = RunTimes(wall_s=time.perf_counter() - start, cpu_s=time.process_time() - cpu_start)
    if code != 0:
        sys.stderr.write(errors.getvalue())
        raise subprocess.CalledProcessError(code, ["fedskill-secure", *arguments], stderr=errors.getvalue())
    return times


def train_in_subprocess(
    run_dir: Path,
    *,
    seed: int,
    config: Path | None = None,
    epsilon: float | None = None,
    rounds: int | None = None,
) -> RunTimes:
    """Trains one run into ``run_dir`` (no DP when ``epsilon`` is None), with one torch thread."""
    return run_cli_in_subprocess(train_arguments(run_dir, seed=seed, config=config, epsilon=epsilon, rounds=rounds))
