"""A federation built from a data source: each site's data split, its client, the
initial model and the server's initial state, all from the configuration."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from fedskill.config import Config, ConfigError, dp_model_settings
from fedskill.config.dp_plan import public_units
from fedskill.data.segments import segment_trajectories
from fedskill.data.source import SOURCES
from fedskill.data.splits import (
    MAX_DIRICHLET_DRAWS,
    NoPartitionFound,
    dirichlet_partition,
    partition,
    split_trajectories,
)
from fedskill.data.types import Dynamics, SourceData, SourceMetadata, Trajectory
from fedskill.local_update import SiteData
from fedskill.model import ImitationModel, build_model
from fedskill.rounds.server_state import ServerState
from fedskill.weights import get_shared_vector


@dataclass
class Federation:
    config: Config
    model: ImitationModel  # a workspace module of the kind model.kind: weights are loaded into it per client
    clients: list[SiteData]
    server: ServerState
    source: SourceData  # the data drawn: its names, evaluation subset, exact references, notes


def load_source(config: Config) -> SourceData:
    """The configured data source's draw for ``data.seed``."""
    data = config.data
    return SOURCES[data.source](**data.source_settings()).load(data.seed)


def source_dynamics(config: Config) -> Dynamics | None:
    """The configured source's world, public: what a deployed site plays the adversarial
    baselines' policy in, without the source's draw."""
    data = config.data
    return SOURCES[data.source](**data.source_settings()).dynamics()


Parts = tuple[list[Trajectory], list[Trajectory], list[Trajectory]]  # a client's training, validation, test


def client_trajectories(source: SourceData, config: Config) -> list[Parts]:
    """Each client's training, validation and test trajectories.

    A source that assigns its trajectories to sites gives client i site i's, split into
    training, validation and test within the site, as that hospital would split its own.
    Otherwise all trajectories are split, and the training and the test part are each
    partitioned among the clients (``federation.partition``): at random in equal sizes
    (iid), or label-skewed (dirichlet), with the same client shares of each mean-action bin
    in both parts, so that each client's test set is drawn like its training set. The
    validation part (it serves the training curves only) is partitioned at random; one too
    small for every client to get one leaves them all empty.
    """
    fed = config.federation
    n = fed.clients
    if source.n_sites is None:
        train, validation, test = split_trajectories(source.trajectories, seed=config.data.seed)
        if len(test) < n:  # the test part is the smaller one
            raise ConfigError(
                f"federation.clients {n}: {len(source.trajectories)} trajectories give {len(test)} test "
                f"trajectories, fewer than one per client; ask the source for more"
            )
        validation_parts = partition(validation, n, seed=config.seed) if len(validation) >= n else [[]] * n
        if fed.partition == "iid":
            train_parts, test_parts = partition(train, n, seed=config.seed), partition(test, n, seed=config.seed)
        else:
            try:
                train_parts, test_parts = dirichlet_partition((train, test), n, fed.dirichlet_alpha, seed=config.seed)
            except NoPartitionFound:
                raise ConfigError(
                    f"federation.partition dirichlet: none of {MAX_DIRICHLET_DRAWS} draws of Dirichlet("
                    f"{fed.dirichlet_alpha:g}) shares gave each of the {n} clients a training and a test trajectory; "
                    "raise federation.dirichlet_alpha, or ask the source for more trajectories"
                ) from None
        return list(zip(train_parts, validation_parts, test_parts))
    if fed.partition == "dirichlet":
        raise ConfigError(
            f"federation.partition dirichlet: data.source {config.data.source} assigns its trajectories to "
            f"{source.n_sites} sites, and each site keeps its own; remove federation.partition to train on the sites"
        )
    if source.n_sites != n:
        raise ConfigError(
            f"federation.clients {n}: data.source {config.data.source} assigns its trajectories to "
            f"{source.n_sites} sites, and each site is one client"
        )
    parts = []
    for site in range(n):
        held = [t for t in source.trajectories if t.site == site]
        train, validation, test = split_trajectories(held, seed=config.data.seed)
        if not train or not test:
            raise ConfigError(f"site {site} holds {len(held)} trajectories, too few for a training and a test part")
        parts.append((train, validation, test))
    return parts


def build_federation(config: Config, parts: list[Parts] | None = None) -> Federation:
    """The configured federation; ``parts``, if given, are the clients' training, validation
    and test trajectories of the source's draw in place of ``client_trajectories`` (a benchmark trains
    one client of a federation alone on exactly its own split)."""
    source = load_source(config)
    if parts is None:
        parts = client_trajectories(source, config)
    meta = source.metadata
    check_evaluated(parts, meta)
    model = new_model(config, meta.n_features, meta.n_actions)
    initial = initial_prototypes(model)
    clients = [make_client(i, part, config, meta, initial, source.dynamics) for i, part in enumerate(parts)]
    return Federation(config, model, clients, initial_server(model, config), source)


def check_evaluated(parts: Sequence[Parts], metadata: SourceMetadata) -> None:
    """Refuse clients none of whose test trajectories the metrics are computed on."""
    for i, (_train, _validation, test) in enumerate(parts):
        if not metadata.evaluated(test):
            raise ConfigError(
                f"client {i}'s {len(test)} test trajectories include none of those the metrics are "
                f"computed on ({metadata.evaluation_subset}); ask the source for more trajectories"
            )


def new_model(config: Config, n_features: int, n_actions: int) -> ImitationModel:
    """The run's initial model, the same for the server and every site: it depends only on
    the configuration (its seed) and the data's public shape."""
    torch.manual_seed(config.seed)
    return build_model(dp_model_settings(config), config.data.segment_length, n_features, n_actions)


def initial_prototypes(model: ImitationModel) -> np.ndarray | None:
    """Round 0 starts every client, and the clustering, from the initial model's prototypes
    (none for a model kind without prototypes)."""
    return None if model.prototypes is None else model.prototypes.detach().double().numpy()


def make_client(
    i: int,
    part: Parts,
    config: Config,
    metadata: SourceMetadata,
    initial: np.ndarray | None,
    dynamics: Dynamics | None = None,
) -> SiteData:
    """SiteData ``i`` of the run, on its training, validation and test trajectories ``part``;
    ``dynamics``: the source's, for the model kinds that roll out a policy (gail, acil)."""
    train, validation, test = part
    # A DP run weights every site by its public size: the true count is not DP.
    public_weight = float(public_units(config)) if config.dp.epsilon is not None else None
    return SiteData(
        id=i,
        train_trajectories=train,
        test_trajectories=test,
        train_segments=segment_trajectories(train, config.data.segment_length),
        prototypes=None if initial is None else initial.copy(),
        fedavg_weight=public_weight or float(len(train)),
        validation_trajectories=metadata.evaluated(validation),  # scored like the test part
        dynamics=dynamics,
    )


def initial_server(model: ImitationModel, config: Config) -> ServerState:
    """The server before round 1: the initial model's W^g and P^g."""
    initial = initial_prototypes(model)
    return ServerState(rounds_done=0, shared=get_shared_vector(model), centroids=_initial_centroids(initial, config))


def _initial_centroids(initial: np.ndarray | None, config: Config) -> np.ndarray | None:
    """The server's P^g: K centroids to align k prototypes per client, or k averaged ones."""
    if initial is None:
        return None
    averaged = config.federation.prototype_aggregation == "average"
    return initial.copy() if averaged else initial[: config.federation.clusters].copy()
