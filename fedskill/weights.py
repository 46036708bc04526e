"""The split of the model into what is averaged (encoder, policy) and what is not (prototypes).

Weights travel as one flat float64 vector in a fixed parameter order: that is the form
secure aggregation sums.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


def shared_parameters(model: nn.Module) -> list[nn.Parameter]:
    """Encoder and policy parameters, in a fixed order; FedAvg/FedProx average these."""
    return [p for name, p in model.named_parameters() if not name.startswith("prototype_layer.")]


def get_shared_vector(model: nn.Module) -> np.ndarray:
    return torch.cat([p.detach().flatten() for p in shared_parameters(model)]).double().numpy()


def set_shared_vector(model: nn.Module, vector: np.ndarray) -> None:
    params = shared_parameters(model)
    expected = sum(p.numel() for p in params)
    if vector.shape != (expected,):
        raise ValueError(f"shared weight vector has shape {vector.shape}, expected ({expected},)")
    with torch.no_grad():
        offset = 0
        for p in params:
            p.copy_(torch.from_numpy(vector[offset : offset + p.numel()]).view_as(p))
            offset += p.numel()
