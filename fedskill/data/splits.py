"""Splits and client partitions by trajectory: a trajectory (one patient stay) is never divided.

None of them depends on the order of the input list, only on the trajectories (their ids,
and for the label-skewed partition their actions) and the seed, so the same data always
splits the same way.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fedskill.data.types import Trajectory


def _by_id(trajectories: Sequence[Trajectory]) -> list[Trajectory]:
    by_id = sorted(trajectories, key=lambda t: t.id)
    if len({t.id for t in by_id}) != len(by_id):
        raise ValueError("trajectory ids must be unique")
    return by_id


def _shuffled(trajectories: Sequence[Trajectory], seed: int) -> list[Trajectory]:
    by_id = _by_id(trajectories)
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


# --- label-skewed (non-IID) partitions ------------------------------------------------------


def mean_action_label(trajectory: Trajectory) -> int:
    """The label a trajectory is binned by in :func:`dirichlet_partition`: its mean action
    rounded to the nearest action id, halves up (2.5 -> 3, where numpy.rint gives 2): ``floor(mean + 0.5)``."""
    return int(np.floor(trajectory.actions.mean() + 0.5))


def action_share(trajectories: Sequence[Trajectory], n_actions: int) -> list[float]:
    """The share of the trajectories' steps that take each action, for action ids 0..n_actions-1."""
    counts = np.bincount(np.concatenate([t.actions for t in trajectories]), minlength=n_actions)
    return (counts / counts.sum()).tolist()


MAX_DIRICHLET_DRAWS = 100  # draws tried before giving up on a partition with no empty client


class NoPartitionFound(ValueError):
    """No draw of :func:`dirichlet_partition` left every client a trajectory of every part."""


def _by_label(trajectories: Sequence[Trajectory]) -> dict[int, list[Trajectory]]:
    """The trajectories binned by :func:`mean_action_label`, each bin sorted by id."""
    bins: dict[int, list[Trajectory]] = {}
    for trajectory in _by_id(trajectories):
        bins.setdefault(mean_action_label(trajectory), []).append(trajectory)
    return bins


def dirichlet_partition(
    parts: Sequence[Sequence[Trajectory]], n_clients: int, alpha: float, seed: int = 0
) -> list[list[list[Trajectory]]]:
    """Label-skewed partition of each of ``parts`` among ``n_clients``: ``result[part][client]``,
    each sorted by id.

    The standard Dirichlet label skew (Hsu et al. 2019; Li et al.'s NIID-Bench, 2022), on the
    FedSkill paper's label: every trajectory is binned by its mean action rounded to the
    nearest action (:func:`mean_action_label`); for each bin, client shares
    p ~ Dirichlet(alpha, ..., alpha) are drawn and the bin's trajectories, shuffled, are dealt
    in those shares (client i gets the i-th slice, at the rounded cumulative bounds of p,
    so the slices add up to the bin). Small alpha concentrates each bin on few clients; large
    alpha approaches an equal share of every bin. Clients thus differ in action mix and size.

    Every part (the training and the test part) is dealt with the same shares per bin, so each
    client's test set is drawn like its training set. A draw that leaves a client without a
    trajectory of some part is discarded and the next one tried, up to
    :data:`MAX_DIRICHLET_DRAWS`; draw d uses ``numpy.random.default_rng((seed, d))``. The
    result depends only on the trajectories (not their order), ``alpha`` and ``seed``.
    """
    if not alpha > 0:
        raise ValueError(f"alpha must be positive, got {alpha}")
    if n_clients < 1:
        raise ValueError(f"n_clients must be at least 1, got {n_clients}")
    if any(len(part) < n_clients for part in parts):
        raise ValueError(f"every part needs at least n_clients = {n_clients} trajectories")
    binned = [_by_label(part) for part in parts]
    labels = sorted(set().union(*binned))
    for draw in range(MAX_DIRICHLET_DRAWS):
        rng = np.random.default_rng((seed, draw))
        dealt: list[list[list[Trajectory]]] = [[[] for _ in range(n_clients)] for _ in parts]
        for label in labels:
            shares = rng.dirichlet(np.full(n_clients, alpha))
            for bins, clients in zip(binned, dealt):
                members = bins.get(label, [])
                order = rng.permutation(len(members))
                bounds = np.rint(np.cumsum(shares) * len(members)).astype(int)
                for client, lo, hi in zip(clients, np.concatenate([[0], bounds[:-1]]), bounds):
                    client.extend(members[i] for i in order[lo:hi])
        if all(all(clients) for clients in dealt):
            return [[sorted(client, key=lambda t: t.id) for client in clients] for clients in dealt]
    raise NoPartitionFound(
        f"none of {MAX_DIRICHLET_DRAWS} draws of Dirichlet({alpha:g}) shares over {n_clients} clients "
        "left every client a trajectory of every part"
    )
