"""The start-up decomposability self-test of a DP run (docs/dp.md; audit check 5).

DP-SGD's guarantee needs every data-dependent loss term to be a sum of per-unit terms.
Before any training, each DP run checks this on its own first client's data, through the
trainer's own ``unit_gradients``: a unit's gradient must not change when its batch
companions are replaced by others, and by a different number of others (a loss divided
by the realised batch size passes a same-size swap).

A check that cannot fail proves nothing, so the same comparison runs on two losses that
do couple units, and each must be caught: the paper's L_e (a minimum over the whole
batch) and the DP loss divided by the realised batch size. A model without prototypes
(bc, convbc) has no L_e, so only the second applies to it.

What the ledger gets is ``fedskill.rounds.site.selftest_record(result)``: pass/fail, the relative
change, the tolerance and the companion set sizes. No unit index, gradient entry or loss
value: those are computed from the client's data without noise.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from fedskill.config import Config, LossConfig, dp_loss_settings
from fedskill.data.segments import SegmentSet, UnitBatch
from fedskill.dp_client import PRIVACY_UNITS, UnitLosses, unit_gradients, unit_losses
from fedskill.losses import evidence_loss, last_step
from fedskill.model import ImitationModel, ModelOutput

COMPANION_SIZES = (1, 4)
# Units compared, each with its own companions: the paper's L_e moves a unit's gradient
# only when the unit holds some prototype's nearest segment in one batch and not in the
# other, which a single unit may happen not to.
TRIALS = 4
TOLERANCE = 1e-5  # largest relative change of the unit's gradient still read as float noise


def batch_minimum_evidence(output: ModelOutput, batch: UnitBatch, config: LossConfig) -> torch.Tensor:
    """The DP loss with the paper's L_e, whose minimum runs over the whole batch, spread
    evenly over the units: a coupled loss."""
    if output.distance is None:
        raise ValueError("the batch-minimum L_e control reads prototype distances, and the model has no prototypes")
    decoupled = unit_losses(output, batch, dataclasses.replace(config, l2=0.0))
    distance = last_step(output.distance, batch)
    coupled = config.l2 * evidence_loss(distance, batch.segment_mask) / distance.shape[-1]
    return decoupled + coupled / len(decoupled)


def realised_batch_mean(output: ModelOutput, batch: UnitBatch, config: LossConfig) -> torch.Tensor:
    """The DP loss divided by the realised number of units in the batch: a coupled loss."""
    losses = unit_losses(output, batch, config)
    return losses / len(losses)


NEGATIVE_CONTROLS: dict[str, UnitLosses] = {
    "batch-minimum L_e (the paper's)": batch_minimum_evidence,
    "divided by the realised batch size": realised_batch_mean,
}
# The controls that read the prototypes' distances: a model without prototypes has none.
READS_PROTOTYPES = frozenset({"batch-minimum L_e (the paper's)"})


def negative_controls(model: ImitationModel) -> dict[str, UnitLosses]:
    """The coupled controls that apply to ``model``'s kind."""
    return {
        name: control
        for name, control in NEGATIVE_CONTROLS.items()
        if model.has_prototypes or name not in READS_PROTOTYPES
    }


class SelftestError(ValueError):
    """The first client holds too few units to run the self-test."""


@dataclass(frozen=True)
class SelftestResult:
    passed: bool  # the DP loss decomposes and every negative control was caught
    relative_change: float  # max over trials of max |g_1 - g_2| / max |g_1|, for the DP loss
    controls_detected: dict[str, bool]  # control name -> its change exceeded the tolerance

    def summary(self) -> str:
        missed = [name for name, seen in self.controls_detected.items() if not seen]
        return (
            f"a unit's gradient changed by {self.relative_change:.1e} of its size (tolerance {TOLERANCE:.0e})"
            f" when {COMPANION_SIZES[0]} batch companion was replaced by {COMPANION_SIZES[1]} others ({TRIALS} units)"
            + (f"; the check missed the coupled control(s): {', '.join(missed)}" if missed else "")
        )


def _relative_change(
    model: ImitationModel,
    segments: SegmentSet,
    config: Config,
    losses: UnitLosses | None,
    trials: list[tuple[int, list[np.ndarray]]],
) -> float:
    """The most any trial's unit gradient moves between its two batches (relative to its
    size): each trial is (unit, [companions of one batch, companions of the other])."""
    make_batch = PRIVACY_UNITS[config.dp.privacy_unit].batch
    loss_config = dp_loss_settings(config)
    worst = 0.0
    for unit, companion_sets in trials:
        gradients = []
        for companions in companion_sets:
            grads, _ = unit_gradients(model, loss_config, make_batch(segments, np.array([*companions, unit])), losses)
            gradients.append({name: value[-1] for name, value in grads.items()})
        change = max(float((gradients[0][n] - gradients[1][n]).abs().max()) for n in gradients[0])
        scale = max(float(g.abs().max()) for g in gradients[0].values())
        worst = max(worst, change / scale if scale > 0 else float("inf"))
    return worst


def decomposability_selftest(model: ImitationModel, segments: SegmentSet, config: Config) -> SelftestResult:
    n_units = PRIVACY_UNITS[config.dp.privacy_unit].count(segments)
    per_trial = 1 + sum(COMPANION_SIZES)
    if n_units < TRIALS * per_trial:
        raise SelftestError(
            f"the DP self-test needs at least {TRIALS * per_trial} units on the first client, it has fewer"
        )
    # Which units are compared is not secret and never recorded.
    chosen = np.random.default_rng(config.seed).choice(n_units, size=(TRIALS, per_trial), replace=False)
    trials = [(int(row[0]), [row[1 : 1 + COMPANION_SIZES[0]], row[1 + COMPANION_SIZES[0] :]]) for row in chosen]
    change = _relative_change(model, segments, config, None, trials)
    detected = {
        name: _relative_change(model, segments, config, control, trials) > TOLERANCE
        for name, control in negative_controls(model).items()
    }
    return SelftestResult(change <= TOLERANCE and all(detected.values()), change, detected)
