"""Time `fedskill-secure explain` on a finished run, and check 3 with the explanation; prints JSON.

    python benchmarks/explain.py RUN_DIR [--client 0]

RUN_DIR is left untouched: the run is copied to a temporary directory (the files explain
reads and writes; the checkpoints and the server's view are linked, not copied), where

- the whole command runs as a user runs it, in a fresh interpreter (``command_seconds``,
  imports included; the target is under 60 s for a run trained with the defaults);
- each step runs again in this process, timed alone (``load_seconds``, ``parts_seconds``);
- the audit's check 3 runs before and after (``check_3_seconds_before``, ``check_3_seconds``):
  with the explanation in the ledger it searches the server's view for every vector the
  explanation shows as well.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from audit import open_run
from audit.checks import check_projection
from audit.schema import CHECKPOINTS_DIR, CLIENTS_DIR, CONFIG_FILE, LEDGER_FILE, SERVER_VIEW_DIR
from fedskill.explain.page import PARTS
from fedskill.explain.site import load_site

TARGET_SECONDS = 60.0
ROOT = Path(__file__).resolve().parents[1]


def working_copy(run_dir: Path, into: Path) -> Path:
    """What explain reads and writes, copied; what it only reads, linked."""
    copy = into / "run"
    copy.mkdir()
    for name in (CONFIG_FILE, LEDGER_FILE):
        shutil.copy2(run_dir / name, copy / name)
    shutil.copytree(run_dir / CLIENTS_DIR, copy / CLIENTS_DIR)
    for name in (CHECKPOINTS_DIR, SERVER_VIEW_DIR):
        (copy / name).symlink_to((run_dir / name).resolve(), target_is_directory=True)
    return copy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    parser.add_argument("--client", type=int, default=0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        run = working_copy(args.run_dir, Path(scratch))
        start = time.perf_counter()
        check_projection(open_run(run))
        check_3_before = time.perf_counter() - start

        start = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "fedskill.cli", "explain", str(run), "--client", str(args.client)],
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            check=True,
            stdout=subprocess.DEVNULL,
        )
        command = time.perf_counter() - start

        start = time.perf_counter()
        site = load_site(run, args.client)
        load = time.perf_counter() - start
        parts = {}
        for build in PARTS:
            start = time.perf_counter()
            part = build(site, None)
            parts[part.name] = round(time.perf_counter() - start, 2)

        start = time.perf_counter()
        verdict = check_projection(open_run(run))
        check_3 = time.perf_counter() - start
    json.dump(
        {
            "run_dir": str(args.run_dir),
            "client": args.client,
            "training_segments": int(site.client.train_segments.n_segments),
            "command_seconds": round(command, 2),
            "target_seconds": TARGET_SECONDS,
            "load_seconds": round(load, 2),
            "parts_seconds": parts,
            "check_3_seconds_before": round(check_3_before, 2),
            "check_3_seconds": round(check_3, 2),
            "check_3": verdict.reason,
            "cpus": os.cpu_count(),
            "load_average": os.getloadavg()[0],
            "processor": platform.processor() or platform.machine(),
        },
        sys.stdout,
        indent=2,
    )
    print()


if __name__ == "__main__":
    main()
