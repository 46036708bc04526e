"""What a site's local training produces: numpy only, so that the round core's uploads
(``fedskill.rounds.pending``) and a deployment's protocol stages never import torch."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LocalUpdate:
    shared: np.ndarray  # flat encoder + policy weights after training
    prototypes: np.ndarray | None  # (k, h) after training; None: the model has none
