"""A site's private data and its own prototypes (``SiteData``), and LocalUpdate on them.

What a site keeps between rounds is only its prototypes (the server never needs them; a
model kind without prototypes, ``fedskill.model``, keeps nothing); the shared
encoder and policy weights arrive from the server every round. Training randomness comes
from generators seeded by (run seed, round, client), so any round can be replayed exactly,
which is what makes ``--resume`` give the same result as an uninterrupted run.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from fedskill.config import Config
from fedskill.data.segments import SegmentSet, UnitBatch, shuffled_segment_batches
from fedskill.data.types import Dynamics, Trajectory
from fedskill.gail_acil import AdversarialStep
from fedskill.losses import fedskill_loss
from fedskill.model import GAILModel, ImitationModel
from fedskill.updates import LocalUpdate
from fedskill.weights import get_shared_vector, set_shared_vector, shared_parameters


@dataclass
class SiteData:
    """One site's (a hospital's) training, validation and test data and its prototypes; it
    never leaves the site (its party, ``fedskill.rounds.site.FederationSite``, holds it)."""

    id: int
    train_trajectories: list[Trajectory]
    test_trajectories: list[Trajectory]
    train_segments: SegmentSet
    prototypes: np.ndarray | None  # (k, h), this client's own, never sent in the clear; None: the model has none
    # FedAvg weight n_c, uploaded (masked) with the weights: the number of training
    # trajectories, or in a DP run the site's public size (the count itself is not DP).
    fedavg_weight: float
    # Scored after every round for the site's training curves (fedskill.training_curves), never trained on.
    validation_trajectories: list[Trajectory] = field(default_factory=list)
    # The source's world, public, for the adversarial kinds' rollouts; None: the source has none.
    dynamics: Dynamics | None = None


def round_generators(seed: int, round_index: int, client_id: int) -> np.random.Generator:
    """Non-secret training randomness (batch order, Gumbel noise), replayable per round."""
    torch.manual_seed(int(np.random.SeedSequence([seed, round_index, client_id]).generate_state(1)[0]))
    return np.random.default_rng([seed, round_index, client_id])


def local_update(
    client: SiteData,
    model: ImitationModel,
    global_shared: np.ndarray,
    config: Config,
    round_index: int,
    on_step: Callable[[float], None] = lambda loss: None,
) -> LocalUpdate:
    """E local epochs of Adam on L (plus FedProx's mu/2 ||w - W||^2 when selected); for
    the adversarial kinds, L is the step of ``fedskill.gail_acil``."""
    rng = round_generators(config.seed, round_index, client.id)
    set_shared_vector(model, global_shared)
    model.load_prototypes(client.prototypes)
    anchor = [p.detach().clone() for p in shared_parameters(model)]
    optimizer = torch.optim.Adam(model.parameter_groups(config.federation.lr))
    proximal = config.federation.mu if config.federation.algorithm == "fedprox" else 0.0
    segments, batch_loss = _objective(client, model, config, rng)
    model.train()
    for _ in range(config.federation.local_epochs):
        for batch in shuffled_segment_batches(segments, config.federation.batch_size, rng):
            loss = batch_loss(batch)
            if proximal:
                loss = loss + proximal / 2 * sum((p - a).pow(2).sum() for p, a in zip(shared_parameters(model), anchor))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            on_step(loss.item())
    return LocalUpdate(shared=get_shared_vector(model), prototypes=model.trained_prototypes())


def _objective(
    client: SiteData, model: ImitationModel, config: Config, rng: np.random.Generator
) -> tuple[SegmentSet, Callable[[UnitBatch], torch.Tensor]]:
    """The segments a local epoch runs over, and the loss of one batch of them: the
    losses of paper section 3.2.4, or the adversarial step of GAIL and ACIL."""
    if not isinstance(model, GAILModel):

        def imitation(batch: UnitBatch) -> torch.Tensor:
            return fedskill_loss(model(batch.windows), batch, model.prototypes, config.loss).total

        return client.train_segments, imitation
    if client.dynamics is None:
        raise ValueError(f"{type(model).__name__} needs the source's dynamics; client {client.id} has none")
    step = AdversarialStep.of(
        model,
        client.train_trajectories,
        client.train_segments,
        client.dynamics,
        config.model,
        config.data.segment_length,
        rng,
    )
    return step.expert, step.loss
