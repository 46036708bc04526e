"""What one aggregation instance per round costs in utility: trains default grid-world runs
with federation.alignment loop (the weights, then K-means to convergence) and single (one
instance: the weights and one warm-started Lloyd step), and prints one JSON document with,
per run, the local-model metrics, the distinct prototypes per client, the aggregation
instances per round (from the ledger) and the training wall time; then, per alignment and
epsilon, the mean over seeds and single's largest metric loss against loop.

    python benchmarks/round_instances.py --out-root runs/instances                 # seeds 0 1 2, no DP
    python benchmarks/round_instances.py --out-root R --seeds 0 --epsilon 8
    python benchmarks/round_instances.py --measure RUN_DIR [RUN_DIR ...]          # runs made elsewhere
    python benchmarks/round_instances.py --time-aggregation                       # the aggregation alone

--time-aggregation times, in one process, only what the setting changes: the first
round's aggregation instances and the server's and clients' clustering work, from the
same local updates (trained once), with secure aggregation, the two settings
interleaved so that machine load affects both alike. The round is the round core's
(``fedskill.rounds.algorithm.run_round``), with its sites' training-curve points left out.

Each run is `fedskill-secure train` with the default configuration except
federation.alignment, --seed and --epsilon; a run whose metrics.json exists is measured,
not retrained. Run it alone on the machine: the wall times are the runs' own.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import re
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Callable, ContextManager
from unittest import mock

import numpy as np
import yaml
from cli_train import train_in_subprocess

from audit.ledger import read_entries
from audit.schema import CONFIG_FILE, LEDGER_FILE, METRICS_FILE, LedgerKind
from fedskill.config import Config, override
from fedskill.federation_builder import Federation, build_federation
from fedskill.rounds.algorithm import run_round
from fedskill.rounds.messages import RoundBroadcast
from fedskill.rounds.server import FederationServer
from fedskill.rounds.site import FederationSite
from fedskill.train import SimulatedSites, simulated_sites
from fedskill.updates import LocalUpdate
from privacy.secagg import SecureAggregator

METRICS = ("jaccard", "mi_auc", "ma_auc")
INSTANCES = (LedgerKind.SECAGG_INSTANCE, LedgerKind.PLAINTEXT_INSTANCE)
ROUND_OF_PURPOSE = re.compile(r"^round(\d+)/")


def measure(run_dir: Path) -> dict:
    """One finished run's figures, from its directory alone."""
    config = yaml.safe_load((run_dir / CONFIG_FILE).read_text())
    metrics = json.loads((run_dir / METRICS_FILE).read_text())
    entries = list(read_entries(run_dir / LEDGER_FILE))
    per_round = Counter(
        int(match.group(1))
        for entry in entries
        if entry["kind"] in INSTANCES and (match := ROUND_OF_PURPOSE.match(entry["purpose"]))
    )
    ends = (LedgerKind.RUN_START, LedgerKind.RUN_END)
    times = {entry["kind"]: entry["time"] for entry in entries if entry["kind"] in ends}
    counts = [per_round[r] for r in range(1, config["federation"]["rounds"] + 1)]
    return {
        "run_dir": str(run_dir),
        "alignment": config["federation"].get("alignment", "loop"),  # runs from before the setting looped
        "seed": config["seed"],
        "epsilon": config["dp"]["epsilon"],
        "local": {name: metrics["average"]["local"][name] for name in METRICS},
        "distinct_prototypes": [metrics["clients"][c]["prototypes"]["distinct"] for c in sorted(metrics["clients"])],
        "instances_per_round": {"mean": float(np.mean(counts)), "min": min(counts), "max": max(counts)},
        "instances": sum(counts),
        "wall_s": round(times[LedgerKind.RUN_END] - times[LedgerKind.RUN_START], 1),
    }


def train_run(out: Path, alignment: str, seed: int, epsilon: float | None) -> Path:
    run_dir = out / f"{alignment}-seed{seed}-eps{epsilon or 'none'}"
    if (run_dir / METRICS_FILE).exists():
        return run_dir
    out.mkdir(parents=True, exist_ok=True)
    config = out / f"{alignment}.yaml"
    config.write_text(yaml.safe_dump({"federation": {"alignment": alignment}}))
    train_in_subprocess(run_dir, seed=seed, config=config, epsilon=epsilon)
    return run_dir


def summarize(runs: list[dict]) -> list[dict]:
    """Per (alignment, epsilon): the mean over seeds; for single, its largest loss against
    loop over the seeds both have (positive = single is worse)."""
    groups: dict[tuple[str, float | None], list[dict]] = {}
    for run in runs:
        groups.setdefault((run["alignment"], run["epsilon"]), []).append(run)
    summary = []
    for (alignment, epsilon), members in sorted(groups.items(), key=lambda item: (item[0][1] or 0, item[0][0])):
        row: dict = {"alignment": alignment, "epsilon": epsilon, "seeds": sorted(run["seed"] for run in members)}
        row["local"] = {name: float(np.mean([run["local"][name] for run in members])) for name in METRICS}
        row["instances_per_round"] = float(np.mean([run["instances_per_round"]["mean"] for run in members]))
        row["wall_s"] = float(np.mean([run["wall_s"] for run in members]))
        loops = {run["seed"]: run for run in groups.get(("loop", epsilon), [])}
        paired = [(run, loops[run["seed"]]) for run in members if run["seed"] in loops]
        if alignment == "single" and paired:
            row["largest_loss_vs_loop"] = {
                name: float(max(loop["local"][name] - run["local"][name] for run, loop in paired)) for name in METRICS
            }
        summary.append(row)
    return summary


def aggregation_seconds(alignments: list[str], repeats: int) -> dict:
    """Per alignment: the best of ``repeats`` timings of round 1 with every client's local
    update replaced by the one it computed once, and that round's instance count."""
    base = Config()
    federation = build_federation(base)
    _, trained = parties(federation, base)
    broadcast = RoundBroadcast(0, federation.server.shared, federation.server.centroids)
    updates = {site.id: site.local_update(broadcast, lambda loss: None) for site in trained}
    best: dict[str, dict] = {}
    for _ in range(repeats):
        for alignment in alignments:
            config = override(base, {"federation.alignment": alignment})
            server, sites = parties(federation, config)
            for site in sites:
                site.local_update = replay(updates[site.id])  # type: ignore[method-assign, assignment]
            aggregator = SecureAggregator(roster=[site.id for site in sites], params=config.secagg.params())
            with without_curve_points():
                start = time.perf_counter()
                run_round(server, SimulatedSites(sites, aggregator), 0)
                seconds = time.perf_counter() - start
            if seconds < best.get(alignment, {}).get("seconds", float("inf")):
                best[alignment] = {"seconds": round(seconds, 3), "instances": aggregator.instances}  # its own count
    return best


def without_curve_points() -> ContextManager[object]:
    """The round core's commit without each site's training-curve point: an evaluation on
    its data after the round, the same under both settings and no part of the aggregation
    (about 0.4 s per site, several times the aggregation itself)."""
    return mock.patch("fedskill.rounds.site.append_curve_point", lambda *args, **kwargs: None)


def replay(update: LocalUpdate | None) -> Callable[[RoundBroadcast, Callable[[float], None]], LocalUpdate | None]:
    """A site's local training replaced by ``update``, computed beforehand."""
    return lambda broadcast, on_step: update


def parties(federation: Federation, config: Config) -> tuple[FederationServer, list[FederationSite]]:
    """The round core's server and sites on copies of ``federation``'s initial state (the
    workspace model is shared), under ``config``, in a fresh run directory of their own."""
    run_dir = Path(tempfile.mkdtemp(prefix="bench-"))
    copied = dataclasses.replace(
        federation, config=config, server=copy.deepcopy(federation.server), clients=copy.deepcopy(federation.clients)
    )
    server = FederationServer(config, copied.server, run_dir)
    return server, simulated_sites(copied, run_dir, server)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--measure", nargs="+", type=Path, metavar="RUN_DIR", help="only measure these runs")
    parser.add_argument("--out-root", type=Path, help="where the trained runs go")
    parser.add_argument("--alignment", nargs="+", default=["loop", "single"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--epsilon", nargs="+", default=["none"], help="'none' trains without DP")
    parser.add_argument("--time-aggregation", action="store_true", help="only time round 1's aggregation")
    parser.add_argument("--repeats", type=int, default=5, help="timings per alignment (--time-aggregation)")
    args = parser.parse_args()
    if args.time_aggregation:
        print(json.dumps(aggregation_seconds(args.alignment, args.repeats), indent=1))
        return
    if args.measure:
        runs = args.measure
    elif args.out_root is None:
        parser.error("give --out-root to train runs, or --measure RUN_DIR")
    else:
        runs = [
            train_run(args.out_root, alignment, seed, None if epsilon == "none" else float(epsilon))
            for epsilon in args.epsilon
            for seed in args.seeds
            for alignment in args.alignment
        ]
    measured = [measure(run) for run in runs]
    print(json.dumps({"runs": measured, "summary": summarize(measured)}, indent=1))


if __name__ == "__main__":
    main()
