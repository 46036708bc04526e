"""The four-rooms world, the multi-modal expert, the generator and the trajectory splits."""

from __future__ import annotations

import numpy as np
import pytest

from fedskill.data.gridworld import (
    DEFAULT_EXPLORATION,
    MAX_STEPS,
    N_STYLES,
    Expert,
    FourRooms,
    generate_gridworld,
    style_name,
)
from fedskill.data.splits import partition, split_trajectories

UP, DOWN, LEFT, RIGHT = range(4)
OPPOSITE_ROOM = {"NW": "SE", "SE": "NW"}


@pytest.fixture(scope="module")
def expert() -> Expert:
    return Expert()


@pytest.fixture(scope="module")
def default_data() -> list:
    return generate_gridworld()  # its wall time is measured by benchmarks/gridworld.py


def cell(world: FourRooms, row: int, col: int) -> int:
    return int(world.index[row, col])


def test_layout_rooms_and_hallways(expert: Expert) -> None:
    w = expert.world
    assert w.n_cells == 104
    assert {name: len(cells) for name, cells in w.room_cells.items()} == {
        "NW": 25,
        "NE": 30,
        "SW": 25,
        "SE": 20,
    }
    hallways = {tuple(sorted(rooms)): tuple(w.cells[c]) for rooms, c in w.hallways.items()}
    assert hallways == {
        ("NE", "NW"): (3, 6),
        ("NW", "SW"): (6, 2),
        ("NE", "SE"): (7, 9),
        ("SE", "SW"): (10, 6),
    }
    assert all(w.room_of[c] is None for c in w.hallway_cells)


def test_moves_bump_into_walls_and_distances_are_shortest_paths(expert: Expert) -> None:
    w = expert.world
    corner = cell(w, 1, 1)
    assert w.next_cell[corner, UP] == corner and w.next_cell[corner, LEFT] == corner
    assert w.next_cell[corner, DOWN] == cell(w, 2, 1)
    assert w.next_cell[corner, RIGHT] == cell(w, 1, 2)
    hallway = cell(w, 3, 6)
    assert w.next_cell[hallway, UP] == hallway and w.next_cell[hallway, DOWN] == hallway
    assert w.distance[cell(w, 3, 5), cell(w, 3, 7)] == 2
    assert w.distance[corner, cell(w, 11, 11)] == 20  # 7 + 7 + 6 via NE, 6 + 8 + 6 via SW
    assert (w.distance == w.distance.T).all()


def test_features_round_trip_and_padding_is_not_a_state(expert: Expert) -> None:
    w = expert.world
    positions, targets = np.arange(w.n_cells), np.roll(np.arange(w.n_cells), 7)
    states = w.features(positions, targets)
    assert states.dtype == np.float32 and states.min() >= 0 and states.max() <= 1
    decoded = w.decode(states)
    assert (decoded[0] == positions).all() and (decoded[1] == targets).all()
    with pytest.raises(ValueError):
        w.decode(np.zeros((1, 4), dtype=np.float32))


def test_policy_is_expert_move_plus_uniform_exploration(expert: Expert) -> None:
    eps = DEFAULT_EXPLORATION
    rows = expert.policy.reshape(-1, 4)
    assert np.allclose(rows.sum(axis=1), 1.0)
    assert np.allclose(rows.max(axis=1), 1 - eps + eps / 4)
    assert np.allclose(np.sort(rows, axis=1)[:, :3], eps / 4)
    assert np.allclose(expert.transition.sum(axis=-1), 1.0)


def test_transitions_add_up_actions_that_bump_into_the_same_cell(expert: Expert) -> None:
    w, eps = expert.world, DEFAULT_EXPLORATION
    corner, target = cell(w, 1, 1), cell(w, 11, 11)
    slot = expert.target_slot[target]
    for style in range(N_STYLES):
        # The expert itself never bumps, so staying put is exploration into one of two walls.
        assert expert.transition[style, slot, corner, corner] == pytest.approx(2 * eps / 4)


def test_expert_is_multimodal() -> None:
    """Same state, four styles, three different moves: the modes FedSkill should discover."""
    expert = Expert()
    w = expert.world
    slot = expert.target_slot[cell(w, 11, 11)]
    actions = [int(expert.action[style, slot, cell(w, 1, 4)]) for style in range(N_STYLES)]
    # To (3,6) for NE: down or right; to (6,2) for SW: down or left; the preference picks.
    assert [style_name(s) for s in range(N_STYLES)] == [
        "NE-vertical",
        "NE-horizontal",
        "SW-vertical",
        "SW-horizontal",
    ]
    assert actions == [DOWN, RIGHT, DOWN, LEFT]


def test_noiseless_expert_walks_its_route_by_shortest_legs() -> None:
    """Every start, target and style: start room -> route room -> target room, no detour."""
    expert = Expert(exploration=0.0)
    w = expert.world
    for slot, target in enumerate(expert.targets):
        start_room, target_room = OPPOSITE_ROOM[w.room_of[target]], w.room_of[target]
        for style in range(N_STYLES):
            via = ("NE", "SW")[style // 2]
            legs = [
                w.hallways[frozenset((start_room, via))],
                w.hallways[frozenset((via, target_room))],
            ]
            for start in w.room_cells[start_room]:
                path = [start]
                while path[-1] != target and len(path) <= MAX_STEPS:
                    path.append(w.next_cell[path[-1], expert.action[style, slot, path[-1]]])
                rooms = [w.room_of[c] for c in path if w.room_of[c] is not None]
                visited = [r for i, r in enumerate(rooms) if i == 0 or rooms[i - 1] != r]
                assert visited == [start_room, via, target_room]
                shortest = w.distance[start, legs[0]] + w.distance[legs[0], legs[1]] + w.distance[legs[1], target]
                assert len(path) - 1 == shortest


def test_generation_is_deterministic_and_mixes_styles(default_data) -> None:
    trajectories = default_data
    assert len(trajectories) == 14195
    assert [t.id for t in trajectories] == list(range(14195))
    first, again, other = (generate_gridworld(500, seed=s) for s in (0, 0, 1))
    assert all(
        np.array_equal(a.states, b.states) and np.array_equal(a.actions, b.actions) and a.style == b.style
        for a, b in zip(first, again)
    )
    assert not all(np.array_equal(a.states, b.states) for a, b in zip(first, other))
    share = np.bincount([t.style for t in trajectories], minlength=N_STYLES) / len(trajectories)
    assert np.allclose(share, 1 / N_STYLES, atol=0.02)


def test_trajectories_follow_the_world_and_end_next_to_the_target(default_data, expert) -> None:
    trajectories = default_data
    w = expert.world
    for t in trajectories[:2000]:
        assert t.states.dtype == np.float32 and t.actions.dtype == np.int64
        positions, targets = w.decode(t.states)
        assert (targets == targets[0]).all() and (positions != targets[0]).all()
        assert w.room_of[positions[0]] == OPPOSITE_ROOM[w.room_of[targets[0]]]
        moved = w.next_cell[positions, t.actions]
        assert (moved[:-1] == positions[1:]).all()
        assert moved[-1] == targets[0] or len(t) == MAX_STEPS


def test_exploration_rate_is_as_documented(default_data, expert) -> None:
    trajectories = default_data
    states = np.concatenate([t.states for t in trajectories])
    actions = np.concatenate([t.actions for t in trajectories])
    styles = np.concatenate([np.full(len(t), t.style) for t in trajectories])
    positions, slots = expert.locate(states)
    deviates = (actions != expert.action[styles, slots, positions]).mean()
    # A uniformly random action differs from the expert's three times out of four.
    assert deviates == pytest.approx(0.75 * DEFAULT_EXPLORATION, abs=0.003)


def test_split_is_6_2_2_disjoint_and_independent_of_input_order(default_data) -> None:
    trajectories = default_data
    train, val, test = split_trajectories(trajectories, seed=0)
    assert (len(train), len(val), len(test)) == (8517, 2839, 2839)
    ids = [[t.id for t in part] for part in (train, val, test)]
    assert sorted(sum(ids, [])) == list(range(14195))  # disjoint and complete
    assert [[t.id for t in part] for part in split_trajectories(trajectories[::-1], seed=0)] == ids
    assert [t.id for t in split_trajectories(trajectories, seed=1)[2]] != [t.id for t in test]
    with pytest.raises(ValueError):
        split_trajectories(trajectories, fractions=(0.5, 0.2, 0.2))


def test_partition_is_equal_and_disjoint(default_data) -> None:
    trajectories = default_data
    train = split_trajectories(trajectories, seed=0)[0]
    clients = partition(train, n_clients=3, seed=0)
    assert [len(c) for c in clients] == [2839, 2839, 2839]
    assert sorted(t.id for c in clients for t in c) == sorted(t.id for t in train)
    assert sorted(len(c) for c in partition(train[:10], 3, seed=0)) == [3, 3, 4]
    with pytest.raises(ValueError):
        partition(train, n_clients=0)
