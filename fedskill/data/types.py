"""Data types shared by every data source: one expert demonstration, what a source says
about its data, and the reference predictors it can compute exactly."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol, get_args

import numpy as np

SURVIVED = 1
DIED = 0


class SourceUnavailable(Exception):
    """A source cannot be read here for a reason outside its settings (a package that is
    not installed); the message says what is missing and how to get it, in one line."""


@dataclass(frozen=True)
class Trajectory:
    """One expert demonstration (one patient stay in the clinical setting; the DP privacy unit).

    ``states[t]`` is the state in which ``actions[t]`` was taken, for t = 0..T-1; the state
    reached after the last action is not included (no action is taken there).
    ``style`` is the latent expert mode that generated the trajectory. It exists only for
    synthetic data, is never given to a model, and is used only by the oracle reference.
    ``outcome`` is the patient's outcome where the source has one: ``SURVIVED`` (1), ``DIED``
    (0), or None (unknown, or a source without outcomes). It is never given to a model; it
    selects the evaluation subset (``SourceMetadata.evaluated``).
    ``site`` is the site (client) that holds the trajectory where the source says so (one
    file per hospital); None: the run partitions the trajectories among its clients.
    """

    id: int
    states: np.ndarray  # (T, d) float32
    actions: np.ndarray  # (T,) int64
    style: int | None = None
    outcome: int | None = None
    site: int | None = None

    def __post_init__(self) -> None:
        if self.states.ndim != 2 or self.actions.ndim != 1:
            raise ValueError("states must be (T, d) and actions (T,)")
        if len(self.states) != len(self.actions) or len(self.actions) == 0:
            raise ValueError(f"trajectory {self.id}: {len(self.states)} states but {len(self.actions)} actions")
        if self.outcome not in (None, SURVIVED, DIED):
            raise ValueError(f"trajectory {self.id}: outcome must be {SURVIVED}, {DIED} or None, got {self.outcome!r}")
        if self.site is not None and self.site < 0:
            raise ValueError(f"trajectory {self.id}: site must be non-negative, got {self.site}")

    def __len__(self) -> int:
        return len(self.actions)


# Which test trajectories the metrics are computed on. The paper evaluates on the positive
# trajectories only where a dataset has negative ones (section 4.1.1: sepsis survivors).
EvaluationSubset = Literal["all", "survivors"]
EVALUATION_SUBSETS: dict[EvaluationSubset, Callable[[Trajectory], bool]] = {
    "all": lambda trajectory: True,
    "survivors": lambda trajectory: trajectory.outcome == SURVIVED,
}


# How an explanation draws a state segment (fedskill.explain): "four_rooms", the states are
# grid-world positions, drawn as a path on the map; "heatmap", any features, steps by features.
SegmentDrawing = Literal["four_rooms", "heatmap"]


@dataclass(frozen=True)
class SourceMetadata:
    """What a source says about its data; the same for every seed."""

    feature_names: tuple[str, ...]  # one per state dimension, in column order
    action_names: tuple[str, ...]  # action id i is action_names[i]
    ordinal_actions: bool  # action ids are ordered levels (doses), not unordered choices
    segment_length: int  # the suggested m (the paper's per-dataset choice)
    evaluation_subset: EvaluationSubset
    segment_drawing: SegmentDrawing = "heatmap"

    def __post_init__(self) -> None:
        if not self.feature_names or not self.action_names:
            raise ValueError("a source needs at least one feature and one action")
        if self.segment_length < 1:
            raise ValueError(f"segment_length must be at least 1, got {self.segment_length}")
        if self.evaluation_subset not in get_args(EvaluationSubset):
            raise ValueError(f"evaluation_subset must be one of {get_args(EvaluationSubset)}")
        if self.segment_drawing not in get_args(SegmentDrawing):
            raise ValueError(f"segment_drawing must be one of {get_args(SegmentDrawing)}")

    @property
    def n_features(self) -> int:
        return len(self.feature_names)

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    def evaluated(self, trajectories: Sequence[Trajectory]) -> list[Trajectory]:
        """The trajectories the metrics are computed on, in the given order."""
        keep = EVALUATION_SUBSETS[self.evaluation_subset]
        return [t for t in trajectories if keep(t)]


class ReferencePredictor(Protocol):
    """A limit learned policies are compared to, computed exactly from what generated the data."""

    @property
    def name(self) -> str: ...  # its row in the metrics table, e.g. "oracle"

    def predict(self, trajectories: Sequence[Trajectory], window_length: int) -> np.ndarray:
        """Action probabilities (N, n_actions), one row per step of the concatenated
        trajectories, in order; ``window_length`` is the m the model sees."""
        ...


# What a source can offer a model beyond its trajectories, declared on its class
# (``DataSource.offers``) so that a configuration is checked against a model kind's needs
# before any data is read: "dynamics", ``SourceData.dynamics`` to play a policy in;
# "negatives", training trajectories whose outcome is ``DIED``.
SourceOffer = Literal["dynamics", "negatives"]


class Dynamics(Protocol):
    """A source's world, for the adversarial baselines (``fedskill.gail_acil``) to play
    their policy in: vectorised over episodes, every draw from the caller's generator.

    World states are opaque ids (``reset`` and ``step`` return them); ``features`` turns
    them into the rows a Trajectory's ``states`` hold, so a policy trained on the data
    acts on rollouts unchanged. ``reset`` draws from the world's public initial
    distribution, never from a site's data.
    """

    @property
    def horizon(self) -> int: ...  # an episode stops after this many actions, at the latest

    def reset(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n initial world states (n,) int64."""
        ...

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The next world states (n,) and whether each episode ended there (n,) bool."""
        ...

    def features(self, states: np.ndarray) -> np.ndarray:
        """State features (n, d) float32 of world states (n,)."""
        ...


@dataclass(frozen=True)
class SourceData:
    """One draw of a source: its trajectories (ids 0..n-1), metadata, exact references,
    and facts about the draw worth reporting (e.g. how many records hit a length cap).
    ``dynamics`` is the world the trajectories come from, where the source has one to
    offer (a simulator); None: recorded data only (``files``).

    Either no trajectory has a site, or every one has, and the sites are 0..S-1, none empty.
    """

    trajectories: tuple[Trajectory, ...]
    metadata: SourceMetadata
    references: tuple[ReferencePredictor, ...]
    notes: tuple[str, ...] = ()
    dynamics: Dynamics | None = None

    def __post_init__(self) -> None:
        names = [reference.name for reference in self.references]
        if len(set(names)) != len(names):
            raise ValueError(f"reference names must be unique, got {names}")
        meta = self.metadata
        for t in self.trajectories:
            if t.states.shape[1] != meta.n_features or t.actions.min() < 0 or t.actions.max() >= meta.n_actions:
                raise ValueError(f"trajectory {t.id} does not fit the metadata's features or actions")
        sites = {t.site for t in self.trajectories if t.site is not None}
        if sites:
            without = [t.id for t in self.trajectories if t.site is None]
            if without:
                raise ValueError(f"some trajectories have a site and some do not: trajectory {without[0]} has none")
            missing = set(range(max(sites) + 1)) - sites
            if missing:
                raise ValueError(f"sites must be 0..S-1, each with a trajectory; site {min(missing)} has none")

    @property
    def n_sites(self) -> int | None:
        """How many sites the source assigns its trajectories to; None: it assigns none."""
        sites = {t.site for t in self.trajectories if t.site is not None}
        return len(sites) or None
