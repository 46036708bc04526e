"""The start-up decomposability self-test of a DP run (docs/dp.md; audit check 5).

DP-SGD's guarantee needs every data-dependent loss term to be a sum of per-unit terms.
Before any training, each DP run checks this on its own first client's data, through the
trainer's own ``unit_gradients`` and batches: a unit's gradient must not change when its
batch companions are replaced by others, and by a different number of others.

The batches are of the run's own sizes, from its plan alone (``batch_sizes``): the
expected number of units a Poisson-sampled step holds, and one standard deviation of that
sampling more. A loss that couples units only in batches as large as the run's (one
divided by max(U, 8), say) then cannot pass. In every other pair, the two batches share a
trajectory longer than a row where the client has one (the trainer's rows are as wide as a
typical trajectory, and a longer one continues in an extra row), so that continued rows,
and a loss divided by the realised number of rows, are covered too. In each of TRIALS
pairs of batches, the units the two batches share are compared: about half of the smaller
one.

A check that cannot fail proves nothing, so the same comparison runs on losses that do
couple units, and each must be caught: the paper's L_e (a minimum over the whole batch),
and the DP loss divided by the realised number of units, by the realised number of rows,
and by max(U, 8), each looked for in up to CONTROL_TRIALS pairs. A model without
prototypes (bc, convbc, gail, acil) has no L_e, so only the other three apply to it.

What the ledger gets is ``fedskill.rounds.site.selftest_record(result)``: pass/fail, the
relative change, the tolerance, the companion set sizes (the plan's, never the data's)
and how many units were compared. No unit index, gradient entry or loss value: those are
computed from the client's data without noise.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from fedskill.config import Config, LossConfig, dp_loss_settings
from fedskill.config.dp_plan import training_plan
from fedskill.data.segments import SegmentSet, UnitBatch
from fedskill.dp_client import PRIVACY_UNITS, UnitLosses, unit_gradients, unit_losses
from fedskill.losses import evidence_loss, last_step
from fedskill.model import ImitationModel, ModelOutput
from privacy.dp.calibration import TrainingPlan

# Pairs of batches compared for the DP loss; the units a pair shares are all compared.
TRIALS = 4
# Pairs a coupled control is looked for in, one after the other until it is seen. The
# paper's L_e moves a unit's gradient only when the unit holds some prototype's nearest
# segment in one batch and not in the other, which a pair shows with probability about 0.3
# for one prototype, 0.5 for two to four (measured, 40 seeds each): 32 pairs miss it about
# once in 1e5 runs with one prototype. The other controls are seen in the first pair.
CONTROL_TRIALS = 32
TOLERANCE = 1e-5  # largest relative change of the unit's gradient still read as float noise
FLOORED_AT = 8  # the floored control's least divisor: max(U, 8)


def batch_sizes(plan: TrainingPlan) -> tuple[int, int]:
    """The self-test's two batch sizes in units, from public figures only: the units a step
    of the plan holds in expectation (rounded), and one standard deviation of Poisson
    sampling more (sqrt of the expectation, rounded up), at least FLOORED_AT + 1 so that the
    floored control is coupled at every plan."""
    expected = plan.sample_rate * plan.public_units
    smaller = max(1, math.floor(expected + 0.5))
    return smaller, max(smaller + max(1, math.ceil(math.sqrt(expected))), FLOORED_AT + 1)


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


def realised_rows_mean(output: ModelOutput, batch: UnitBatch, config: LossConfig) -> torch.Tensor:
    """The DP loss divided by the realised number of rows, continued rows included: a
    coupled loss."""
    return unit_losses(output, batch, config) / len(batch.windows)


def floored_batch_mean(output: ModelOutput, batch: UnitBatch, config: LossConfig) -> torch.Tensor:
    """The DP loss divided by max(U, FLOORED_AT): coupled only in batches of more units."""
    losses = unit_losses(output, batch, config)
    return losses / max(len(losses), FLOORED_AT)


NEGATIVE_CONTROLS: dict[str, UnitLosses] = {
    "batch-minimum L_e (the paper's)": batch_minimum_evidence,
    "divided by the realised batch size": realised_batch_mean,
    "divided by the realised number of rows": realised_rows_mean,
    f"divided by max(U, {FLOORED_AT})": floored_batch_mean,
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
    relative_change: float  # max over compared units of max |g_1 - g_2| / max |g_1|, for the DP loss
    controls_detected: dict[str, bool]  # control name -> its change exceeded the tolerance
    companion_sizes: tuple[int, int]  # each compared unit's companions in the two batches: from the plan
    units_compared: int  # over all pairs of batches: from the plan

    def summary(self) -> str:
        missed = [name for name, seen in self.controls_detected.items() if not seen]
        smaller, larger = self.companion_sizes
        return (
            f"a unit's gradient changed by {self.relative_change:.1e} of its size (tolerance {TOLERANCE:.0e})"
            f" when its {smaller} batch companions were replaced by {larger} ({self.units_compared} units"
            f" compared in {TRIALS} pairs of batches)"
            + (f"; the check missed the coupled control(s): {', '.join(missed)}" if missed else "")
        )


@dataclass(frozen=True)
class _Trial:
    """Two batches of units, in an order of their own, and where each holds the units both
    share (compared)."""

    batches: tuple[np.ndarray, np.ndarray]  # unit indices of each batch
    shared: tuple[np.ndarray, np.ndarray]  # the shared units' positions in each, in the same unit order


def _relative_change(
    model: ImitationModel,
    segments: SegmentSet,
    config: Config,
    losses: UnitLosses | None,
    trials: list[_Trial],
    stop_above: float = math.inf,
) -> float:
    """The most any shared unit's gradient moves between the two batches of its trial,
    relative to its size; the trials stop once it exceeds ``stop_above``."""
    make_batch = PRIVACY_UNITS[config.dp.privacy_unit].batch
    loss_config = dp_loss_settings(config)
    worst = 0.0
    for trial in trials:
        first, second = (
            unit_gradients(model, loss_config, make_batch(segments, index), losses)[0] for index in trial.batches
        )
        at_first, at_second = (torch.from_numpy(positions) for positions in trial.shared)
        change = torch.stack(
            [(first[k][at_first] - second[k][at_second]).flatten(1).abs().amax(1) for k in first]
        ).amax(0)
        scale = torch.stack([first[k][at_first].flatten(1).abs().amax(1) for k in first]).amax(0)
        # A unit whose gradient is zero may only stay zero.
        relative = torch.where(scale > 0, change / scale, torch.where(change > 0, math.inf, 0.0))
        worst = max(worst, float(relative.max()))
        if worst > stop_above:
            break
    return worst


def _continued_units(segments: SegmentSet, privacy_unit: str) -> np.ndarray:
    """The units the trainer's batches continue in an extra row: trajectories longer than a
    row (``fedskill.dp_client.PRIVACY_UNITS``); a segment never continues."""
    if privacy_unit != "trajectory":
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.diff(segments.unit_offsets) > segments.typical_row_width)


def _trials(n_units: int, sizes: tuple[int, int], continued: np.ndarray, seed: int) -> list[_Trial]:
    """CONTROL_TRIALS pairs of batches of ``sizes`` units that share ceil(smaller / 2) units,
    in every other pair one of them a continued unit where there is one (not in every pair:
    a rare long trajectory that holds a prototype's nearest segment would then be shared
    by every pair, and the batch-minimum control never seen). The other units of the two
    batches are distinct where the client holds enough units (else the larger batch takes
    some of the smaller one's again). Each batch is in an order of its own: a minimum over
    the batch that breaks ties by position must not always fall on a shared unit. Which
    units are compared is not secret and never recorded."""
    smaller, larger = sizes
    n_shared = -(-smaller // 2)
    rng = np.random.default_rng(seed)
    trials = []
    for trial in range(CONTROL_TRIALS):
        order = rng.permutation(n_units)
        if len(continued) and trial % 2 == 0:
            lead = continued[rng.integers(len(continued))]
            order = np.concatenate([[lead], order[order != lead]])
        shared, rest = order[:n_shared], order[n_shared:]
        own = rest[(smaller - n_shared + np.arange(larger - n_shared)) % len(rest)]
        first, second = rng.permutation(order[:smaller]), rng.permutation(np.concatenate([shared, own]))
        trials.append(_Trial((first, second), (_positions(first, shared), _positions(second, shared))))
    return trials


def _positions(batch: np.ndarray, units: np.ndarray) -> np.ndarray:
    """Where each of ``units`` is in ``batch`` (which holds each unit once)."""
    sorter = np.argsort(batch)
    return sorter[np.searchsorted(batch, units, sorter=sorter)]


def decomposability_selftest(model: ImitationModel, segments: SegmentSet, config: Config) -> SelftestResult:
    sizes = batch_sizes(training_plan(config))
    n_units = PRIVACY_UNITS[config.dp.privacy_unit].count(segments)
    if n_units < sizes[1]:
        raise SelftestError(
            f"the DP self-test needs at least {sizes[1]} {config.dp.privacy_unit}s at a site (a batch of the run's "
            "expected size and one standard deviation more), and this one holds fewer: lower dp.expected_batch_units"
        )
    trials = _trials(n_units, sizes, _continued_units(segments, config.dp.privacy_unit), config.seed)
    change = _relative_change(model, segments, config, None, trials[:TRIALS])
    detected = {
        name: _relative_change(model, segments, config, control, trials, stop_above=TOLERANCE) > TOLERANCE
        for name, control in negative_controls(model).items()
    }
    return SelftestResult(
        passed=change <= TOLERANCE and all(detected.values()),
        relative_change=change,
        controls_detected=detected,
        companion_sizes=(sizes[0] - 1, sizes[1] - 1),
        units_compared=TRIALS * len(trials[0].shared[0]),
    )
