"""Splits and client partitions by trajectory: a trajectory (one patient stay) is never divided.

Both functions depend only on the set of trajectory ids and the seed, not on the order of the
input list, so the same data always splits the same way.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fedskill.data.types import Trajectory


def _shuffled(trajectories: Sequence[Trajectory], seed: int) -> list[Trajectory]:
    by_id = sorted(trajectories, key=lambda t: t.id)
    if len({t.id for t in by_id}) != len(by_id):
        raise ValueError("trajectory ids must be unique")
    order = np.random.default_rng(seed).permutation(len(by_id))
    return [by_id[i] for i in order]


SPLIT_FRACTIONS = (0.6, 0.2, 0.2)  # train, validation, test


def split_trajectories(
    trajectories: Sequence[Trajectory],
    fractions: Sequence[float] = SPLIT_FRACTIONS,
    seed: int = 0,
) -> tuple[list[Trajectory], ...]:
    """Random split into parts of the given fractions (e.g. train/val/test), each sorted by id.

    Part sizes are rounded cumulatively, so they always add up to the number of trajectories.
    """
    shares = np.asarray(fractions, dtype=float)
    if (shares <= 0).any() or not np.isclose(shares.sum(), 1.0):
        raise ValueError(f"fractions must be positive and sum to 1, got {shares.tolist()}")
    shuffled = _shuffled(trajectories, seed)
    bounds = np.rint(np.cumsum(shares) * len(shuffled)).astype(int)
    starts = np.concatenate([[0], bounds[:-1]])
    return tuple(sorted(shuffled[lo:hi], key=lambda t: t.id) for lo, hi in zip(starts, bounds))


def partition(trajectories: Sequence[Trajectory], n_clients: int, seed: int = 0) -> list[list[Trajectory]]:
    """Random partition into ``n_clients`` parts whose sizes differ by at most one, sorted by id."""
    if not 1 <= n_clients <= len(trajectories):
        raise ValueError(f"n_clients must be in 1..{len(trajectories)}, got {n_clients}")
    shuffled = _shuffled(trajectories, seed)
    return [sorted(part, key=lambda t: t.id) for part in (shuffled[i::n_clients] for i in range(n_clients))]
