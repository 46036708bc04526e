"""How fast the files source reads a large file, and how much memory it takes; prints JSON.

    python benchmarks/files_load.py [--rows 1000000] [--steps 20] [--features 47] [--text-labels]

Writes a Parquet file of ``--rows`` rows in a temporary directory: trajectories of
``--steps`` steps, ``--features`` float32 features (the sepsis cohort has 47), 5 actions and
an outcome, rows shuffled so that the reader has to sort them; ``--text-labels`` makes the
trajectory ids and action labels text ("stay-000123", "dose-3") instead of integers. Then
reads it with ``FilesSource`` in a fresh process, which reports its wall time (reading and
checking the file and building the trajectories), its CPU time (arrow's threads included) and
its peak resident memory
(``getrusage``'s ``ru_maxrss``: the whole process, interpreter and imports included; also
given as measured just before reading).

Targets: 1,000,000 rows in under 10 s and under 2 GB.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

TARGET_SECONDS = 10.0
TARGET_PEAK_MB = 2048.0


def write_file(path: Path, rows: int, steps: int, features: int, text_labels: bool, seed: int) -> None:
    rng = np.random.default_rng(seed)
    trajectories = -(-rows // steps)
    trajectory = np.repeat(np.arange(trajectories), steps)[:rows]
    step = np.tile(np.arange(steps), trajectories)[:rows]
    action = rng.integers(5, size=rows)
    survived = rng.integers(2, size=trajectories)
    columns: dict[str, np.ndarray | pa.Array] = {
        "trajectory_id": trajectory,
        "step": step,
        "action": action,
        "outcome": survived[trajectory].astype(np.int8),
    }
    if text_labels:
        columns["trajectory_id"] = pa.array([f"stay-{i:06d}" for i in range(trajectories)]).take(pa.array(trajectory))
        columns["action"] = pa.array([f"dose-{a}" for a in range(5)]).take(pa.array(action))
    for j in range(features):
        columns[f"feature_{j:02d}"] = rng.standard_normal(rows, dtype=np.float32)
    table = pa.table(columns).take(pa.array(rng.permutation(rows)))
    pq.write_table(table, path)


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kilobytes


def load(path: Path) -> dict:
    """In the fresh process: import, then time the read."""
    from fedskill.data.files import FilesSource

    before = peak_mb()
    start, cpu_start = time.perf_counter(), time.process_time()
    data = FilesSource(paths=[str(path)]).load(seed=0)
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    return {
        "wall_seconds": round(seconds, 2),
        "cpu_seconds": round(cpu_seconds, 2),  # arrow's threads included
        "peak_rss_mb": round(peak_mb(), 1),
        "peak_rss_mb_before_reading": round(before, 1),
        "trajectories": len(data.trajectories),
        "rows": sum(len(t) for t in data.trajectories),
        "features": data.metadata.n_features,
        "actions": list(data.metadata.action_names),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--steps", type=int, default=20, help="steps per trajectory")
    parser.add_argument("--features", type=int, default=47)
    parser.add_argument("--text-labels", action="store_true", help="text trajectory ids and action labels")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--load", type=Path, help=argparse.SUPPRESS)  # the fresh process's part
    args = parser.parse_args()
    if args.load is not None:
        print(json.dumps(load(args.load)))
        return
    with tempfile.TemporaryDirectory(prefix="bench-files-") as directory:
        path = Path(directory) / "site.parquet"
        write_file(path, args.rows, args.steps, args.features, args.text_labels, args.seed)
        size_mb = path.stat().st_size / 2**20
        load_before = os.getloadavg()[0]
        child = subprocess.run(
            [sys.executable, __file__, "--load", str(path)], capture_output=True, text=True, check=True
        )
        result = json.loads(child.stdout)
    result.update(
        {
            "file": {
                "rows": args.rows,
                "steps_per_trajectory": args.steps,
                "features": args.features,
                "text_labels": args.text_labels,
                "parquet_mb": round(size_mb, 1),
            },
            "load_average_before": load_before,
            "targets": {"wall_seconds": TARGET_SECONDS, "peak_rss_mb": TARGET_PEAK_MB},
            "meets_targets": result["wall_seconds"] < TARGET_SECONDS and result["peak_rss_mb"] < TARGET_PEAK_MB,
        }
    )
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
