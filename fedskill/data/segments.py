"""Cut trajectories into the paper's non-overlapping segments and batch them by privacy unit.

Section 3.1.2: each trajectory is cut into non-overlapping segments of length m (the last
one may be shorter). Every step t of a segment comes with its window s_{t-m+1..t}, zero
padded before the start of the trajectory. L_im uses every step; L_c and L_e use the
representation of each segment's last step.

Batches are shaped by privacy unit, ``(R, S, m, m, d)``: a row of up to S segments per
unit (U units), and for a unit longer than a row, extra rows after the first U. With the
unit "segment" S is 1; with the unit "trajectory" a unit holds all the segments of one
trajectory, so that each unit's rows are what DP-SGD clips per sample. The model and the
losses accept any leading shape, so one code path serves both.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Iterator, Sequence

import numpy as np
import torch

from fedskill.data.types import DIED, Trajectory
from fedskill.data.windows import step_windows
from privacy.dp.grad_sample import rows_to_units


@dataclass(frozen=True)
class SegmentSet:
    """All segments of a list of trajectories, in trajectory order."""

    windows: np.ndarray  # (N, m, m, d) float32: per segment, per step, its window
    actions: np.ndarray  # (N, m) int64, 0 where the step is padding
    step_mask: np.ndarray  # (N, m) bool, False for steps past a short last segment
    unit_offsets: np.ndarray  # (n_trajectories + 1,) segments of trajectory j: [o[j], o[j+1])
    negative: np.ndarray  # (N,) bool: the segment's trajectory is a negative one (outcome DIED)

    @property
    def n_segments(self) -> int:
        return len(self.windows)

    @property
    def n_trajectories(self) -> int:
        return len(self.unit_offsets) - 1

    @cached_property  # read on every DP-SGD step; the segments never change
    def typical_row_width(self) -> int:
        """Segments per row for DP trajectory batches: the 90th percentile of the
        trajectory lengths, so that nine in ten trajectories fit in one row and the rest
        continue."""
        return max(int(np.percentile(np.diff(self.unit_offsets), 90, method="higher")), 1)


@dataclass(frozen=True)
class UnitBatch:
    """A batch of privacy units, as tensors: a row of S segment slots per unit.

    A unit longer than a row continues in extra rows after the first U: row U + e
    continues unit ``continues[e]``. This lets ``trajectory_batch`` make rows as wide as a
    typical trajectory instead of the longest one in the batch, so that a rare long
    trajectory does not pad every row. ``per_unit`` turns per-row values into per-unit ones.
    """

    windows: torch.Tensor  # (R, S, m, m, d), R = U + len(continues) rows
    actions: torch.Tensor  # (R, S, m) long
    step_mask: torch.Tensor  # (R, S, m) bool
    continues: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))  # (R - U,)
    negative: torch.Tensor | None = None  # (R, S) bool: the slot's segment is of a negative trajectory

    @property
    def n_units(self) -> int:
        return len(self.windows) - len(self.continues)

    @property
    def segment_mask(self) -> torch.Tensor:  # (R, S): which segment slots hold a segment
        return self.step_mask[..., 0]

    @property
    def last_step(self) -> torch.Tensor:  # (R, S): index of each segment's last real step
        return (self.step_mask.sum(-1) - 1).clamp(min=0)

    def per_unit(self, values: torch.Tensor, reduce: str = "sum") -> torch.Tensor:
        """Per-row values (R, ...) as per-unit values (U, ...): summed, or with
        ``reduce="amin"`` the minimum, over each unit's rows."""
        return rows_to_units(values, self.continues, reduce)


def segment_trajectories(trajectories: Sequence[Trajectory], m: int) -> SegmentSet:
    """Cut every trajectory into ceil(T / m) non-overlapping segments of length m."""
    if m < 1:
        raise ValueError(f"segment length must be at least 1, got {m}")
    if not trajectories:
        raise ValueError("no trajectories to segment")
    windows, actions, masks, counts, negative = [], [], [], [], []
    for trajectory in trajectories:
        n_steps = len(trajectory)
        n_segments = -(-n_steps // m)
        padded = n_segments * m
        w = np.zeros((padded, m, trajectory.states.shape[1]), dtype=np.float32)
        w[:n_steps] = step_windows(trajectory.states, m)
        a = np.zeros(padded, dtype=np.int64)
        a[:n_steps] = trajectory.actions
        mask = np.arange(padded) < n_steps
        windows.append(w.reshape(n_segments, m, m, -1))
        actions.append(a.reshape(n_segments, m))
        masks.append(mask.reshape(n_segments, m))
        counts.append(n_segments)
        negative.append(np.full(n_segments, trajectory.outcome == DIED))
    return SegmentSet(
        windows=np.concatenate(windows),
        actions=np.concatenate(actions),
        step_mask=np.concatenate(masks),
        unit_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        negative=np.concatenate(negative),
    )


def segment_batch(segments: SegmentSet, index: np.ndarray) -> UnitBatch:
    """Segments ``index`` as a batch of units of one segment each (S = 1)."""
    return UnitBatch(
        windows=torch.from_numpy(segments.windows[index][:, None]),
        actions=torch.from_numpy(segments.actions[index][:, None]),
        step_mask=torch.from_numpy(segments.step_mask[index][:, None]),
        negative=torch.from_numpy(segments.negative[index][:, None]),
    )


def trajectory_batch(segments: SegmentSet, trajectories: np.ndarray, row_width: int | None = None) -> UnitBatch:
    """Trajectories ``trajectories`` as a batch of units, each holding all its segments.

    Rows hold ``row_width`` segment slots (by default as many as the longest trajectory
    in the batch has segments, so one row per unit); a longer trajectory continues in
    extra rows (``UnitBatch.continues``)."""
    starts = segments.unit_offsets[trajectories]
    lengths = segments.unit_offsets[trajectories + 1] - starts
    longest = max(int(lengths.max()), 1) if len(trajectories) else 1
    width = longest if row_width is None else min(row_width, longest)
    rows = -(-lengths // width)  # every trajectory has at least one segment
    n_units = len(trajectories)
    continues = np.repeat(np.arange(n_units), rows - 1)
    # Each extra row's place among its unit's rows: 1, 2, ... for every unit.
    first_extra = np.repeat(np.cumsum(rows - 1) - (rows - 1), rows - 1)
    row_unit = np.concatenate([np.arange(n_units), continues])
    row_part = np.concatenate([np.zeros(n_units, dtype=np.int64), np.arange(len(continues)) - first_extra + 1])
    position = row_part[:, None] * width + np.arange(width)[None, :]  # each slot's segment within its unit
    present = position < lengths[row_unit][:, None]
    slots = np.where(present, starts[row_unit][:, None] + position, 0)
    step_mask = segments.step_mask[slots] & present[..., None]
    return UnitBatch(
        windows=torch.from_numpy(segments.windows[slots] * present[..., None, None, None]),
        actions=torch.from_numpy(segments.actions[slots] * present[..., None]),
        step_mask=torch.from_numpy(step_mask),
        continues=torch.from_numpy(continues.astype(np.int64)),
        negative=torch.from_numpy(segments.negative[slots] & present),
    )


def shuffled_segment_batches(segments: SegmentSet, batch_size: int, rng: np.random.Generator) -> Iterator[UnitBatch]:
    """One epoch of the paper's training: shuffled batches of ``batch_size`` segments."""
    order = rng.permutation(segments.n_segments)
    for start in range(0, len(order), batch_size):
        yield segment_batch(segments, order[start : start + batch_size])
