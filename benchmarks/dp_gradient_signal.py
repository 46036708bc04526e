"""How much of a DP-SGD step is signal, per policy nonlinearity; prints one JSON object.

    python benchmarks/dp_gradient_signal.py [--rounds 6] [--activations relu tanh]

For each ``dp.activation``, client 0 of the default configuration trains alone with its
``PrivateTrainer`` (epsilon 8) for ``--rounds`` rounds, its own update as the next
round's start. Before the first and after the last round, on one fixed batch of
``dp.expected_batch_units`` trajectories, per group of parameters (the whole model and
each layer):

- ``median_unit_norm``: the median norm of a unit's gradient, before clipping;
- ``signal``: the norm of the mean clipped gradient (the whole model's gradient clipped
  to C, as DP-SGD clips it, restricted to the group);
- ``noise``: the norm DP-SGD's noise has on the group, sigma C sqrt(parameters) / B.

This is a diagnostic for docs/dp.md (why tanh helps under DP), not a benchmark target.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from fedskill.config import Config, dp_loss_settings, override
from fedskill.dp_client import PrivateTrainer, unit_gradients
from fedskill.federation_builder import build_federation
from fedskill.model import ImitationModel


def gradient_signal(model: ImitationModel, trainer: PrivateTrainer, config: Config, units: np.ndarray) -> dict:
    batch = trainer.unit.batch(trainer.client.train_segments, units)  # as the trainer batches
    grads, _ = unit_gradients(model, dp_loss_settings(config), batch)
    groups = {"all": list(grads)}
    for name in grads:
        groups.setdefault(name.rsplit(".", 1)[0], []).append(name)

    def unit_norms(names: list[str]) -> torch.Tensor:
        return torch.stack([grads[n].flatten(1).pow(2).sum(1) for n in names]).sum(0).sqrt()

    clip = config.dp.max_grad_norm
    scale = torch.clamp(clip / unit_norms(groups["all"]), max=1.0)
    result = {}
    for group, names in groups.items():
        clipped_mean = torch.cat([(grads[n].flatten(1) * scale[:, None]).sum(0) for n in names]) / len(units)
        result[group] = {
            "median_unit_norm": round(float(unit_norms(names).median()), 3),
            "signal": round(float(clipped_mean.norm()), 4),
            "noise": round(trainer.engine.noise_multiplier * clip * clipped_mean.numel() ** 0.5 / len(units), 4),
            "parameters": clipped_mean.numel(),
        }
    return result


def measure(activation: str, rounds: int) -> dict:
    config = override(Config(), {"dp.epsilon": 8.0, "dp.activation": activation})
    federation = build_federation(config)
    client = federation.clients[0]
    trainer = PrivateTrainer(client, config)
    units = np.random.default_rng(0).choice(
        client.train_segments.n_trajectories, round(config.dp.expected_batch_units), replace=False
    )
    result = {"before_training": gradient_signal(federation.model, trainer, config, units)}
    shared = federation.server.shared
    for round_index in range(rounds):
        update = trainer.local_update(federation.model, shared, round_index)
        if update is None:
            raise RuntimeError(f"the budget guard refused planned round {round_index}")
        shared, client.prototypes = update.shared, update.prototypes
    result[f"after_{rounds}_rounds"] = gradient_signal(federation.model, trainer, config, units)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--activations", nargs="+", default=["relu", "tanh"], choices=["relu", "tanh"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(json.dumps({a: measure(a, args.rounds) for a in args.activations}, indent=2))


if __name__ == "__main__":
    main()
