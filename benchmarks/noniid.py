"""The FedSkill paper's non-IID case study (section 4.5): the most skewed client of a
Dirichlet label-skew partition, its FedSkill local model against the same client trained
alone. Prints JSON.

    python benchmarks/noniid.py [--config configs/sepsis.yaml] [--rounds N] [--alpha 0.4]
                                [--seed S] [--alone-seeds S ...] [--out-root DIR] [--out FILE.json]

1. The federated run: the configuration with ``federation.partition: dirichlet`` and
   ``federation.dirichlet_alpha`` (default 0.4, the paper's, over the configuration's
   clients: 3 in configs/sepsis.yaml).
2. The most skewed client: the one whose share of training steps by action is farthest, in
   total-variation distance (half the L1 distance), from the pooled share of all clients'
   training steps.
3. The same client alone: a one-client FedSkill run (no secure aggregation: there is no sum
   to hide) on exactly that client's training and test trajectories, with the same model,
   local epochs and rounds; with ``--alone-seeds``, again with other training seeds (model
   initialisation, batch order) on the same split, to show the spread training randomness
   alone gives.

Both models are scored as ``train`` scores them: on the client's test trajectories the
source evaluates on (sepsis: the survivors), with the source's exact references on the same
steps. The two runs go one after the other, each in its own run directory.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from fedskill.config import Config, load_config, override
from fedskill.data.splits import action_share, mean_action_label
from fedskill.data.types import Trajectory
from fedskill.federation_builder import Federation, build_federation
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train

SKEW_MEASURE = (
    "total-variation distance (half the L1 distance) between the client's share of training "
    "steps by action and the pooled share of all clients' training steps"
)


def _load_average() -> float | None:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def _trajectories_by_label(trajectories: list[Trajectory], n_actions: int) -> list[int]:
    """How many trajectories fall in each mean-action bin (the partition's label), as the
    paper describes its skewed client: "dominated by treatment levels 2 (106) and 3 (167)"."""
    labels = [mean_action_label(t) for t in trajectories]
    return np.bincount(labels, minlength=n_actions).tolist()


def describe_clients(federation: Federation) -> tuple[dict[str, dict], list[float]]:
    """Each client's sizes, action share, bin counts and skew, and the pooled action share."""
    n_actions = federation.source.metadata.n_actions
    pooled = action_share([t for c in federation.clients for t in c.train_trajectories], n_actions)
    total = sum(len(c.train_trajectories) for c in federation.clients)
    clients = {}
    for client in federation.clients:
        share = action_share(client.train_trajectories, n_actions)
        clients[str(client.id)] = {
            "train_trajectories": len(client.train_trajectories),
            "test_trajectories": len(client.test_trajectories),
            "share_of_all_training_trajectories": len(client.train_trajectories) / total,
            "action_share": share,
            "train_trajectories_by_mean_action": _trajectories_by_label(client.train_trajectories, n_actions),
            "skew": 0.5 * float(np.abs(np.subtract(share, pooled)).sum()),
        }
    return clients, pooled


def _timed_train(config: Config, run_dir: Path, federation: Federation) -> tuple[dict, float]:
    start = time.perf_counter()
    metrics = train(config, prepare_run_dir(config, run_dir), progress=False, federation=federation)
    return metrics, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=Path("configs/sepsis.yaml"))
    parser.add_argument("--rounds", type=int, help="federated rounds of both runs (default: the config's)")
    parser.add_argument("--alpha", type=float, default=0.4, help="Dirichlet concentration (default 0.4)")
    parser.add_argument(
        "--seed", type=int, help="the run's seed: partition, model init, training order (default: the config's)"
    )
    parser.add_argument(
        "--alone-seeds",
        type=int,
        nargs="*",
        default=[],
        metavar="S",
        help="also train the client alone with these training seeds, on the same split",
    )
    parser.add_argument("--out-root", type=Path, help="where the two run directories go (default: a new temp dir)")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args()

    config = override(
        load_config(args.config),
        {
            "seed": args.seed,
            "federation.rounds": args.rounds,
            "federation.partition": "dirichlet",
            "federation.dirichlet_alpha": args.alpha,
        },
    )
    root = args.out_root or Path(tempfile.mkdtemp(prefix="bench-noniid-"))
    federation = build_federation(config)
    clients, pooled = describe_clients(federation)
    skewed = max(clients, key=lambda c: clients[c]["skew"])
    mine = federation.clients[int(skewed)]
    parts = [(mine.train_trajectories, mine.validation_trajectories, mine.test_trajectories)]

    load_before = _load_average()
    federated, federated_seconds = _timed_train(config, root / "federated", federation)
    # The same model, epochs and rounds; one client, so nothing to aggregate securely.
    alone_config = override(config, {"federation.clients": 1, "secagg.enabled": False})
    alone, alone_seconds = _timed_train(alone_config, root / "alone", build_federation(alone_config, parts))

    # The same client alone again, with other training seeds (model initialisation and batch
    # order) on the same split: how much of a difference training randomness alone makes.
    alone_other_seeds = {}
    for seed in args.alone_seeds:
        again = override(alone_config, {"seed": seed})
        metrics, _ = _timed_train(again, root / f"alone-seed{seed}", build_federation(again, parts))
        alone_other_seeds[str(seed)] = metrics["clients"]["0"]["local"]

    references = [name for name in alone if name not in ("average", "clients")]
    result = {
        "config": str(args.config),
        "rounds": config.federation.rounds,
        "local_epochs": config.federation.local_epochs,
        "clients": config.federation.clients,
        "alpha": config.federation.dirichlet_alpha,
        "seed": config.seed,
        "secagg_federated": config.secagg.enabled,
        "skew_measure": SKEW_MEASURE,
        "pooled_action_share": pooled,
        "per_client": clients,
        "most_skewed_client": skewed,
        # The client's Global (before projection) and Local (after) rows in each run, and the
        # source's references on the same test steps.
        "federated": {kind: federated["clients"][skewed][kind] for kind in ("global", "local")},
        "alone": {kind: alone["clients"]["0"][kind] for kind in ("global", "local")},
        "alone_local_with_other_training_seeds": alone_other_seeds,
        "references_on_this_client": {name: alone[name] for name in references},
        "federated_average_over_clients": federated["average"],
        "wall_seconds": {"federated": round(federated_seconds, 1), "alone": round(alone_seconds, 1)},
        "load_average_before": load_before,
        "load_average_after": _load_average(),
        "cpus": os.cpu_count(),
        "run_root": str(root),
    }
    text = json.dumps(result, indent=2)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
