"""Each loss term against a value computed by hand on a tiny batch."""

import math

import pytest
import torch

from fedskill.config import LossConfig
from fedskill.data.segments import UnitBatch
from fedskill.losses import (
    clustering_loss,
    diversity_loss,
    evidence_loss,
    fedskill_loss,
    imitation_loss,
    last_step,
    nearest_segment_distance,
)
from fedskill.model import ModelOutput


def _batch() -> UnitBatch:
    # Two units of one segment each, m = 2; the second segment has one real step.
    return UnitBatch(
        windows=torch.zeros(2, 1, 2, 2, 1),
        actions=torch.tensor([[[0, 1]], [[1, 0]]]),
        step_mask=torch.tensor([[[True, True]], [[True, False]]]),
    )


def _output(representation: torch.Tensor, prototypes: torch.Tensor, logits: torch.Tensor) -> ModelOutput:
    distance = ((representation.unsqueeze(-2) - prototypes) ** 2).sum(-1)
    return ModelOutput(logits, representation, distance, torch.softmax(-distance, -1))


P = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
# r per (unit, segment, step, h); the last real steps are r[0,0,1] = (0, 1) and r[1,0,0] = (2, 0).
R = torch.tensor([[[[9.0, 9.0], [0.0, 1.0]]], [[[2.0, 0.0], [7.0, 7.0]]]])
LOGITS = torch.log(torch.tensor([[[[0.5, 0.5], [0.25, 0.75]]], [[[0.1, 0.9], [0.5, 0.5]]]]))


def test_imitation_loss_is_cross_entropy_over_real_steps_per_unit():
    out = _output(R, P, LOGITS)
    expected = [-(math.log(0.5) + math.log(0.75)), -math.log(0.9)]  # padding step excluded
    assert imitation_loss(out, _batch()).tolist() == pytest.approx(expected)


def test_last_step_picks_each_segments_last_real_step():
    assert torch.equal(last_step(R, _batch()), torch.tensor([[[0.0, 1.0]], [[2.0, 0.0]]]))


def test_clustering_loss_sums_each_segments_nearest_prototype_distance():
    out = _output(R, P, LOGITS)
    d = last_step(out.distance, _batch())
    # (0,1): distances 1 and 2 -> 1; (2,0): distances 4 and 1 -> 1.
    assert clustering_loss(d, _batch().segment_mask).tolist() == pytest.approx([1.0, 1.0])


def test_evidence_loss_sums_each_prototypes_nearest_segment_distance():
    out = _output(R, P, LOGITS)
    d = last_step(out.distance, _batch())
    # p1=(0,0): segments at distance 1 and 4 -> 1; p2=(1,0): 2 and 1 -> 1.
    assert evidence_loss(d, _batch().segment_mask).item() == pytest.approx(2.0)


def test_nearest_segment_distance_is_each_prototypes_nearest_segment_in_each_row():
    out = _output(R, P, LOGITS)
    d = last_step(out.distance, _batch())
    # Each row has one segment: (0,1) is at 1 and 2 from p1 and p2; (2,0) at 4 and 1.
    assert nearest_segment_distance(d, _batch().segment_mask).tolist() == [[1.0, 2.0], [4.0, 1.0]]


@pytest.mark.parametrize("loss", [evidence_loss, nearest_segment_distance])
def test_evidence_losses_ignore_empty_segment_slots(loss):
    d = torch.tensor([[[0.5, 3.0], [0.0, 0.0]]])  # the second slot is padding
    mask = torch.tensor([[True, False]])
    assert loss(d, mask).sum().item() == pytest.approx(3.5)


def test_diversity_loss_penalises_close_ordered_pairs():
    prototypes = torch.tensor([[0.0, 0.0], [0.5, 0.0], [3.0, 0.0]])
    # Only the pair (0,1) is closer than d_min=1 in squared distance: 1 - 0.25, counted twice.
    assert diversity_loss(prototypes, 1.0).item() == pytest.approx(1.5)


def test_diversity_loss_gradient_is_finite_for_coincident_prototypes():
    prototypes = torch.zeros(3, 2, requires_grad=True)
    diversity_loss(prototypes, 1.0).backward()
    assert torch.isfinite(prototypes.grad).all()


def test_total_loss_weights_the_terms():
    config = LossConfig(l1=0.5, l2=2.0, l3=3.0, d_min=1.0)
    terms = fedskill_loss(_output(R, P, LOGITS), _batch(), P, config)
    expected = terms.imitation + 0.5 * terms.clustering + 2.0 * terms.evidence + 3.0 * terms.diversity
    assert terms.total.item() == pytest.approx(expected.item())
    assert terms.diversity.item() == pytest.approx(0.0)  # the two prototypes are at distance 1


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_a_model_without_prototypes_is_trained_on_the_imitation_loss_alone(reduction):
    """bc and convbc: L = L_im, reduced as configured; the prototype terms are 0."""
    output = ModelOutput(LOGITS, None, None, None)
    terms = fedskill_loss(output, _batch(), None, LossConfig(reduction=reduction))
    # The three real steps: action 0 at p 0.5, action 1 at p 0.75, action 1 at p 0.9.
    imitation = -(math.log(0.5) + math.log(0.75) + math.log(0.9))
    expected = imitation / 3 if reduction == "mean" else imitation
    assert float(terms.imitation) == pytest.approx(expected) and float(terms.total) == pytest.approx(expected)
    assert float(terms.clustering) == float(terms.evidence) == float(terms.diversity) == 0.0
