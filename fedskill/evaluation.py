"""Table 3's metrics of a site's models and the source's exact references, on its own test split.

Global: the federated model before projection (W^g with the client's aligned prototypes,
or the averaged prototypes). Local: the same after the client's local projection. A
model kind without prototypes has no projection: its local model is the global one.
Every row is scored on the steps of the client's test trajectories the source evaluates
on (``SourceMetadata.evaluated``: all of them, or the survivors), the references on
exactly the same steps as the models; each reference is a row of its own name
(grid-world: ``oracle`` and ``window_bayes``).
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch

from fedskill.config import Config
from fedskill.data.splits import action_share
from fedskill.data.types import ReferencePredictor, SourceMetadata, Trajectory
from fedskill.data.windows import scored_steps
from fedskill.explain.prototypes import prototype_counts
from fedskill.local_update import SiteData
from fedskill.metrics import action_metrics, mean_metrics
from fedskill.model import ImitationModel
from fedskill.projection import Projection
from fedskill.weights import set_shared_vector


def _model_metrics(
    model: ImitationModel, shared: np.ndarray, prototypes: np.ndarray | None, windows: np.ndarray, actions: np.ndarray
) -> dict[str, float]:
    set_shared_vector(model, shared)
    model.load_prototypes(prototypes)
    probs = model.action_probabilities(torch.from_numpy(windows)).numpy()
    return action_metrics(actions, probs)


def evaluate_client(
    model: ImitationModel,
    shared: np.ndarray,
    client: SiteData,
    projection: Projection | None,
    config: Config,
    metadata: SourceMetadata,
) -> dict:
    """One client's rows of ``evaluate``, computed from its own data alone: at its site in a
    deployment. ``projection`` is None for a model kind without prototypes."""
    evaluated = metadata.evaluated(client.test_trajectories)
    windows, actions = scored_steps(evaluated, config.data.segment_length)
    global_metrics = _model_metrics(model, shared, client.prototypes, windows, actions)
    if client.prototypes is None:  # a model kind without prototypes: no projection, one model
        local_metrics, counts = global_metrics, {}
    elif projection is None:
        raise ValueError(f"client {client.id} has prototypes but no projection to evaluate")
    else:
        local_metrics = _model_metrics(model, shared, projection.prototypes, windows, actions)
        counts = {"prototypes": prototype_counts(client.prototypes, projection).as_dict()}
    return {
        "global": global_metrics,
        "local": local_metrics,
        **counts,
        # The client's own description of its data: in its metrics, never in an upload.
        "data": {
            "train_trajectories": len(client.train_trajectories),
            "test_trajectories": len(client.test_trajectories),
            "action_share": action_share(client.train_trajectories, metadata.n_actions),
        },
    }


def reference_scores(
    references: Sequence[ReferencePredictor], test: Sequence[Trajectory], config: Config, metadata: SourceMetadata
) -> dict[str, dict[str, float]]:
    """Each reference's metrics on exactly the steps ``evaluate_client`` scores a client's
    models on, of its ``test`` trajectories."""
    evaluated = metadata.evaluated(test)
    m = config.data.segment_length
    _windows, actions = scored_steps(evaluated, m)
    return {reference.name: action_metrics(actions, reference.predict(evaluated, m)) for reference in references}


def summarize_metrics(rows: Mapping[str, dict], references: Sequence[Mapping[str, dict[str, float]]]) -> dict:
    """metrics.json from every client's rows (client id -> ``evaluate_client``) and each
    client's reference scores: the clients' average Global and Local, and each reference's."""
    names = list(references[0]) if references else []
    return {
        "average": {kind: mean_metrics([row[kind] for row in rows.values()]) for kind in ("global", "local")},
        "clients": dict(rows),
        **{name: mean_metrics([scores[name] for scores in references]) for name in names},
    }
