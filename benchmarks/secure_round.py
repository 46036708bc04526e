"""Secure versus plaintext rounds, measured in one process; prints JSON.

    python benchmarks/secure_round.py [--skip-training]

1. Wall time of one federated round (local updates + aggregation + alignment) with the
   plaintext aggregator and with secure aggregation, from the same state, on the default
   configuration and with 20 clients.
2. End metrics of a full default training run with and without secure aggregation.
Goals: every final metric within 0.005; a secure round at most 1.5x a
plaintext round on the default configuration.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

from fedskill.config import Config, override
from fedskill.federation import federated_round
from fedskill.metrics import METRIC_NAMES
from fedskill.parties import SiteParty
from fedskill.recording import RunRecorder
from fedskill.train import build_federation, build_local_training, prepare_run_dir, train
from privacy.aggregation import PlaintextAggregator, SumAggregator
from privacy.secagg import SecureAggregator


def round_seconds(config: Config, repeats: int = 2) -> dict[str, float]:
    federation = build_federation(config)
    recorder = RunRecorder(Path(tempfile.mkdtemp(prefix="bench-round-")))
    trainers = {site.id: site.trainer for site in build_local_training(federation, config, recorder).sites}
    aggregators: dict[str, Callable[[], SumAggregator]] = {
        "plaintext": PlaintextAggregator,
        "secure": lambda: SecureAggregator(roster=range(config.federation.clients), params=config.secagg.params()),
    }
    best: dict[str, float] = {}
    for _ in range(repeats):  # interleaved, so machine load affects both alike
        for name, make in aggregators.items():
            server, clients = copy.deepcopy(federation.server), copy.deepcopy(federation.clients)
            sites = [SiteParty(c, trainers[c.id], federation.model) for c in clients]
            start = time.perf_counter()
            federated_round(0, server, sites, config, make())
            best[name] = min(best.get(name, float("inf")), time.perf_counter() - start)
    return {**best, "ratio": best["secure"] / best["plaintext"]}


def final_metrics(config: Config) -> dict:
    run_dir = Path(tempfile.mkdtemp(prefix="bench-secure-")) / "run"
    start = time.perf_counter()
    metrics = train(config, prepare_run_dir(config, run_dir), progress=False)
    return {"average": metrics["average"], "seconds": time.perf_counter() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-training", action="store_true", help="only time single rounds")
    args = parser.parse_args()
    default = Config()
    report: dict = {
        "round_seconds": {
            "default_3_clients": round_seconds(default),
            "20_clients": round_seconds(override(default, {"federation.clients": 20})),
        }
    }
    if not args.skip_training:
        secure = final_metrics(default)
        plain = final_metrics(override(default, {"secagg.enabled": False}))
        gaps = {
            f"{kind}.{name}": abs(secure["average"][kind][name] - plain["average"][kind][name])
            for kind in ("global", "local")
            for name in METRIC_NAMES
        }
        report["training"] = {
            "secure": secure,
            "plaintext": plain,
            "abs_difference": gaps,
            "max_abs_difference": max(gaps.values()),
        }
    report["targets"] = {"max_abs_difference": 0.005, "round_ratio_default": 1.5}
    json.dump(report, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
