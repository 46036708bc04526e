"""DP mode's losses are sums of per-unit terms: a unit's per-sample gradient does not
depend on which other units share its batch (docs/dp.md, "The loss in DP mode")."""

from functools import partial

import numpy as np
import pytest
import torch

from fedskill.config import LossConfig, ModelConfig
from fedskill.data.gridworld import N_ACTIONS, generate_gridworld
from fedskill.data.segments import UnitBatch, segment_batch, segment_trajectories, trajectory_batch
from fedskill.dp_client import PRIVACY_UNITS, data_independent_loss, unit_gradients, unit_losses
from fedskill.dp_selftest import NEGATIVE_CONTROLS
from fedskill.losses import (
    clustering_loss,
    fedskill_loss,
    imitation_loss,
    last_step,
    nearest_segment_distance,
)
from fedskill.model import FedSkillModel
from privacy.dp.grad_sample import per_unit_gradients

LOSS = LossConfig()
SEGMENTS = segment_trajectories(generate_gridworld(40, seed=1), 8)
LENGTHS = np.diff(SEGMENTS.unit_offsets)

pytestmark = pytest.mark.usefixtures("one_thread")


def _model() -> FedSkillModel:
    torch.manual_seed(0)
    return FedSkillModel(ModelConfig(prototypes=5), 8, SEGMENTS.windows.shape[-1], N_ACTIONS)


def _term(term, output, unit):
    distance = last_step(output.distance, unit)
    return {
        "imitation": lambda: unit.per_unit(imitation_loss(output, unit)),
        "clustering": lambda: unit.per_unit(clustering_loss(distance, unit.segment_mask)),
        "evidence": lambda: unit.per_unit(nearest_segment_distance(distance, unit.segment_mask), "amin").sum(-1),
    }[term]()


OBJECTIVES = {
    "imitation": partial(_term, "imitation"),
    "clustering": partial(_term, "clustering"),
    "evidence (per unit)": partial(_term, "evidence"),
    "full DP loss": partial(unit_losses, config=LOSS),
}


# How the batch of units is laid out: the DP trainer's rows (a trajectory longer than the
# 90th percentile continues in an extra row), every unit in one row, and rows of one
# segment (every multi-segment trajectory continues).
LAYOUTS = {
    "trajectory (trainer's rows)": PRIVACY_UNITS["trajectory"].batch,
    "trajectory, one row each": trajectory_batch,
    "trajectory, rows of one segment": partial(trajectory_batch, row_width=1),
    "segment": PRIVACY_UNITS["segment"].batch,
}


def _per_unit(model: FedSkillModel, objective, batch: UnitBatch) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    return per_unit_gradients(model, batch.windows, lambda output: objective(output, batch), batch.continues)


def _batches(privacy_unit: str) -> tuple[int, np.ndarray, np.ndarray]:
    """A unit, and two batches that hold it with entirely different companions, the second
    more than 8 units (a loss divided by max(U, 8) couples them); for trajectories, the
    second batch is also padded wider (a longer companion)."""
    if privacy_unit == "trajectory":
        short = np.flatnonzero(LENGTHS == LENGTHS.min())
        longest = int(np.argmax(LENGTHS))
        unit = int(short[0])
        return unit, np.array([short[1], unit, short[2]]), np.array([longest, 7, 9, unit, 11, 13, 15, 17, 19, 21])
    return 5, np.array([5, 1, 2]), np.array([30, 31, 5, 40, 50, 60, 70, 80, 90])


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("objective", sorted(OBJECTIVES))
def test_a_units_gradient_ignores_its_batch_companions(layout, objective):
    unit, first, second = _batches("segment" if layout == "segment" else "trajectory")
    model = _model()
    make_batch = LAYOUTS[layout]
    grads = []
    for index in (first, second):
        batch = make_batch(SEGMENTS, index)
        g, _ = _per_unit(model, OBJECTIVES[objective], batch)
        position = int(np.flatnonzero(index == unit)[0])
        grads.append({name: value[position] for name, value in g.items()})
    if layout.startswith("trajectory") and layout != "trajectory, rows of one segment":
        assert make_batch(SEGMENTS, second).windows.shape[1] > make_batch(SEGMENTS, first).windows.shape[1]
    for name in ("encoder.kernels.weight", "prototype_layer.prototypes"):
        assert grads[0][name].abs().sum() > 0  # every term trains these: the check is not vacuous
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("control", sorted(NEGATIVE_CONTROLS))
def test_coupled_losses_fail_the_same_check_through_the_trainers_path(control):
    """The check can see coupling: through the trainer's own ``unit_gradients``, the
    self-test's negative controls (the paper's batch-minimum L_e, a loss divided by the
    realised batch size, by the realised number of rows, or by max(U, 8)) move a unit's
    gradient when its companions change."""
    unit, first, second = _batches("trajectory")
    model = _model()
    grads = []
    for index in (first, second):
        batch = PRIVACY_UNITS["trajectory"].batch(SEGMENTS, index)
        g, _ = unit_gradients(model, LOSS, batch, NEGATIVE_CONTROLS[control])
        grads.append(g["encoder.kernels.weight"][int(np.flatnonzero(index == unit)[0])])
    assert not torch.allclose(grads[0], grads[1], rtol=1e-5, atol=1e-7)


def test_the_dp_loss_of_a_single_unit_is_the_papers_mean_reduced_loss_on_that_unit():
    model = _model()
    batch = PRIVACY_UNITS["trajectory"].batch(SEGMENTS, np.array([int(np.argmax(LENGTHS))]))
    output = model(batch.windows)
    ours = unit_losses(output, batch, LOSS)[0] + data_independent_loss(model, LOSS, 0.0, [])
    torch.testing.assert_close(ours, fedskill_loss(output, batch, model.prototypes, LOSS).total)


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_per_unit_gradients_equal_autograd_on_each_unit_alone(layout):
    """The one-backward per-unit gradients of the real model and DP loss, padded and
    continued rows included, against an ordinary backward on each unit by itself, in
    one row."""
    model = _model()
    index = _batches("segment" if layout == "segment" else "trajectory")[2]
    batch = LAYOUTS[layout](SEGMENTS, index)
    if layout == "trajectory, rows of one segment":
        assert len(batch.continues) > 0  # the check covers continued units
    objective = OBJECTIVES["full DP loss"]
    grads, losses = _per_unit(model, objective, batch)
    alone_batch = segment_batch if layout == "segment" else trajectory_batch
    for position, unit in enumerate(index):
        alone = alone_batch(SEGMENTS, np.array([unit]))
        model.zero_grad()
        (loss,) = objective(model(alone.windows), alone)
        loss.backward()
        torch.testing.assert_close(losses[position], loss.detach())
        for name, p in model.named_parameters():
            torch.testing.assert_close(grads[name][position], p.grad, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("hard", [False, True], ids=["soft", "hard Gumbel"])
def test_per_unit_gradients_sum_to_the_batch_gradient(hard):
    """Also with straight-through Gumbel-Softmax selection, whose noise differs between a
    batch and a unit alone (so the same forward, seeded, is compared instead)."""
    torch.manual_seed(0)
    model = FedSkillModel(ModelConfig(prototypes=5, hard_selection=hard), 8, SEGMENTS.windows.shape[-1], N_ACTIONS)
    batch = LAYOUTS["trajectory (trainer's rows)"](SEGMENTS, _batches("trajectory")[2])
    assert len(batch.continues) > 0
    objective = OBJECTIVES["full DP loss"]
    torch.manual_seed(1)
    grads, losses = _per_unit(model, objective, batch)
    torch.manual_seed(1)
    model.zero_grad()
    objective(model(batch.windows), batch).sum().backward()
    for name, p in model.named_parameters():
        torch.testing.assert_close(grads[name].sum(0), p.grad, rtol=1e-5, atol=1e-6)
