"""The label-skewed (Dirichlet) partition of fedskill.data.splits, and its helpers.

The random split and the equal partition are tested with the grid-world data
(tests/fedskill/test_gridworld.py)."""

import numpy as np
import pytest

from fedskill.data.splits import (
    MAX_DIRICHLET_DRAWS,
    NoPartitionFound,
    action_share,
    dirichlet_partition,
    mean_action_label,
)
from fedskill.data.types import Trajectory

N_LABELS = 5


def _trajectory(trajectory_id: int, actions: list[int]) -> Trajectory:
    return Trajectory(trajectory_id, np.zeros((len(actions), 1), np.float32), np.array(actions, np.int64))


def _pool(per_label: int, first_id: int = 0) -> list[Trajectory]:
    """``per_label`` trajectories of each action 0..4, every step the same action."""
    return [
        _trajectory(first_id + label * per_label + i, [label] * 3)
        for label in range(N_LABELS)
        for i in range(per_label)
    ]


TRAIN, TEST = _pool(120), _pool(40, first_id=1000)


def _ids(result: list[list[list[Trajectory]]]) -> list[list[list[int]]]:
    return [[[t.id for t in client] for client in part] for part in result]


def _label_share(trajectories: list[Trajectory]) -> np.ndarray:
    return np.bincount([mean_action_label(t) for t in trajectories], minlength=N_LABELS) / len(trajectories)


def _mean_skew(clients: list[list[Trajectory]]) -> float:
    """Mean over clients of the total-variation distance between the client's share of each
    label and the pooled share."""
    pooled = _label_share([t for client in clients for t in client])
    return float(np.mean([0.5 * np.abs(_label_share(client) - pooled).sum() for client in clients]))


def test_the_label_is_the_mean_action_rounded_half_up():
    labels = [mean_action_label(_trajectory(0, actions)) for actions in ([0, 0, 1], [0, 1, 1], [2, 3], [3, 4])]
    assert labels == [0, 1, 3, 4]  # 2.5 -> 3, not numpy's half-to-even 2


def test_the_action_share_is_the_share_of_steps():
    share = action_share([_trajectory(0, [0, 2, 2]), _trajectory(1, [2])], n_actions=4)
    assert share == [0.25, 0.0, 0.75, 0.0]


@pytest.mark.parametrize("alpha", [0.05, 0.4, 1000.0])
def test_every_trajectory_of_every_part_goes_to_exactly_one_client(alpha):
    result = dirichlet_partition([TRAIN, TEST], n_clients=3, alpha=alpha, seed=0)
    for part, clients in zip((TRAIN, TEST), _ids(result)):
        assert len(clients) == 3 and all(clients)  # no client empty
        assert sorted(i for client in clients for i in client) == sorted(t.id for t in part)
        assert all(client == sorted(client) for client in clients)


def test_it_is_deterministic_in_the_seed_and_independent_of_input_order():
    first = _ids(dirichlet_partition([TRAIN, TEST], 3, 0.4, seed=7))
    assert _ids(dirichlet_partition([TRAIN[::-1], TEST[::-1]], 3, 0.4, seed=7)) == first
    assert _ids(dirichlet_partition([TRAIN, TEST], 3, 0.4, seed=8)) != first


def test_small_alpha_skews_the_clients_and_large_alpha_makes_them_alike():
    skews = {
        alpha: [_mean_skew(dirichlet_partition([TRAIN], 3, alpha, seed)[0]) for seed in range(5)]
        for alpha in (0.05, 1000.0)
    }
    # Measured: 0.55-0.65 for alpha 0.05 and 0.005-0.013 for alpha 1000.
    assert min(skews[0.05]) > 0.4
    assert max(skews[1000.0]) < 0.05
    sizes = [len(client) for client in dirichlet_partition([TRAIN], 3, 1000.0, seed=0)[0]]
    assert max(sizes) - min(sizes) < 0.1 * len(TRAIN) / 3


def test_each_part_is_dealt_in_the_same_shares_of_each_label():
    train_clients, test_clients = dirichlet_partition([TRAIN, TEST], 3, 0.4, seed=3)
    for train_client, test_client in zip(train_clients, test_clients):
        for label in range(N_LABELS):
            # Each client's count in a bin of n is its share of n rounded: within 1/n of the share.
            in_train = sum(mean_action_label(t) == label for t in train_client) / 120
            in_test = sum(mean_action_label(t) == label for t in test_client) / 40
            assert abs(in_train - in_test) <= 1 / 120 + 1 / 40


def test_a_draw_that_empties_a_client_is_replaced_by_the_next():
    """A test part of exactly one trajectory per client: most draws leave a client without
    one, and the partition still gives each client one."""
    tiny_test = [_trajectory(2000 + i, [i]) for i in range(3)]
    for seed in range(20):
        _train, test_clients = dirichlet_partition([TRAIN, tiny_test], 3, 0.4, seed)
        assert sorted(len(client) for client in test_clients) == [1, 1, 1]


def test_no_draw_that_leaves_every_client_a_trajectory_is_an_error():
    # One label and a tiny alpha: every draw gives (nearly) the whole bin to one client.
    one_label = [_trajectory(i, [0, 0]) for i in range(20)]
    with pytest.raises(NoPartitionFound, match=f"none of {MAX_DIRICHLET_DRAWS} draws of Dirichlet"):
        dirichlet_partition([one_label], 3, 1e-3, seed=0)


@pytest.mark.parametrize(
    "parts, n_clients, alpha, message",
    [
        ([TRAIN], 3, 0.0, "alpha must be positive"),
        ([TRAIN], 0, 0.4, "n_clients must be at least 1"),
        ([TRAIN, TEST[:2]], 3, 0.4, "every part needs at least n_clients = 3 trajectories"),
        ([TRAIN + TRAIN[:1]], 3, 0.4, "trajectory ids must be unique"),
    ],
)
def test_bad_arguments_are_refused(parts, n_clients, alpha, message):
    with pytest.raises(ValueError, match=message):
        dirichlet_partition(parts, n_clients, alpha)
