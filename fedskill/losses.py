"""The four learning objectives of paper section 3.2.4, written as the paper writes them.

All terms are sums, not means, as in the paper: L_im sums over every step of every
segment, L_c over segments, L_e over prototypes, L_d over ordered prototype pairs.
L_im and L_c are returned per row of the batch (shape (R,), the batch's term is their
sum; ``UnitBatch.per_unit`` gives each unit's share), because DP-SGD needs each unit's
share (``fedskill.dp_client``). The paper's L_e takes a minimum over the whole batch and
has no per-unit share, so DP mode replaces it with a minimum over each unit's own
segments, from ``nearest_segment_distance``.
The paper writes L_im = sum pi_E log pi_theta; with pi_E the expert's (one-hot) action it
is the log-likelihood, and minimising the objective means minimising its negation, the
cross-entropy. We implement the cross-entropy.

A model kind without prototypes (the baselines bc and convbc, ``fedskill.model``) is
trained on L_im alone: its other three terms do not exist, and are reported as 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

from fedskill.config import LossConfig
from fedskill.data.segments import UnitBatch
from fedskill.model import ModelOutput


@dataclass(frozen=True)
class LossTerms:
    imitation: torch.Tensor
    clustering: torch.Tensor
    evidence: torch.Tensor
    diversity: torch.Tensor
    total: torch.Tensor


def last_step(values: torch.Tensor, batch: UnitBatch) -> torch.Tensor:
    """Pick each segment's last real step: (U, S, m, ...) -> (U, S, ...)."""
    index = batch.last_step[..., None, None].expand(*batch.last_step.shape, 1, values.shape[-1])
    return values.gather(2, index).squeeze(2)


def per_row_sum(values: torch.Tensor) -> torch.Tensor:
    """(R, ...) -> (R,): the sum over everything but the row axis."""
    return values.flatten(1).sum(1)


def imitation_loss(output: ModelOutput, batch: UnitBatch) -> torch.Tensor:
    """L_im per row (R,): cross-entropy of the expert's action at every real step."""
    log_probs = F.log_softmax(output.logits, dim=-1)
    picked = log_probs.gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)
    return -per_row_sum(picked * batch.step_mask)


def clustering_loss(segment_distance: torch.Tensor, segment_mask: torch.Tensor) -> torch.Tensor:
    """L_c per row (R,): each segment representation is pulled to its nearest prototype."""
    return per_row_sum(segment_distance.min(-1).values * segment_mask)


def evidence_loss(segment_distance: torch.Tensor, segment_mask: torch.Tensor) -> torch.Tensor:
    """L_e: each prototype is pulled to its nearest segment representation in the batch.

    The minimum runs over the whole batch, so this term couples units: it is not allowed
    under DP-SGD, which needs a sum of per-unit terms and uses a decomposable replacement
    (docs/dp.md).
    """
    return _unreal_segments_at_infinity(segment_distance, segment_mask).flatten(0, -2).min(0).values.sum()


def nearest_segment_distance(segment_distance: torch.Tensor, segment_mask: torch.Tensor) -> torch.Tensor:
    """(R, k): each prototype's distance to the nearest segment representation of each
    row. DP mode's L_e of a unit is the sum over prototypes of the minimum over the
    unit's rows, so that a unit's term reads only the unit."""
    return _unreal_segments_at_infinity(segment_distance, segment_mask).min(1).values


def _unreal_segments_at_infinity(segment_distance: torch.Tensor, segment_mask: torch.Tensor) -> torch.Tensor:
    """(R, S, k) distances with the empty segment slots (padding) at +inf: never a minimum."""
    return segment_distance.masked_fill(~segment_mask.unsqueeze(-1), float("inf"))


def diversity_loss(prototypes: torch.Tensor, d_min: float) -> torch.Tensor:
    """L_d: penalise every ordered pair of prototypes closer than d_min (squared L2)."""
    # Squared differences, not cdist: cdist's sqrt has no gradient at the zero diagonal.
    diff = prototypes.unsqueeze(0) - prototypes.unsqueeze(1)
    squared = (diff * diff).sum(-1)
    off_diagonal = ~torch.eye(len(prototypes), dtype=torch.bool)
    return F.relu(d_min - squared)[off_diagonal].sum()


def fedskill_loss(
    output: ModelOutput, batch: UnitBatch, prototypes: torch.Tensor | None, config: LossConfig
) -> LossTerms:
    """L = L_im + l1 L_c + l2 L_e + l3 L_d; L = L_im for a model without prototypes (None)."""
    imitation = imitation_loss(output, batch).sum()
    if prototypes is None or output.distance is None:
        if config.reduction == "mean":
            imitation = imitation / batch.step_mask.sum()
        zero = torch.zeros_like(imitation)
        return LossTerms(imitation, zero, zero, zero, imitation)
    segment_distance = last_step(output.distance, batch)
    mask = batch.segment_mask
    clustering = clustering_loss(segment_distance, mask).sum()
    evidence = evidence_loss(segment_distance, mask)
    diversity = diversity_loss(prototypes, config.d_min)
    if config.reduction == "mean":
        k = len(prototypes)
        imitation = imitation / batch.step_mask.sum()
        clustering = clustering / mask.sum()
        evidence = evidence / k
        diversity = diversity / max(k * (k - 1), 1)
    total = imitation + config.l1 * clustering + config.l2 * evidence + config.l3 * diversity
    return LossTerms(imitation, clustering, evidence, diversity, total)
