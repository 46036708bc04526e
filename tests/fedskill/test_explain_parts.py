"""The data behind each part of an explanation, against brute-force computations.

The site is a tiny federation's client 0 under its initial global model, its prototypes
projected as training does (Algorithm 2): no training is needed to check what the figures
are drawn from, which is a function of the model and the site's data alone.
"""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from audit.schema import CLIENTS_DIR, TRAINING_CURVES_FILE, client_file
from fedskill.config import config_from_dict
from fedskill.data.gridworld import METADATA
from fedskill.data.segments import segment_batch
from fedskill.data.types import SourceMetadata
from fedskill.data.windows import step_windows
from fedskill.explain.actions import action_label, action_statistic
from fedskill.explain.heatmaps import nearest_segments
from fedskill.explain.representation import plotted_segments, representation_space
from fedskill.explain.site import PADDING, make_site
from fedskill.explain.trajectory import (
    DEFAULT_RULE,
    default_trajectory,
    explain_trajectory,
    prototype_labels,
    segment_bounds,
    segment_lines,
    shown_features,
)
from fedskill.explain.usage import prototype_usage
from fedskill.federation_builder import build_federation
from fedskill.projection import project_prototypes, segment_representations
from fedskill.training_curves import curve_point, read_training_curves, record_training_curves
from fedskill.weights import set_shared_vector

TINY = {
    "data": {"n_trajectories": 120},
    "model": {"prototypes": 6},
    "federation": {"clients": 3, "rounds": 1, "local_epochs": 1, "batch_size": 16, "clusters": 6},
}


@pytest.fixture(scope="module")
def federation():
    return build_federation(config_from_dict(TINY))


@pytest.fixture(scope="module")
def projection(federation):
    client = federation.clients[0]
    set_shared_vector(federation.model, federation.server.shared)
    with torch.no_grad():
        federation.model.prototypes.copy_(torch.from_numpy(client.prototypes))
    return project_prototypes(federation.model, client.train_segments)


@pytest.fixture(scope="module")
def site(federation, projection):
    representations = segment_representations(federation.model, federation.clients[0].train_segments)
    return make_site(Path("run"), federation, 0, projection.segment_index, representations, rounds=1)


def _squared(a: np.ndarray, b: np.ndarray) -> float:
    return float(sum((x - y) ** 2 for x, y in zip(a.tolist(), b.tolist())))


def _brute_weights(site, window: np.ndarray) -> np.ndarray:
    """The skill weights of one window, from the encoder and the softmax written out."""
    with torch.no_grad():
        representation = site.model.encoder(torch.from_numpy(window)).double().numpy()
    distances = np.array([_squared(representation, p) for p in site.model.prototypes.detach().double().numpy()])
    weights = np.exp(-(distances - distances.min()))
    return weights / weights.sum()


# -- the site -----------------------------------------------------------------------------


def test_the_sites_prototypes_are_its_projected_segments(site, projection):
    np.testing.assert_allclose(site.prototypes, projection.prototypes)
    np.testing.assert_allclose(site.model.prototypes.detach().double().numpy(), projection.prototypes, atol=1e-6)
    np.testing.assert_allclose(site.training_share, projection.usage)


def test_window_actions_are_the_actions_at_each_window_row(site):
    segments = site.client.train_segments
    m = site.m
    expected = []
    for trajectory in site.client.train_trajectories:
        for start in range(0, len(trajectory), m):
            last = min(start + m, len(trajectory)) - 1
            expected.append([trajectory.actions[t] if t >= 0 else PADDING for t in range(last - m + 1, last + 1)])
    np.testing.assert_array_equal(site.train_window_actions, np.array(expected))
    assert len(expected) == segments.n_segments
    # A padding row is an all-zero window row, and only padding is.
    padding = site.train_window_actions == PADDING
    np.testing.assert_array_equal(padding, ~np.abs(site.train_windows).sum(-1).astype(bool))


def test_the_scale_maps_the_sites_training_range_to_the_unit_interval(site):
    states = np.concatenate([t.states for t in site.client.train_trajectories])
    scaled = site.scaled(states)
    for f in range(states.shape[1]):
        if states[:, f].max() > states[:, f].min():
            assert scaled[:, f].min() == pytest.approx(0) and scaled[:, f].max() == pytest.approx(1)
        else:
            assert (scaled[:, f] == 0.5).all()


# -- actions ------------------------------------------------------------------------------

LEVELS = SourceMetadata(
    feature_names=("a", "b"),
    action_names=tuple(f"level {i}" for i in range(5)),
    ordinal_actions=True,
    segment_length=4,
    evaluation_subset="all",
)


def test_a_segments_action_statistic_is_the_mean_level_or_the_mode_without_padding():
    actions = np.array([[PADDING, 1, 3, 3], [2, 0, 0, 2], [PADDING] * 4, [4, 4, 4, 1]])
    means = action_statistic(actions, ordinal=True)
    np.testing.assert_allclose(means[[0, 1, 3]], [7 / 3, 1.0, 13 / 4])
    assert np.isnan(means[2])
    modes = action_statistic(actions, ordinal=False)
    assert modes[0] == 3 and modes[1] == 0 and modes[3] == 4  # the tie 0/2 goes to the lower id
    assert np.isnan(modes[2])
    assert action_label(7 / 3, LEVELS) == "level 2, mean 2.3"
    assert action_label(3.0, METADATA) == "right"


# -- part 1: the representation space -----------------------------------------------------


def test_the_representation_space_draws_every_segment_with_its_statistic(site):
    space = representation_space(site)
    np.testing.assert_array_equal(space.segments, np.arange(site.client.train_segments.n_segments))
    assert not space.subsampled
    np.testing.assert_array_equal(space.representations, site.train_representations)
    np.testing.assert_array_equal(space.statistic, action_statistic(site.train_window_actions, False))
    np.testing.assert_array_equal(space.segments[space.prototype_rows], site.prototype_segments)
    assert space.tsne.shape == space.pca.shape == (len(space.segments), 2)
    assert 0 < space.pca_variance.sum() <= 1 + 1e-9


def test_a_large_site_is_subsampled_with_a_fixed_seed_keeping_the_prototypes(site):
    drawn = plotted_segments(site, max_points=20, seed=3)
    assert set(site.prototype_segments.tolist()) <= set(drawn.tolist())
    assert 20 <= len(drawn) <= 20 + site.k and (np.diff(drawn) > 0).all()
    np.testing.assert_array_equal(drawn, plotted_segments(site, max_points=20, seed=3))
    assert not np.array_equal(drawn, plotted_segments(site, max_points=20, seed=4))
    space = representation_space(site, max_points=20, seed=3)
    assert space.subsampled and len(space.segments) == len(drawn)


# -- part 2: the prototypes and their nearest segments -----------------------------------


def test_nearest_segments_are_the_brute_force_nearest_other_segments(site):
    representations = site.train_representations
    for block in nearest_segments(site, n=4):
        prototype = representations[block.segment]
        ranked = sorted(
            (j for j in range(len(representations)) if j != block.segment),
            key=lambda j: (_squared(prototype, representations[j]), j),
        )
        assert block.neighbours.tolist() == ranked[:4]
        np.testing.assert_allclose(block.distances, [_squared(prototype, representations[j]) for j in ranked[:4]])


# -- part 3: one trajectory ----------------------------------------------------------------


def test_skill_weights_and_top_prototypes_match_a_brute_force_computation(site):
    trajectory = site.client.test_trajectories[0]
    explanation = explain_trajectory(site, trajectory.id)
    assert explanation.part == "test" and explanation.chosen_by == "--trajectory"
    windows = step_windows(trajectory.states, site.m)
    expected_bounds = [(s, min(s + site.m, len(trajectory))) for s in range(0, len(trajectory), site.m)]
    assert explanation.bounds.tolist() == [list(b) for b in expected_bounds]
    for s, (start, stop) in enumerate(expected_bounds):
        weights = _brute_weights(site, windows[stop - 1])
        np.testing.assert_allclose(explanation.weights[s], weights, atol=1e-5)
        assert explanation.top[s] == int(np.argmax(weights))
    np.testing.assert_allclose(explanation.weights.sum(1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(explanation.segment_windows, windows[[stop - 1 for _, stop in expected_bounds]])
    with torch.no_grad():
        predicted = site.model(torch.from_numpy(windows)).logits.argmax(-1).numpy()
    np.testing.assert_array_equal(explanation.predicted, predicted)


def test_the_default_trajectory_follows_the_documented_rule(site):
    def key(trajectory):
        windows = step_windows(trajectory.states, site.m)
        tops = {
            int(np.argmax(_brute_weights(site, windows[stop - 1])))
            for _, stop in segment_bounds(len(trajectory), site.m)
        }
        return (-len(tops), len(trajectory), trajectory.id)

    expected = min(site.client.test_trajectories, key=key)
    assert default_trajectory(site).id == expected.id
    explanation = explain_trajectory(site, None)
    assert explanation.trajectory.id == expected.id and explanation.chosen_by == DEFAULT_RULE


def test_each_segment_line_names_its_top_three_prototypes_by_weight(site):
    explanation = explain_trajectory(site, site.client.test_trajectories[1].id)
    labels = prototype_labels(site)
    lines = segment_lines(explanation, labels)
    assert len(lines) == len(explanation.bounds)
    start, stop = explanation.bounds[0].tolist()
    weights = explanation.weights[0]
    top = sorted(range(site.k), key=lambda i: (-weights[i], i))[:3]
    assert lines[0] == f"segment 1 (steps {start + 1}-{stop}): " + ", ".join(
        f"{weights[i]:.0%} prototype {i} ({labels[i]})" for i in top
    )


def test_the_features_drawn_are_those_that_change_most(site):
    states = site.client.test_trajectories[0].states
    scaled = site.scaled(states)
    spans = [float(scaled[:, f].max() - scaled[:, f].min()) for f in range(states.shape[1])]
    expected = sorted(range(len(spans)), key=lambda f: (-spans[f], f))[:4]
    assert shown_features(site, states).tolist() == expected


def test_an_unknown_trajectory_is_refused_naming_the_client(site):
    with pytest.raises(ValueError, match=r"^client 0 has no trajectory 100000 \(its test trajectories include \d"):
        site.trajectory(100000)


# -- part 4: usage ------------------------------------------------------------------------


def test_usage_counts_the_top_prototype_of_every_test_step(site):
    counts: Counter[int] = Counter()
    for trajectory in site.client.test_trajectories:
        for window in step_windows(trajectory.states, site.m):
            counts[int(np.argmax(_brute_weights(site, window)))] += 1
    usage = prototype_usage(site)
    assert usage.test_counts.tolist() == [counts[i] for i in range(site.k)]
    assert usage.test_steps == sum(len(t) for t in site.client.test_trajectories)
    assert usage.never_top == [i for i in range(site.k) if counts[i] == 0]
    assert usage.unused == [i for i in range(site.k) if site.training_share[i] == 0]


def test_usage_is_computed_on_the_evaluated_test_trajectories_only(site):
    survivors_only = dataclasses.replace(site.metadata, evaluation_subset="survivors")
    # Grid-world trajectories have no outcome: none is a survivor, so no test step counts.
    usage = prototype_usage(dataclasses.replace(site, metadata=survivors_only))
    assert usage.test_steps == 0


# -- part 5: the training curves the site records -----------------------------------------


def test_a_curve_point_is_the_mean_loss_over_batches_and_the_validation_metrics(federation, site):
    client, config = federation.clients[0], federation.config
    point = curve_point(federation.model, federation.server.shared, client, config, round_number=1)
    # L_im with mean reduction: per batch, the cross-entropy averaged over its real steps.
    model = federation.model
    segments = client.train_segments
    per_batch = []
    for start in range(0, segments.n_segments, config.federation.batch_size):
        batch = segment_batch(
            segments, np.arange(start, min(start + config.federation.batch_size, segments.n_segments))
        )
        with torch.no_grad():
            logits = model(batch.windows).logits
        mask = batch.step_mask
        per_batch.append(float(F.cross_entropy(logits[mask], batch.actions[mask])))
    assert point.loss["imitation"] == pytest.approx(float(np.mean(per_batch)), rel=1e-5)
    loss = config.loss
    expected_total = (
        point.loss["imitation"]
        + loss.l1 * point.loss["clustering"]
        + loss.l2 * point.loss["evidence"]
        + loss.l3 * point.loss["diversity"]
    )
    assert point.loss["total"] == pytest.approx(expected_total, rel=1e-5)
    assert point.validation is not None and set(point.validation) == {"jaccard", "mi_auc", "ma_auc"}
    assert client.validation_trajectories and not {t.id for t in client.validation_trajectories} & {
        t.id for t in client.train_trajectories + client.test_trajectories
    }


def test_curves_go_to_each_clients_own_file_and_a_rerun_round_wins(federation, tmp_path):
    model, shared, clients, config = federation.model, federation.server.shared, federation.clients, federation.config
    record_training_curves(model, shared, clients, config, 0, tmp_path)
    record_training_curves(model, shared, clients, config, 1, tmp_path)
    path = tmp_path / client_file(1, TRAINING_CURVES_FILE)
    lines = path.read_text().splitlines()
    assert [json.loads(line)["round"] for line in lines] == [1, 2]
    # A resumed run re-runs round 2 and a crash tore a line: the last complete line per round wins.
    rerun = json.loads(lines[1])
    rerun["loss"]["total"] = -1.0
    path.write_text("\n".join([*lines, json.dumps(rerun), '{"round": 3, "lo']) + "\n")
    points = read_training_curves(path)
    assert [p.round for p in points] == [1, 2] and points[1].loss["total"] == -1.0
    assert {p.name for p in tmp_path.iterdir()} == {CLIENTS_DIR}
