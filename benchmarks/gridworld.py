"""Train the default grid-world configuration once and print metrics and wall time as JSON.

    python benchmarks/gridworld.py [--config PATH] [--model KIND] [--rounds N] [--no-secagg]

Goals: local-model Jaccard, MI-AUC and MA-AUC each at least 0.97 of the
window-Bayes predictor's; the whole run under 10 minutes on a 2-core machine; the data's
generation (also printed) a few seconds. ``--model bc`` or ``convbc`` measures a baseline
the same way (its local model is its global one).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from fedskill.config import load_config, override
from fedskill.federation_builder import load_source
from fedskill.metrics import METRIC_NAMES
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path)
    parser.add_argument("--model", metavar="KIND", help="model.kind: fedskill (default), bc or convbc")
    parser.add_argument("--rounds", type=int)
    parser.add_argument("--no-secagg", action="store_true")
    args = parser.parse_args()
    config = override(
        load_config(args.config),
        {
            "model.kind": args.model,
            "federation.rounds": args.rounds,
            "secagg.enabled": False if args.no_secagg else None,
        },
    )
    run_dir = Path(tempfile.mkdtemp(prefix="bench-gridworld-")) / "run"
    start = time.perf_counter()
    load_source(config)  # the data alone (the default: 14,195 grid-world trajectories)
    load_seconds = time.perf_counter() - start
    start = time.perf_counter()
    metrics = train(config, prepare_run_dir(config, run_dir), progress=False)
    seconds = time.perf_counter() - start
    bayes = metrics["window_bayes"]
    local = metrics["average"]["local"]
    ratio = {name: local[name] / bayes[name] for name in METRIC_NAMES}
    json.dump(
        {
            "config": {
                "model": config.model.kind,
                "rounds": config.federation.rounds,
                "clients": config.federation.clients,
                "secagg": config.secagg.enabled,
            },
            "global": metrics["average"]["global"],
            "local": local,
            "oracle": metrics["oracle"],
            "window_bayes": bayes,
            "local_over_window_bayes": ratio,
            "target_ratio": 0.97,
            "meets_target": all(value >= 0.97 for value in ratio.values()),
            "data_load_seconds": load_seconds,
            "wall_seconds": seconds,
            "run_dir": str(run_dir),
        },
        sys.stdout,
        indent=2,
    )
    print()


if __name__ == "__main__":
    main()
