"""LocalUpdate with DP-SGD: the private counterpart of ``fedskill.local_update.local_update``.

One ``PrivateTrainer`` per client, created once and kept for the whole run (its privacy
state travels with the run's checkpoints through ``state_dict``). Each round it

1. asks the budget guard whether the round's planned steps fit in the target epsilon;
   if not, it trains nothing and uploads nothing (``local_update`` returns None);
2. takes ``local_epochs x steps_per_epoch`` DP-SGD steps, each on a Poisson sample of
   privacy units (trajectories by default, segments as the weaker option), batched with
   ``trajectory_batch`` / ``segment_batch``; an empty sample is a noise-only step;
3. records the round for the ledger (``ledger_fields``).

The loss in DP mode (every data-dependent term a sum of per-unit terms; docs/dp.md):

    L = 1/B * sum_{u in batch} l(u)  +  l3 L_d / (k (k - 1))  [+ mu/2 ||w - W||^2]
    l(u) = mean_{steps of u} CE  +  l1 mean_{segments of u} min_i ||r - p_i||^2
           +  l2 / k * sum_i min_{segments s of u} ||p_i - r_s||^2

with l2 = ``dp.evidence_weight`` (``dp_loss_settings``). A model kind without prototypes
(bc, convbc) has l(u) = mean_{steps of u} CE and no L_d. GAIL's DP-SGD step trains its
discriminator, l(u) = mean_{steps of u} -log D(s, a); ACIL's trains both of its
discriminators, l(u) = mean_{steps of u} -log D(s, a) for a positive unit and
mean_{steps of u} -log(1 - C(s, a)) for a negative one (``PrivateTrainer._adversarial_steps``).

B is the *expected* number of units per batch, a constant. l(u) is the mean-reduction
loss of the paper (without L_d) on a batch made of u alone; each term is normalised by
u's own counts, which depend on u only. The paper's L_e takes, for each prototype, the
minimum over the whole batch, so one unit's presence changes every other unit's
gradient; its replacement takes the minimum over the unit's own segments: each unit
pulls each prototype towards the unit's closest segment. L_d and the FedProx term read no
data: their gradients are added after clipping and noising (``SecureDPOptimizer``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, Callable

import numpy as np
import torch
from tqdm import tqdm

from fedskill.config import Config, ConfigError, LossConfig, dp_loss_settings
from fedskill.config.dp_plan import run_delta, site_delta_problem, training_plan
from fedskill.data.segments import SegmentSet, UnitBatch, segment_batch, trajectory_batch
from fedskill.gail_acil import (
    Rollouts,
    discriminator_inputs,
    discriminator_unit_losses,
    generated_loss,
    policy_loss,
    roll_out,
)
from fedskill.local_update import LocalUpdate, SiteData, round_generators
from fedskill.losses import (
    clustering_loss,
    diversity_loss,
    imitation_loss,
    last_step,
    nearest_segment_distance,
    per_row_sum,
)
from fedskill.model import GAILModel, ImitationModel, ModelOutput, PrototypeLayer
from fedskill.weights import get_shared_vector, set_shared_vector, shared_parameters
from privacy.dp import PrivacyEngine, SecureRandom
from privacy.dp.grad_sample import per_unit_gradients, register_grad_sampler, set_grad_samples


@dataclass(frozen=True)
class UnitBatcher:
    """How a site's training segments are handled in one kind of privacy unit
    (``dp.privacy_unit``): how many units they hold, and the batch of the sampled ones."""

    count: Callable[[SegmentSet], int]
    batch: Callable[[SegmentSet, np.ndarray], UnitBatch]


PRIVACY_UNITS: dict[str, UnitBatcher] = {
    # Rows as wide as a typical trajectory: the rare long one continues in an extra row
    # instead of padding every row of the batch to its length.
    "trajectory": UnitBatcher(
        lambda s: s.n_trajectories, lambda s, index: trajectory_batch(s, index, s.typical_row_width)
    ),
    "segment": UnitBatcher(lambda s: s.n_segments, segment_batch),
}


# --- the decomposable loss -----------------------------------------------------------------


def unit_losses(output: ModelOutput | torch.Tensor, batch: UnitBatch, config: LossConfig) -> torch.Tensor:
    """l(u) for every unit u of the batch, shape (U,): its L_im + l1 L_c + l2 L_e, each
    mean-reduced over the unit's own steps, segments and the k prototypes (L_im alone for
    a model without prototypes). For GAIL and ACIL, whose DP-SGD differentiates the
    discriminators (``output``: their logits at every step slot), the terms of their losses
    that read the site's data."""
    if isinstance(output, torch.Tensor):
        return discriminator_unit_losses(output, batch)
    per_unit = batch.per_unit
    imitation = per_unit(imitation_loss(output, batch)) / per_unit(per_row_sum(batch.step_mask))
    if output.distance is None:
        return imitation
    distance = last_step(output.distance, batch)
    mask = batch.segment_mask
    k = distance.shape[-1]
    return (
        imitation
        + config.l1 * per_unit(clustering_loss(distance, mask)) / per_unit(per_row_sum(mask))
        + config.l2 * per_unit(nearest_segment_distance(distance, mask), "amin").sum(-1) / k
    )


def data_independent_loss(
    model: ImitationModel, config: LossConfig, proximal: float, anchor: list[torch.Tensor]
) -> torch.Tensor:
    """l3 L_d (mean-reduced, as in ``fedskill_loss``; none without prototypes) plus FedProx's
    mu/2 ||w - W||^2. Without prototypes and FedProx it is a constant 0, which the trainer
    does not pass to the optimizer (it has no gradient)."""
    prototypes = model.prototypes
    loss = torch.zeros(())
    if prototypes is not None:
        k = len(prototypes)
        loss = config.l3 * diversity_loss(prototypes, config.d_min) / max(k * (k - 1), 1)
    if proximal:
        loss = loss + proximal / 2 * sum((p - a).pow(2).sum() for p, a in zip(shared_parameters(model), anchor))
    return loss


UnitLosses = Callable[[Any, UnitBatch, LossConfig], torch.Tensor]  # the model's output, or discriminator logits


def unit_gradients(
    model: ImitationModel, config: LossConfig, batch: UnitBatch, losses: UnitLosses | None = None
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Each unit's gradient of its DP loss l(u) and the losses (U,): what a DP-SGD step
    clips and noises, and what the start-up self-test checks. ``losses`` replaces l(u)
    only for the self-test's negative controls; None is the trainer's own ``unit_losses``."""
    loss = unit_losses if losses is None else losses
    if isinstance(model, GAILModel):  # only the discriminators read the site's data (fedskill.gail_acil)
        inputs = discriminator_inputs(model, batch)
        return per_unit_gradients(
            model.discriminators(), inputs, lambda logits: loss(logits, batch, config), batch.continues
        )
    return per_unit_gradients(model, batch.windows, lambda output: loss(output, batch, config), batch.continues)


@register_grad_sampler(PrototypeLayer)
def prototype_grad_sample(
    layer: PrototypeLayer, representation: torch.Tensor, outputs: list, grads: list
) -> dict[str, torch.Tensor]:
    """P's per-row gradient, through both places the layer uses it (e = sim^T P and
    d_i = ||r - p_i||^2), summed over everything in the row:

        dl/dP = sum sim (dl/de)^T  -  2 sum (dl/dd_i) (r - p_i)

    dl/dd is the distances' whole gradient, the path through the softmax included."""
    skill_grad, distance_grad, _ = grads
    similarity = outputs[2].detach()
    prototypes = layer.prototypes.detach()
    n_rows, k = len(representation), len(prototypes)
    through_skill = torch.einsum("r...k,r...h->rkh", similarity, skill_grad)
    pull = torch.einsum("r...k,r...h->rkh", distance_grad, representation)
    weight = distance_grad.reshape(n_rows, -1, k).sum(1)
    return {"prototypes": through_skill - 2 * (pull - weight[..., None] * prototypes)}


# --- the trainer ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RoundSteps:
    """The DP-SGD steps one client took in a round, or why it took none: what its
    ``dp_round`` ledger entry records."""

    steps: int
    skipped: bool
    reason: str  # "trained", or why the round was skipped


class PrivateTrainer:
    """DP LocalUpdate for one client, for the whole run.

    ``config`` is the run's configuration; ``config.dp.epsilon`` must be set. ``random``
    is for tests only (a keyed, reproducible CSPRNG); by default the key comes from
    ``os.urandom``, so DP runs are not bit-reproducible, by design.
    """

    def __init__(self, client: SiteData, config: Config, random: SecureRandom | None = None) -> None:
        dp = config.dp
        if dp.epsilon is None:
            raise ValueError("PrivateTrainer needs dp.epsilon; without it train non-privately")
        if config.loss.reduction != "mean":
            raise ValueError("DP-SGD supports loss.reduction 'mean' only (per-unit means, see docs/dp.md)")
        self.client = client
        self.config = config
        self.unit = PRIVACY_UNITS[dp.privacy_unit]
        # The units this client actually holds: only its Poisson sampler reads the count.
        self.n_units = self.unit.count(client.train_segments)
        if (problem := site_delta_problem(config, client.id, self.n_units)) is not None:
            raise ConfigError(problem)  # before anything is trained; the message names no size
        self.engine = PrivacyEngine(
            target_epsilon=dp.epsilon,
            delta=run_delta(config),
            max_grad_norm=dp.max_grad_norm,
            plan=training_plan(config),
            privacy_unit=dp.privacy_unit,
            mechanism=dp.accountant,
            random=random,
        )
        self._rounds: dict[int, RoundSteps] = {}

    @property
    def epsilon(self) -> float:
        return self.engine.epsilon

    @property
    def delta(self) -> float:
        return self.engine.delta

    def local_update(
        self,
        model: ImitationModel,
        global_shared: np.ndarray,
        round_index: int,
        on_step: Callable[[float], None] = lambda loss: None,
    ) -> LocalUpdate | None:
        """One round of DP-SGD from W^g and the client's prototypes; None = nothing to send.

        The losses passed to ``on_step`` are computed from the data without noise: a
        local progress display, never released.
        """
        decision = self.engine.check_round()
        if not decision.allowed:
            self._rounds[round_index] = RoundSteps(0, True, decision.reason)
            # Said even without a progress bar: the client stops contributing to the model.
            tqdm.write(
                f"round {round_index + 1}/{self.config.federation.rounds}: client {self.client.id} does not train "
                f"({decision.reason})"
            )
            return None
        config, engine = self.config, self.engine
        dp, fed = config.dp, config.federation
        rng = round_generators(config.seed, round_index, self.client.id)  # Gumbel noise, the rollouts
        set_shared_vector(model, global_shared)
        model.load_prototypes(self.client.prototypes)
        anchor = [p.detach().clone() for p in shared_parameters(model)]
        proximal = fed.mu if fed.algorithm == "fedprox" else 0.0
        if isinstance(model, GAILModel):
            steps = self._adversarial_steps(model, rng, proximal, dict(zip(shared_parameters(model), anchor)), on_step)
            self._rounds[round_index] = RoundSteps(steps, False, "trained")
            return LocalUpdate(shared=get_shared_vector(model), prototypes=None)
        # A model without prototypes trained with FedAvg has no term that reads no data.
        has_data_independent_loss = model.has_prototypes or proximal > 0
        optimizer = engine.make_optimizer(
            torch.optim.Adam(model.parameters(), lr=dp.lr if dp.lr is not None else fed.lr),
            partial(data_independent_loss, model, config.loss, proximal, anchor) if has_data_independent_loss else None,
        )
        loss_config = dp_loss_settings(config)
        model.train()
        steps = 0
        for _ in range(engine.plan.steps_per_round):
            batch = self.unit.batch(self.client.train_segments, engine.sample_units(self.n_units))
            grads, unit_losses = unit_gradients(model, loss_config, batch)
            set_grad_samples(model, grads)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            engine.spend(1)  # counted as soon as taken, before anything can be released
            steps += 1
            on_step(float(unit_losses.sum()) / engine.plan.expected_batch_units)
        self._rounds[round_index] = RoundSteps(steps, False, "trained")
        return LocalUpdate(shared=get_shared_vector(model), prototypes=model.trained_prototypes())

    def _adversarial_steps(
        self,
        model: GAILModel,
        rng: np.random.Generator,
        proximal: float,
        start: dict[torch.nn.Parameter, torch.Tensor],
        on_step: Callable[[float], None],
    ) -> int:
        """GAIL's and ACIL's round under DP: each step, a DP-SGD step of the discriminators,
        whose terms on the site's units are the only ones to read its data (per unit, clipped
        and noised); their terms on the policy's rollouts, which read no site data, are added
        after the noise, with FedProx's on the discriminators. Then a plain step of the
        policy on the rollouts' reward from the discriminators: post-processing."""
        config, engine, client = self.config, self.engine, self.client
        assert client.dynamics is not None, "the configuration check refuses gail and acil without dynamics"
        dp, fed = config.dp, config.federation
        discriminators = model.discriminators()
        discriminator = list(discriminators.parameters())
        policy = list(model.policy.parameters())

        def proximal_term(params: list[torch.nn.Parameter]) -> torch.Tensor:
            return proximal / 2 * sum(((p - start[p]).pow(2).sum() for p in params), torch.zeros(()))

        latest: list[Rollouts] = []  # this step's rollouts, for the term added after the noise
        optimizer = engine.make_optimizer(
            torch.optim.Adam(discriminator, lr=dp.lr if dp.lr is not None else fed.lr),
            lambda: generated_loss(model, latest[-1]) + proximal_term(discriminator),
        )
        policy_optimizer = torch.optim.Adam(policy, lr=model.policy_lr)
        loss_config = dp_loss_settings(config)
        model.train()
        for step in range(engine.plan.steps_per_round):
            latest[:] = [roll_out(model, client.dynamics, config.model.rollouts, rng)]
            batch = self.unit.batch(client.train_segments, engine.sample_units(self.n_units))
            grads, unit_losses = unit_gradients(model, loss_config, batch)
            set_grad_samples(discriminators, grads)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            engine.spend(1)  # counted as soon as taken, before anything can be released
            pg = policy_loss(model, latest[-1], config.model.discount) + proximal_term(policy)
            policy_optimizer.zero_grad()
            pg.backward()
            policy_optimizer.step()
            on_step(float(unit_losses.sum()) / engine.plan.expected_batch_units)
        return engine.plan.steps_per_round

    def ledger_fields(self, round_index: int) -> dict[str, Any]:
        """The ``dp_round`` ledger entry for ``round_index``; a round this trainer was not
        asked to train (the client dropped out) is recorded as skipped, spending nothing."""
        taken = self._rounds.get(round_index, RoundSteps(0, True, "did not train (dropped out)"))
        return self.engine.record(self.client.id, round_index, taken.steps, taken.skipped, taken.reason).fields()

    def state_dict(self) -> dict[str, Any]:
        return self.engine.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.engine.load_state_dict(state)
