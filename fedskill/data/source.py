"""Data sources: from settings and a seed to trajectories, metadata and exact references.

A source is a frozen dataclass of its settings with ``load(seed)``, deterministic in both.
``SOURCES`` maps the name a configuration gives (``data.source``) to the class, whose
fields are that source's configuration keys (``fedskill.config.DataConfig.source_settings``)::

    source = SOURCES[name](**settings)
    source.check_available()  # when the configuration is checked, before anything is written
    data = source.load(seed)
    evaluated = data.metadata.evaluated(test_trajectories)
    rows = {r.name: r.predict(evaluated, m) for r in data.references}

The data types the sources return are in ``fedskill.data.types``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

from fedskill.data.files import FilesSource
from fedskill.data.gridworld import (
    DEFAULT_EXPLORATION,
    DEFAULT_N_TRAJECTORIES,
    Expert,
    GridworldDynamics,
    generate_gridworld,
)
from fedskill.data.gridworld import METADATA as GRIDWORLD_METADATA
from fedskill.data.references import OracleReference, WindowBayesReference
from fedskill.data.sepsis import SepsisSource
from fedskill.data.types import Dynamics, SourceData, SourceOffer


class DataSource(Protocol):
    """Built from its settings as keyword arguments (a configuration section's keys)."""

    offers: ClassVar[frozenset[SourceOffer]]  # what its data gives a model beyond trajectories

    def __init__(self, **settings: Any) -> None: ...

    def check_available(self) -> None:
        """Raise ``SourceUnavailable`` if ``load`` cannot read the source here (a package is
        not installed); cheap: it reads no data."""
        ...

    def load(self, seed: int) -> SourceData:
        """The source's data for ``seed``: the same settings and seed give the same data."""
        ...

    def dynamics(self) -> Dynamics | None:
        """The source's world for the adversarial baselines' rollouts, or None: public (it
        depends on the settings alone, never on drawn data), so that a deployed site can
        hold it without the source's draw."""
        ...


@dataclass(frozen=True)
class GridworldSource:
    """The four-rooms grid-world (``fedskill.data.gridworld``) with its oracle and window-Bayes."""

    n_trajectories: int = DEFAULT_N_TRAJECTORIES
    exploration: float = DEFAULT_EXPLORATION
    # The world (its own start and target distribution); no negatives: every episode reaches its target.
    offers: ClassVar[frozenset[SourceOffer]] = frozenset({"dynamics"})

    def check_available(self) -> None:
        """Embedded: always available."""

    def load(self, seed: int) -> SourceData:
        expert = Expert(self.exploration)
        return SourceData(
            trajectories=tuple(generate_gridworld(self.n_trajectories, seed=seed, exploration=self.exploration)),
            metadata=GRIDWORLD_METADATA,
            references=(OracleReference(expert), WindowBayesReference(expert)),
            dynamics=self.dynamics(),
        )

    def dynamics(self) -> Dynamics:
        return GridworldDynamics(Expert(self.exploration).world)


SOURCES: dict[str, type[DataSource]] = {"gridworld": GridworldSource, "sepsis": SepsisSource, "files": FilesSource}
