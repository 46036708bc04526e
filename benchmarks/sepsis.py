"""FedSkill on the sepsis cohort against its exact reference, over several seeds. Prints JSON.

    python benchmarks/sepsis.py --out-root runs/sepsis-seeds [--seeds 0 1 2 3 4]
                                [--epsilon none 8] [--rounds N] [--out FILE.json]

Each run is ``fedskill-secure train --config configs/sepsis.yaml --seed S`` (and
``--epsilon E`` unless E is ``none``), one after the other in a subprocess with one torch
thread (OMP_NUM_THREADS=1), each in its own run directory under --out-root; a run directory
that already holds a metrics.json is measured, not trained again, so an interrupted
benchmark resumes. ``--seed`` sets how the stays are dealt to the clients, the model's initialisation
and the training order; the cohort and its split are ``data.seed``'s (0 in the config).

Per run: the average over the clients of the local (projected) model's Jaccard, MI-AUC and
MA-AUC, the reference row (oracle = window-Bayes: the survival-conditioned Bayes
predictor) on the same survivor test steps, their ratio, the epsilon each client spent, the
wall-clock and CPU seconds of the training process and the load average while it ran. Per
epsilon: the mean and the sample standard deviation over seeds of each ratio; for DP runs,
also each DP run's local Jaccard over the non-DP run's of the same seed.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from pathlib import Path

from cli_train import train_in_subprocess

from audit.schema import METRICS_FILE

METRICS = ("jaccard", "mi_auc", "ma_auc")
REFERENCE = "window_bayes"


def run_name(seed: int, epsilon: str) -> str:
    return f"seed{seed}-eps{epsilon}"


def train_run(run_dir: Path, config: Path, seed: int, epsilon: str, rounds: int | None) -> dict:
    """Trains one run unless its metrics exist; returns its time figures (None if not trained now)."""
    if (run_dir / METRICS_FILE).exists():
        return {"wall_s": None, "cpu_s": None, "load_average": None, "trained_now": False}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    train_in_subprocess(
        run_dir, seed=seed, config=config, epsilon=None if epsilon == "none" else float(epsilon), rounds=rounds
    )
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "load_average": round(os.getloadavg()[0], 2),
        "trained_now": True,
    }


def measure(run_dir: Path) -> dict:
    metrics = json.loads((run_dir / METRICS_FILE).read_text())
    local, reference = metrics["average"]["local"], metrics[REFERENCE]
    privacy = metrics.get("privacy")
    return {
        "local": {m: local[m] for m in METRICS},
        "reference": {m: reference[m] for m in METRICS},
        "ratio": {m: local[m] / reference[m] for m in METRICS},
        "epsilon_spent": {client: p["epsilon"] for client, p in privacy.items()} if privacy else None,
    }


def spread(values: list[float]) -> dict:
    return {
        "mean": statistics.fmean(values),
        "std": statistics.stdev(values) if len(values) > 1 else 0.0,
        "min": min(values),
        "max": max(values),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-root", type=Path, required=True, help="where the run directories go")
    parser.add_argument("--config", type=Path, default=Path("configs/sepsis.yaml"))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--epsilon", nargs="+", default=["none"], help="'none' trains without DP")
    parser.add_argument("--rounds", type=int, help="rounds (default: the configuration's)")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args()
    args.out_root.mkdir(parents=True, exist_ok=True)

    runs = []
    for epsilon in args.epsilon:
        for seed in args.seeds:
            run_dir = args.out_root / run_name(seed, epsilon)
            timing = train_run(run_dir, args.config, seed, epsilon, args.rounds)
            runs.append({"seed": seed, "epsilon": epsilon, "run_dir": str(run_dir), **timing, **measure(run_dir)})
            print(f"{run_dir.name}: local/reference {runs[-1]['ratio']}", file=sys.stderr, flush=True)

    summary: dict[str, dict] = {}
    for epsilon in args.epsilon:
        group = [r for r in runs if r["epsilon"] == epsilon]
        summary[epsilon] = {f"{m}_ratio": spread([r["ratio"][m] for r in group]) for m in METRICS}
        summary[epsilon]["local"] = {m: spread([r["local"][m] for r in group]) for m in METRICS}
        if epsilon != "none":
            plain = {r["seed"]: r for r in runs if r["epsilon"] == "none"}
            paired = [r["local"]["jaccard"] / plain[r["seed"]]["local"]["jaccard"] for r in group if r["seed"] in plain]
            if paired:
                summary[epsilon]["jaccard_over_non_dp"] = spread(paired)
    document = {
        "config": str(args.config),
        "rounds": args.rounds,
        "cpu_count": os.cpu_count(),
        "runs": runs,
        "summary": summary,
    }
    text = json.dumps(document, indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
