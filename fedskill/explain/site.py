"""What every part of an explanation reads, loaded once from a finished run directory.

Only the site's own data and the public global model are read: the run's configuration
rebuilds the site's trajectories exactly as training split them, the final checkpoint
gives W^g and the site's prototypes, and ``clients/<id>/projection.npz`` says which
training segment each prototype became. The model an explanation shows is the one a site
uses to explain: W^g with the projected prototypes (the metrics' "local" row).

A segment is shown as the window its representation was computed from: the m states up to
its last step (paper section 3.1.2). For every segment but a trajectory's short last one,
that is exactly its own m steps; a short last one reaches back into the segment before it,
and a trajectory shorter than m is padded with zeros before its start (drawn blank).
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from audit.schema import CONFIG_FILE, PROJECTION_FILE, client_file
from fedskill.config import Config, load_config
from fedskill.data.segments import SegmentSet
from fedskill.data.types import SourceMetadata, Trajectory
from fedskill.federation_builder import Federation, build_federation
from fedskill.local_update import SiteData
from fedskill.model import MODEL_KINDS, FedSkillModel
from fedskill.projection import segment_representations
from fedskill.rounds.checkpoints import load_latest_checkpoint
from fedskill.run_dir import RunDirError, finished_rounds
from fedskill.weights import set_shared_vector

PADDING = -1  # the action "taken" at a window row before the trajectory's start
# How closely the recorded projection must match the one recomputed from the final checkpoint.
PROJECTION_TOLERANCE = 1e-6


class ExplainError(RunDirError):
    """A run, client or trajectory that cannot be explained; the CLI prints it, exit code 2."""


def window_actions(segments: SegmentSet, trajectories: list[Trajectory]) -> np.ndarray:
    """(N, m): the action at each row of each segment's last-step window, ``PADDING`` before
    a trajectory's start. The row order is the windows' (``step_windows``)."""
    m = segments.windows.shape[1]
    rows = []
    for j, trajectory in enumerate(trajectories):
        n_segments = segments.unit_offsets[j + 1] - segments.unit_offsets[j]
        last = np.minimum(np.arange(1, n_segments + 1) * m, len(trajectory)) - 1  # each segment's last step
        steps = last[:, None] - (m - 1) + np.arange(m)[None, :]
        rows.append(np.where(steps >= 0, trajectory.actions[np.clip(steps, 0, None)], PADDING))
    return np.concatenate(rows)


def last_step_windows(segments: SegmentSet) -> np.ndarray:
    """(N, m, d): each segment's last-step window, the input of its representation."""
    last = segments.step_mask.sum(1) - 1
    return segments.windows[np.arange(segments.n_segments), last]


@dataclass(frozen=True, eq=False)
class Site:
    """One client of a finished run, as its explanation sees it."""

    run_dir: Path
    config: Config
    metadata: SourceMetadata
    client: SiteData
    model: FedSkillModel  # W^g with the projected prototypes, in evaluation mode
    prototype_segments: np.ndarray  # (k,): the training segment each projected prototype is
    train_representations: np.ndarray  # (N, h): every training segment's representation
    rounds: int  # rounds the run trained

    @property
    def m(self) -> int:
        return self.config.data.segment_length

    @property
    def k(self) -> int:
        return len(self.prototype_segments)

    @property
    def prototypes(self) -> np.ndarray:
        """(k, h): the projected prototypes, each the representation of its segment."""
        return self.train_representations[self.prototype_segments]

    @cached_property
    def nearest_prototype(self) -> np.ndarray:
        """(N,): the projected prototype nearest to each training segment (ties: the lower index)."""
        squared = ((self.train_representations[:, None, :] - self.prototypes[None, :, :]) ** 2).sum(-1)
        return squared.argmin(1)

    @property
    def training_share(self) -> np.ndarray:
        """(k,): the share of training segments nearest to each prototype (``Projection.usage``)."""
        return np.bincount(self.nearest_prototype, minlength=self.k) / len(self.train_representations)

    @cached_property
    def train_windows(self) -> np.ndarray:
        """(N, m, d): each training segment as its representation saw it."""
        return last_step_windows(self.client.train_segments)

    @cached_property
    def train_window_actions(self) -> np.ndarray:
        """(N, m): the actions taken at the rows of ``train_windows``, ``PADDING`` before a start."""
        return window_actions(self.client.train_segments, self.client.train_trajectories)

    @cached_property
    def feature_range(self) -> tuple[np.ndarray, np.ndarray]:
        """Each feature's (min, max) over the site's training states: the min-max scale of
        every heat map, so that one colour means one value on every panel."""
        states = np.concatenate([t.states for t in self.client.train_trajectories])
        return states.min(0), states.max(0)

    def scaled(self, values: np.ndarray) -> np.ndarray:
        """Feature values (..., d) min-max scaled into [0, 1]; a constant feature reads 0.5."""
        low, high = self.feature_range
        span = high - low
        return np.where(span > 0, (values - low) / np.where(span > 0, span, 1.0), 0.5)

    @property
    def evaluated_test_trajectories(self) -> list[Trajectory]:
        """The test trajectories the run's metrics are computed on (``SourceMetadata.evaluated``)."""
        return self.metadata.evaluated(self.client.test_trajectories)

    def trajectory(self, trajectory_id: int) -> tuple[Trajectory, str]:
        """The site's trajectory ``trajectory_id`` and the part it belongs to ("test", ...)."""
        parts = {
            "test": self.client.test_trajectories,
            "training": self.client.train_trajectories,
            "validation": self.client.validation_trajectories,
        }
        for part, trajectories in parts.items():
            for trajectory in trajectories:
                if trajectory.id == trajectory_id:
                    return trajectory, part
        ids = ", ".join(str(t.id) for t in self.client.test_trajectories[:5])
        raise ExplainError(
            f"client {self.client.id} has no trajectory {trajectory_id} (its test trajectories include {ids})"
        )


def _projected_segments(path: Path, relative: str, representations: np.ndarray) -> np.ndarray:
    """The training segment each prototype became, as the run recorded it, checked against
    the representations the final checkpoint gives."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            segments, prototypes = np.asarray(archive["segment_index"]), np.asarray(archive["prototypes"])
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as err:
        raise ExplainError(f"cannot read {relative}: {err}") from None
    if segments.ndim != 1 or not ((0 <= segments) & (segments < len(representations))).all():
        raise ExplainError(f"{relative} names training segments the site does not have")
    if prototypes.shape != (len(segments), representations.shape[1]) or not np.allclose(
        prototypes, representations[segments], atol=PROJECTION_TOLERANCE
    ):
        raise ExplainError(f"{relative} does not match the run's final checkpoint")
    return segments


def fedskill_model(federation: Federation) -> FedSkillModel:
    """The federation's model, which an explanation needs to be FedSkill's (it has prototypes)."""
    if not isinstance(federation.model, FedSkillModel):
        raise ExplainError(f"a {federation.config.model.kind} model has no prototypes to explain")
    return federation.model


def load_site(run_dir: Path, client_id: int) -> Site:
    """The site ``client_id`` of the finished run in ``run_dir``, or :class:`ExplainError`."""
    if not (run_dir / CONFIG_FILE).is_file():
        raise ExplainError(f"{run_dir} is not a run directory (no {CONFIG_FILE})")
    rounds = finished_rounds(run_dir)
    if rounds is None:
        raise ExplainError(f"{run_dir} holds a run that has not finished; explain it once training has ended")
    config = load_config(run_dir / CONFIG_FILE)
    kind = config.model.kind
    if not MODEL_KINDS[kind].has_prototypes:
        raise ExplainError(
            f"{run_dir} holds a model.kind {kind} run: that model has no prototypes, and an explanation "
            "shows a site's projected prototypes (only a fedskill run can be explained)"
        )
    n = config.federation.clients
    if not 0 <= client_id < n:
        raise ExplainError(f"--client {client_id}: the run has clients 0 to {n - 1}")
    relative = client_file(client_id, PROJECTION_FILE)
    if not (run_dir / relative).is_file():
        raise ExplainError(f"{relative} is missing: client {client_id} has no projected prototypes to explain")
    federation = build_federation(config)
    damaged = load_latest_checkpoint(run_dir, federation)
    if damaged or federation.server.rounds_done != rounds:
        raise ExplainError(f"the run's final checkpoint (after round {rounds}) is missing or damaged")
    client = federation.clients[client_id]
    model = fedskill_model(federation)
    set_shared_vector(model, federation.server.shared)
    representations = segment_representations(model, client.train_segments)
    segments = _projected_segments(run_dir / relative, relative, representations)
    return make_site(run_dir, federation, client_id, segments, representations, rounds)


def make_site(
    run_dir: Path,
    federation: Federation,
    client_id: int,
    prototype_segments: np.ndarray,
    representations: np.ndarray,
    rounds: int,
) -> Site:
    """A site from a federation holding W^g: its model gets the prototypes ``prototype_segments``
    (training segments of ``client_id``, whose ``representations`` under W^g are given)."""
    model = fedskill_model(federation)
    set_shared_vector(model, federation.server.shared)
    model.load_prototypes(representations[prototype_segments])
    model.eval()
    config = federation.config
    client = federation.clients[client_id]
    metadata = federation.source.metadata
    return Site(run_dir, config, metadata, client, model, prototype_segments, representations, rounds)
