"""Segmentation (paper 3.1.2): non-overlapping segments of length m, windows zero-padded at
the start of a trajectory, and batches shaped by privacy unit."""

import numpy as np
import torch

from fedskill.data.segments import segment_batch, segment_trajectories, trajectory_batch
from fedskill.data.types import Trajectory


def _trajectory(i: int, length: int) -> Trajectory:
    states = (np.arange(length * 2, dtype=np.float32).reshape(length, 2) + 1) * (i + 1)
    return Trajectory(id=i, states=states, actions=np.arange(length) % 4)


def test_segments_are_non_overlapping_with_a_short_last_one():
    segments = segment_trajectories([_trajectory(0, 7), _trajectory(1, 3)], m=3)
    # 7 steps -> segments [0,1,2], [3,4,5], [6]; 3 steps -> [0,1,2].
    assert segments.n_segments == 4
    np.testing.assert_array_equal(segments.unit_offsets, [0, 3, 4])
    np.testing.assert_array_equal(segments.step_mask.sum(1), [3, 3, 1, 3])
    np.testing.assert_array_equal(segments.actions[1], [3, 0, 1])
    np.testing.assert_array_equal(segments.actions[2], [2, 0, 0])  # padding action 0, masked


def test_each_step_window_is_the_last_m_states_zero_padded_at_the_start():
    trajectory = _trajectory(0, 7)
    segments = segment_trajectories([trajectory], m=3)
    s = trajectory.states
    # First step of the first segment: two padding rows, then s_0.
    np.testing.assert_array_equal(segments.windows[0, 0], [[0, 0], [0, 0], s[0]])
    np.testing.assert_array_equal(segments.windows[0, 1], [[0, 0], s[0], s[1]])
    # First step of the second segment reaches back into the first: s_1, s_2, s_3.
    np.testing.assert_array_equal(segments.windows[1, 0], s[1:4])
    # The short last segment's only real step is s_6 with its own history.
    np.testing.assert_array_equal(segments.windows[2, 0], s[4:7])


def test_trajectory_batches_hold_all_segments_of_a_unit_and_pad_the_rest():
    segments = segment_trajectories([_trajectory(0, 7), _trajectory(1, 3)], m=3)
    batch = trajectory_batch(segments, np.array([1, 0]))
    assert tuple(batch.windows.shape) == (2, 3, 3, 3, 2)  # 2 units, up to 3 segments
    np.testing.assert_array_equal(batch.segment_mask.numpy(), [[True, False, False], [True, True, True]])
    np.testing.assert_array_equal(batch.windows[0, 0].numpy(), segments.windows[3])
    assert float(batch.windows[0, 1:].abs().sum()) == 0.0  # padding slots are empty
    np.testing.assert_array_equal(batch.last_step.numpy(), [[2, 0, 0], [2, 2, 0]])


def test_a_trajectory_longer_than_a_row_continues_in_extra_rows():
    # Segments per trajectory: 3 (7 steps), 1 (3 steps), 5 (13 steps); rows of 2 slots.
    segments = segment_trajectories([_trajectory(0, 7), _trajectory(1, 3), _trajectory(2, 13)], m=3)
    batch = trajectory_batch(segments, np.array([2, 1, 0]), row_width=2)
    # Rows 0-2 start units 0-2; unit 0 (5 segments) continues in rows 3 and 4, unit 2 in row 5.
    assert batch.n_units == 3 and batch.continues.tolist() == [0, 0, 2]
    assert tuple(batch.windows.shape) == (6, 2, 3, 3, 2)
    np.testing.assert_array_equal(batch.segment_mask.numpy(), [[1, 1], [1, 0], [1, 1], [1, 1], [1, 0], [1, 0]])
    first = segments.unit_offsets[2]
    for row, segment in [(0, first), (3, first + 2), (4, first + 4), (5, segments.unit_offsets[0] + 2)]:
        np.testing.assert_array_equal(batch.windows[row, 0].numpy(), segments.windows[segment])
    # Per-unit values: sums, and minima, over each unit's rows.
    per_row = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert batch.per_unit(per_row).tolist() == [10.0, 2.0, 9.0]
    assert batch.per_unit(-per_row, "amin").tolist() == [-5.0, -2.0, -6.0]


def test_without_a_row_width_every_unit_has_one_row():
    segments = segment_trajectories([_trajectory(0, 7), _trajectory(1, 3), _trajectory(2, 13)], m=3)
    batch = trajectory_batch(segments, np.array([2, 1, 0]))
    assert batch.n_units == 3 and len(batch.continues) == 0 and batch.windows.shape[1] == 5
    assert segments.typical_row_width == 5  # the 90th percentile of lengths 3, 1, 5


def test_the_typical_row_width_is_the_90th_percentile_not_the_longest():
    # 19 trajectories of 2 segments and one of 5: rows of 2, the long one continues.
    segments = segment_trajectories([_trajectory(i, 6) for i in range(19)] + [_trajectory(19, 13)], m=3)
    assert segments.typical_row_width == 2
    batch = trajectory_batch(segments, np.arange(20), segments.typical_row_width)
    assert batch.windows.shape[1] == 2 and batch.continues.tolist() == [19, 19]


def test_segment_batches_are_units_of_one_segment():
    segments = segment_trajectories([_trajectory(0, 7)], m=3)
    batch = segment_batch(segments, np.array([2, 0]))
    assert tuple(batch.windows.shape) == (2, 1, 3, 3, 2)
    np.testing.assert_array_equal(batch.last_step.numpy(), [[0], [2]])
