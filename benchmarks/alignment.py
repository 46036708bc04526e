"""Does alignment keep a client's prototypes distinct? Trains default grid-world runs and
prints, per run, the distinct prototypes per client (last checkpoint, rounded to 1e-9),
the distinct training segments they were projected onto, and the local-model metrics.

    python benchmarks/alignment.py --out-root runs/alignment                 # the whole grid
    python benchmarks/alignment.py --out-root R --match one_to_one --seeds 0 1 2 --epsilon none 8
    python benchmarks/alignment.py --measure RUN_DIR [RUN_DIR ...]          # runs made elsewhere

Each run is `fedskill-secure train` with the default configuration except
federation.match, federation.clustering, --seed and --epsilon, with one torch thread. Prints one JSON document.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
import yaml
from cli_train import train_in_subprocess

from audit.schema import (
    CHECKPOINT_GLOB,
    CHECKPOINTS_DIR,
    CLIENTS_DIR,
    CONFIG_FILE,
    METRICS_FILE,
    PROJECTION_FILE,
    site_checkpoint_file,
)
from fedskill.rounds.checkpoints import LEGACY_CLIENT_PROTOTYPES, SITE_PROTOTYPES


def measure(run_dir: Path) -> dict:
    """The alignment figures of one finished run, from its directory alone."""
    config = yaml.safe_load((run_dir / CONFIG_FILE).read_text())
    checkpoint = sorted((run_dir / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB))[-1]
    server = torch.load(checkpoint, weights_only=True)
    metrics = json.loads((run_dir / METRICS_FILE).read_text())
    clients = sorted(metrics["clients"], key=int)
    if LEGACY_CLIENT_PROTOTYPES in server:  # a run from before the per-site checkpoints
        prototypes = list(server[LEGACY_CLIENT_PROTOTYPES].numpy())
    else:
        rounds = int(server["rounds_done"])
        prototypes = [
            torch.load(run_dir / site_checkpoint_file(c, rounds), weights_only=True)[SITE_PROTOTYPES].numpy()
            for c in clients
        ]
    projected = [len(np.unique(np.load(run_dir / CLIENTS_DIR / c / PROJECTION_FILE)["segment_index"])) for c in clients]
    federation = config["federation"]
    return {
        "run_dir": str(run_dir),
        "match": federation.get("match", "nearest"),  # runs from before the setting used the paper's rule
        "clustering": federation["clustering"],
        "seed": config["seed"],
        "epsilon": config["dp"]["epsilon"],
        "prototypes": config["model"]["prototypes"],
        "distinct_prototypes": [len(np.unique(p.round(9), axis=0)) for p in prototypes],
        "distinct_projected_segments": projected,
        "local": metrics["average"]["local"],
    }


def train_run(out: Path, match: str, clustering: str, seed: int, epsilon: float | None) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    name = f"{clustering}-{match}-seed{seed}-eps{epsilon or 'none'}"
    config = out / f"{name}.yaml"
    config.write_text(yaml.safe_dump({"federation": {"match": match, "clustering": clustering}}))
    train_in_subprocess(out / name, seed=seed, config=config, epsilon=epsilon)
    return out / name


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--measure", nargs="+", type=Path, metavar="RUN_DIR", help="only measure these runs")
    parser.add_argument("--out-root", type=Path, help="where the trained runs go")
    parser.add_argument("--match", nargs="+", default=["one_to_one", "nearest"])
    parser.add_argument("--clustering", nargs="+", default=["kmeans", "gmm"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--epsilon", nargs="+", default=["none", "8"], help="'none' trains without DP")
    args = parser.parse_args()
    if args.measure:
        runs = args.measure
    elif args.out_root is None:
        parser.error("give --out-root to train runs, or --measure RUN_DIR")
    else:
        runs = [
            train_run(args.out_root, match, clustering, seed, None if epsilon == "none" else float(epsilon))
            for clustering in args.clustering
            for match in args.match
            for epsilon in args.epsilon
            for seed in args.seeds
        ]
    print(json.dumps([measure(run) for run in runs], indent=1))


if __name__ == "__main__":
    main()
