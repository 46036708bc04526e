"""Data types shared by every data source: one expert demonstration and its segments."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Trajectory:
    """One expert demonstration (one patient stay in the clinical setting; the DP privacy unit).

    ``states[t]`` is the state in which ``actions[t]`` was taken, for t = 0..T-1; the state
    reached after the last action is not included (no action is taken there).
    ``style`` is the latent expert mode that generated the trajectory. It exists only for
    synthetic data, is never given to a model, and is used only by the oracle reference.
    """

    id: int
    states: np.ndarray  # (T, d) float32
    actions: np.ndarray  # (T,) int64
    style: int | None = None

    def __post_init__(self) -> None:
        if self.states.ndim != 2 or self.actions.ndim != 1:
            raise ValueError("states must be (T, d) and actions (T,)")
        if len(self.states) != len(self.actions) or len(self.actions) == 0:
            raise ValueError(f"trajectory {self.id}: {len(self.states)} states but {len(self.actions)} actions")

    def __len__(self) -> int:
        return len(self.actions)
