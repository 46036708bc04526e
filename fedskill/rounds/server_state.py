"""The server's state between rounds, built from sums only: what its checkpoint holds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ServerState:
    rounds_done: int
    shared: np.ndarray  # flat encoder + policy weights W^g
    centroids: np.ndarray | None  # (K, h): last alignment's centroids, or the averaged prototypes; None: no prototypes
