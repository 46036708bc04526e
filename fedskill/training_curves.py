"""Training curves, recorded at each site after every round: what ``explain`` plots.

After round r, each client scores the model it starts round r + 1 from (the new global
weights W^g with its own prototypes after the match) on its own data:

- each loss term of paper section 3.2.4 (``fedskill.losses.fedskill_loss``, with the run's
  reduction and weights; a DP run's l2 is ``dp.evidence_weight``), as its mean over the
  site's training segments taken in batches of ``federation.batch_size``, in order, since
  L_e is a minimum over a batch (a model kind without prototypes has L_im alone, its other
  terms 0). A DP run trains a per-unit L_e (``fedskill.dp_client``);
  the curve shows the paper's, so that private and non-private runs read alike;
- the action metrics (``fedskill.metrics``) on the steps of its validation trajectories.

Scored after the round rather than averaged over its steps, every point is the loss of one
model on all the site's data, comparable from round to round and between plain and DP-SGD
training. The numbers are computed from the site's data and are not DP: one JSON line per
round goes to the site's own directory (``clients/<id>/training_curves.jsonl``), never to
the ledger or the server. A DP run's epsilon per round is in the ledger already (its
``dp_round`` entries); ``explain`` reads it from there.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from audit.schema import TRAINING_CURVES_FILE, client_file
from fedskill.config import Config, dp_loss_settings
from fedskill.data.segments import segment_batch
from fedskill.data.types import Trajectory
from fedskill.data.windows import scored_steps
from fedskill.local_update import SiteData
from fedskill.losses import LossTerms, fedskill_loss
from fedskill.metrics import action_metrics
from fedskill.model import ImitationModel
from fedskill.weights import set_shared_vector

LOSS_TERMS = ("imitation", "clustering", "evidence", "diversity", "total")  # LossTerms' fields


@dataclass(frozen=True)
class CurvePoint:
    round: int  # the round's number, from 1
    loss: dict[str, float]  # LOSS_TERMS -> mean over the site's training batches
    validation: dict[str, float] | None  # metrics on the validation steps; None: the site has none


def training_loss(model: ImitationModel, client: SiteData, config: Config) -> dict[str, float]:
    """Each loss term's mean over the client's training segments, in batches, in order."""
    segments = client.train_segments
    loss_config = dp_loss_settings(config) if config.dp.epsilon is not None else config.loss
    size = config.federation.batch_size
    sums = dict.fromkeys(LOSS_TERMS, 0.0)
    batches = range(0, segments.n_segments, size)
    model.eval()
    with torch.no_grad():
        for start in batches:
            batch = segment_batch(segments, np.arange(start, min(start + size, segments.n_segments)))
            terms: LossTerms = fedskill_loss(model(batch.windows), batch, model.prototypes, loss_config)
            for name in LOSS_TERMS:
                sums[name] += float(getattr(terms, name))
    return {name: total / len(batches) for name, total in sums.items()}


def validation_metrics(model: ImitationModel, trajectories: Sequence[Trajectory], m: int) -> dict[str, float] | None:
    if not trajectories:
        return None
    windows, actions = scored_steps(trajectories, m)
    return action_metrics(actions, model.action_probabilities(torch.from_numpy(windows)).numpy())


def curve_point(
    model: ImitationModel, shared: np.ndarray, client: SiteData, config: Config, round_number: int
) -> CurvePoint:
    """The client's point after round ``round_number``: W^g ``shared`` with its own prototypes."""
    set_shared_vector(model, shared)
    model.load_prototypes(client.prototypes)
    return CurvePoint(
        round=round_number,
        loss=training_loss(model, client, config),
        validation=validation_metrics(model, client.validation_trajectories, config.data.segment_length),
    )


def record_training_curves(
    model: ImitationModel,
    shared: np.ndarray,
    clients: Sequence[SiteData],
    config: Config,
    round_index: int,
    run_dir: Path,
) -> None:
    """Append every client's point after round ``round_index`` (from 0, as train.py counts)
    to its own file, ``clients/<id>/training_curves.jsonl``."""
    for client in clients:
        append_curve_point(
            model, shared, client, config, round_index, run_dir / client_file(client.id, TRAINING_CURVES_FILE)
        )


def append_curve_point(
    model: ImitationModel, shared: np.ndarray, client: SiteData, config: Config, round_index: int, path: Path
) -> None:
    """Append the client's point after round ``round_index`` (from 0) to its file ``path``."""
    point = curve_point(model, shared, client, config, round_index + 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        handle.write(json.dumps(asdict(point)) + "\n")


def read_training_curves(path: Path) -> list[CurvePoint]:
    """The points of a curves file by round. A round re-run after a resume appears twice;
    its last line wins. A torn last line (a crash mid-write) is skipped."""
    if not path.is_file():
        return []
    points: dict[int, CurvePoint] = {}
    for line in path.read_text().splitlines():
        try:
            raw = json.loads(line)
        except json.JSONDecodeError:
            continue
        points[raw["round"]] = CurvePoint(raw["round"], raw["loss"], raw["validation"])
    return [points[number] for number in sorted(points)]
