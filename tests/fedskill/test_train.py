"""End-to-end plaintext federation on a small grid-world: learning, resume, run directory."""

import importlib.metadata
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

import fedskill
from audit.ledger import read_entries
from fedskill.cli import main
from fedskill.config import config_from_dict
from fedskill.train import prepare_run_dir, train

SMALL = {
    "data": {"n_trajectories": 600},
    "model": {"prototypes": 6},
    "federation": {"clients": 3, "rounds": 3, "local_epochs": 2, "batch_size": 64, "clusters": 6},
}


def _config(**federation):
    raw = {k: dict(v) for k, v in SMALL.items()}
    raw["federation"].update(federation)
    return config_from_dict(raw)


def _final_checkpoint(run_dir: Path) -> dict:
    return torch.load(sorted((run_dir / "checkpoints").glob("round_*.pt"))[-1], weights_only=True)


@pytest.mark.slow
def test_short_federated_run_beats_the_majority_action(tmp_path):
    config = _config()
    metrics = train(config, prepare_run_dir(config, tmp_path / "run"), progress=False)
    # The majority-action baseline's Jaccard is the frequency of the most common action.
    from fedskill.data.gridworld import generate_gridworld
    from fedskill.data.splits import split_trajectories

    _, _, test = split_trajectories(generate_gridworld(600), seed=0)
    actions = np.concatenate([t.actions for t in test])
    majority = np.bincount(actions).max() / len(actions)
    assert metrics["average"]["global"]["jaccard"] > majority + 0.1
    assert metrics["average"]["global"]["mi_auc"] > 0.6
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved == metrics
    assert set(saved) == {"average", "clients", "oracle", "window_bayes"}
    assert set(saved["clients"]) == {"0", "1", "2"}
    for rows in saved["clients"].values():
        counts = rows["prototypes"]
        assert counts["k"] == 6 and 1 <= counts["used"] <= counts["distinct"] <= 6
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == [
        "round_0001.pt",
        "round_0002.pt",
        "round_0003.pt",
    ]
    _assert_rounds_counted_from_one(tmp_path / "run", rounds=3)


def _assert_rounds_counted_from_one(run_dir: Path, rounds: int) -> None:
    """The ledger numbers rounds 1..R, as the progress bar and the checkpoints do, and
    run_start records the software that ran."""
    entries = list(read_entries(run_dir / "ledger.jsonl"))
    assert [e["round"] for e in entries if e["kind"] == "round"] == list(range(1, rounds + 1))
    instances = [e for e in entries if e["kind"] == "secagg_instance"]
    assert {e["round"] for e in instances} == set(range(1, rounds + 1))
    assert all(e["purpose"].startswith(f"round{e['round']}/") for e in instances)
    assert {e["after_round"] for e in entries if e["kind"] == "projection"} == {rounds}
    start = entries[0]
    assert start["software_version"] == importlib.metadata.version("fedskill-secure")
    package = Path(fedskill.__file__).parent  # the checkout that trained, wherever the tests are
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=package, capture_output=True, text=True)
    assert start["git_commit"] == head.stdout.strip()


@pytest.mark.parametrize("aggregation", ["cluster", "average"])
@pytest.mark.slow
def test_interrupted_and_resumed_run_equals_uninterrupted(tmp_path, aggregation, train_interrupted_after_first_round):
    config = _config(prototype_aggregation=aggregation)
    straight = train(config, prepare_run_dir(config, tmp_path / "a"), progress=False)
    interrupted = prepare_run_dir(config, tmp_path / "b")
    train_interrupted_after_first_round(config, interrupted)
    assert not (interrupted / "metrics.json").exists()
    assert main(["train", "--resume", str(interrupted), "--no-progress"]) == 0
    resumed = json.loads((interrupted / "metrics.json").read_text())
    assert resumed == straight
    a, b = _final_checkpoint(tmp_path / "a"), _final_checkpoint(interrupted)
    for key in a:
        assert torch.equal(a[key], b[key]), key
