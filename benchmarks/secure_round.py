"""Secure versus plaintext rounds, measured in one process; prints JSON.

    python benchmarks/secure_round.py [--skip-training]

1. Wall time of one federated round (local updates + aggregation + alignment) with the
   plaintext aggregator and with secure aggregation, from the same state, on the default
   configuration and with 20 clients: the round core's round
   (``fedskill.rounds.algorithm.run_round``), its sites' training-curve points left out.
2. End metrics of a full default training run with and without secure aggregation.
Goals: every final metric within 0.005; a secure round at most 1.5x a
plaintext round on the default configuration.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable
from unittest import mock

from fedskill.config import Config, override
from fedskill.federation_builder import build_federation
from fedskill.metrics import METRIC_NAMES
from fedskill.rounds.algorithm import run_round
from fedskill.rounds.server import FederationServer
from fedskill.run_dir import prepare_run_dir
from fedskill.train import SimulatedSites, simulated_sites, train
from privacy.aggregation import PlaintextAggregator, SumAggregator
from privacy.secagg import SecureAggregator


def round_seconds(config: Config, repeats: int = 2) -> dict[str, float]:
    federation = build_federation(config)
    aggregators: dict[str, Callable[[], SumAggregator]] = {
        "plaintext": PlaintextAggregator,
        "secure": lambda: SecureAggregator(roster=range(config.federation.clients), params=config.secagg.params()),
    }
    best: dict[str, float] = {}
    for _ in range(repeats):  # interleaved, so machine load affects both alike
        for name, make in aggregators.items():
            # From the same initial state (the workspace model is shared), in a run directory of its own.
            run_dir = Path(tempfile.mkdtemp(prefix="bench-round-"))
            copied = dataclasses.replace(
                federation, server=copy.deepcopy(federation.server), clients=copy.deepcopy(federation.clients)
            )
            server = FederationServer(config, copied.server, run_dir)
            channel = SimulatedSites(simulated_sites(copied, run_dir, server), make())
            # Without each site's training-curve point, an evaluation after the round that
            # is the same under both aggregators and no part of the round's protocol.
            with mock.patch("fedskill.rounds.site.append_curve_point", lambda *args, **kwargs: None):
                start = time.perf_counter()
                run_round(server, channel, 0)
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
