"""The model's input at each step: the last m states, zero-padded before the trajectory start."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fedskill.data.types import Trajectory


def step_windows(states: np.ndarray, m: int) -> np.ndarray:
    """Windows (T, m, d) for every step of one trajectory's states (T, d).

    Row j of window t is ``states[t - m + 1 + j]``, or zeros where that index is negative, so
    the last row of window t is always ``states[t]``. The model, the segmenter and the
    window-Bayes reference all build their windows here, so they see exactly the same input.
    """
    if m < 1:
        raise ValueError(f"window length m must be >= 1, got {m}")
    states = np.asarray(states)
    if states.ndim != 2:
        raise ValueError(f"states must be (T, d), got shape {states.shape}")
    padded = np.concatenate([np.zeros((m - 1, states.shape[1]), dtype=states.dtype), states])
    rows = np.arange(len(states))[:, None] + np.arange(m)[None, :]
    return padded[rows]


def stacked_windows(trajectories: Sequence[Trajectory], m: int) -> np.ndarray:
    """Windows (N, m, d) of every step of the trajectories, concatenated in order."""
    return np.concatenate([step_windows(t.states, m) for t in trajectories])


def scored_steps(trajectories: Sequence[Trajectory], m: int) -> tuple[np.ndarray, np.ndarray]:
    """What a model is scored on: the windows of every step (``stacked_windows``) and the
    actions taken at those steps, in the same order."""
    return stacked_windows(trajectories, m), np.concatenate([t.actions for t in trajectories])
