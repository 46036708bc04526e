"""Paper-verbatim summed losses versus per-term means, on one client; prints JSON.

    python benchmarks/loss_reduction.py [--epochs 20]

For each reduction: how many prototypes are the nearest one of at least one training
segment, and the test Jaccard of the model before and after local projection.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from typing import Literal

import numpy as np
import torch

from fedskill.config import Config
from fedskill.data.gridworld import N_ACTIONS, generate_gridworld
from fedskill.data.segments import segment_trajectories, shuffled_segment_batches
from fedskill.data.splits import partition, split_trajectories
from fedskill.data.windows import step_windows
from fedskill.losses import fedskill_loss
from fedskill.metrics import action_metrics
from fedskill.model import FedSkillModel
from fedskill.projection import project_prototypes


def measure(reduction: Literal["sum", "mean"], epochs: int) -> dict:
    config = Config()
    loss_config = dataclasses.replace(config.loss, reduction=reduction)
    train, _, test = split_trajectories(generate_gridworld(config.data.n_trajectories))
    segments = segment_trajectories(partition(train, config.federation.clients)[0], config.data.segment_length)
    windows = torch.from_numpy(np.concatenate([step_windows(t.states, config.data.segment_length) for t in test]))
    actions = np.concatenate([t.actions for t in test])
    torch.manual_seed(0)
    model = FedSkillModel(config.model, config.data.segment_length, windows.shape[-1], N_ACTIONS)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.federation.lr)
    rng = np.random.default_rng(0)
    for _ in range(epochs):
        for batch in shuffled_segment_batches(segments, config.federation.batch_size, rng):
            loss = fedskill_loss(model(batch.windows), batch, model.prototypes, loss_config).total
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    before = action_metrics(actions, model.action_probabilities(windows).numpy())["jaccard"]
    projection = project_prototypes(model, segments)
    with torch.no_grad():
        model.prototypes.copy_(torch.from_numpy(projection.prototypes))
    after = action_metrics(actions, model.action_probabilities(windows).numpy())["jaccard"]
    return {
        "prototypes_in_use": int((projection.usage > 0).sum()),
        "prototypes": len(projection.usage),
        "mean_projection_distance": float(projection.distance.mean()),
        "jaccard_before_projection": before,
        "jaccard_after_projection": after,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    json.dump({r: measure(r, args.epochs) for r in ("sum", "mean")}, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
