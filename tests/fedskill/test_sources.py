"""The data-source interface: the registry, the shared data types, and the grid-world source
giving exactly what train.py computes today from the generator and the references."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fedskill.data.files import FilesSource
from fedskill.data.gridworld import ACTIONS, STATE_DIM, Expert, generate_gridworld
from fedskill.data.references import WindowBayesPredictor, oracle_action_probs
from fedskill.data.sepsis import SepsisSource
from fedskill.data.source import SOURCES, GridworldSource
from fedskill.data.splits import split_trajectories
from fedskill.data.types import DIED, SURVIVED, SourceData, SourceMetadata, Trajectory
from fedskill.data.windows import step_windows


def trajectory(i: int, outcome: int | None = None, d: int = 2) -> Trajectory:
    states, actions = np.ones((3, d), dtype=np.float32), np.zeros(3, dtype=np.int64)
    return Trajectory(id=i, states=states, actions=actions, outcome=outcome)


def metadata(subset: str = "all") -> SourceMetadata:
    return SourceMetadata(("x", "y"), ("a", "b"), ordinal_actions=False, segment_length=2, evaluation_subset=subset)


def test_the_registry_names_each_source_by_its_class_of_settings():
    assert SOURCES == {"gridworld": GridworldSource, "sepsis": SepsisSource, "files": FilesSource}
    for source in SOURCES.values():
        assert dataclasses.is_dataclass(source) and source.__dataclass_params__.frozen


@pytest.mark.parametrize(("exploration", "seed", "m"), [(0.05, 3, 8), (0.2, 11, 3)])
def test_the_gridworld_source_is_bit_for_bit_what_train_computes_today(exploration, seed, m):
    """train.build_federation's trajectories and train.evaluate's two reference rows, as
    train.py computes them, from a direct call of the same functions."""
    data = GridworldSource(n_trajectories=300, exploration=exploration).load(seed)
    today = generate_gridworld(300, seed=seed, exploration=exploration)
    assert len(data.trajectories) == len(today)
    for got, want in zip(data.trajectories, today):
        assert got.id == want.id and got.style == want.style and got.outcome is None
        assert got.states.dtype == want.states.dtype and got.actions.dtype == want.actions.dtype
        assert np.array_equal(got.states, want.states) and np.array_equal(got.actions, want.actions)

    _, _, test = split_trajectories(list(data.trajectories), seed=seed)
    expert = Expert(exploration)
    oracle = np.concatenate([oracle_action_probs(t.states, t.style or 0, expert) for t in test])
    bayes = WindowBayesPredictor(expert, m).predict(np.concatenate([step_windows(t.states, m) for t in test]))
    references = {reference.name: reference for reference in data.references}
    assert sorted(references) == ["oracle", "window_bayes"]
    assert np.array_equal(references["oracle"].predict(test, m), oracle)
    assert np.array_equal(references["window_bayes"].predict(test, m), bayes)
    # The window-Bayes reference keeps one predictor per m: asking again gives the same.
    assert np.array_equal(references["window_bayes"].predict(test, m), bayes)


def test_the_gridworld_metadata():
    meta = GridworldSource(n_trajectories=20).load(0).metadata
    assert meta.n_features == STATE_DIM and meta.action_names == ACTIONS
    assert meta.feature_names == ("agent row / 12", "agent column / 12", "target row / 12", "target column / 12")
    assert (meta.segment_length, meta.evaluation_subset, meta.ordinal_actions) == (8, "all", False)


def test_the_gridworld_oracle_refuses_a_trajectory_without_style():
    data = GridworldSource(n_trajectories=5).load(0)
    oracle = next(r for r in data.references if r.name == "oracle")
    unstyled = dataclasses.replace(data.trajectories[0], style=None)
    with pytest.raises(ValueError, match="style"):
        oracle.predict([unstyled], 8)


def test_the_evaluation_subset_keeps_survivors_in_order():
    trajectories = [trajectory(0, SURVIVED), trajectory(1, DIED), trajectory(2, None), trajectory(3, SURVIVED)]
    assert [t.id for t in metadata("survivors").evaluated(trajectories)] == [0, 3]
    assert [t.id for t in metadata("all").evaluated(trajectories)] == [0, 1, 2, 3]


def test_an_outcome_is_survived_died_or_unknown():
    with pytest.raises(ValueError, match="outcome"):
        trajectory(0, outcome=2)


def test_metadata_refuses_an_unknown_subset_and_no_segments():
    with pytest.raises(ValueError, match="evaluation_subset"):
        metadata("positives")
    with pytest.raises(ValueError, match="segment_length"):
        SourceMetadata(("x",), ("a",), ordinal_actions=False, segment_length=0, evaluation_subset="all")


class Named:
    def __init__(self, name: str) -> None:
        self.name = name

    def predict(self, trajectories, window_length):
        raise AssertionError("never called")


def test_source_data_refuses_duplicate_references_and_misfit_trajectories():
    with pytest.raises(ValueError, match="unique"):
        SourceData((trajectory(0),), metadata(), (Named("oracle"), Named("oracle")))
    with pytest.raises(ValueError, match="trajectory 0"):
        SourceData((trajectory(0, d=3),), metadata(), ())
    out_of_range = dataclasses.replace(trajectory(0), actions=np.full(3, 2, dtype=np.int64))
    with pytest.raises(ValueError, match="trajectory 0"):
        SourceData((out_of_range,), metadata(), ())


def test_sites_are_all_or_none_and_numbered_from_zero():
    def sited(i: int, site: int | None) -> Trajectory:
        return dataclasses.replace(trajectory(i), site=site)

    assert SourceData((trajectory(0), trajectory(1)), metadata(), ()).n_sites is None
    assert SourceData((sited(0, 1), sited(1, 0), sited(2, 1)), metadata(), ()).n_sites == 2
    with pytest.raises(ValueError, match="trajectory 1 has none"):
        SourceData((sited(0, 0), sited(1, None)), metadata(), ())
    with pytest.raises(ValueError, match="site 1 has none"):
        SourceData((sited(0, 0), sited(1, 2)), metadata(), ())
    with pytest.raises(ValueError, match="site must be non-negative"):
        sited(0, -1)


def test_the_gridworld_is_drawn_on_its_map_and_other_sources_as_heatmaps():
    assert GridworldSource(n_trajectories=5).load(0).metadata.segment_drawing == "four_rooms"
    assert SepsisSource().metadata.segment_drawing == "heatmap"
    with pytest.raises(ValueError, match="segment_drawing"):
        dataclasses.replace(metadata(), segment_drawing="sketch")
