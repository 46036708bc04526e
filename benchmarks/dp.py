"""Benchmark DP-SGD on the default grid-world configuration; prints one JSON object.

    python benchmarks/dp.py                   # everything, in one process
    python benchmarks/dp.py --no-ablation     # without the L_e ablation (three runs fewer)
    python benchmarks/dp.py --step-time-only  # the step_time section alone
    python benchmarks/dp.py --out benchmarks/results/dp-DATE-run1.json  # also keep the JSON

Sections of the output:
- ``step_time``: milliseconds per local step of client 0 (the interval between consecutive
  steps, so per-round work is excluded and reported apart), non-private
  (``fedskill.local_update.local_update``, a batch of ``federation.batch_size`` segments) and DP
  (``PrivateTrainer``), as medians over interleaved one-epoch repeats, and their ratio;
  ``dp_like_for_like_ratio_paired`` is the ratio within each repeat, whose kinds run
  seconds apart, so that the machine's speed drifting between repeats cancels (median,
  min and max over the repeats).
  Both on the DP run's model (``dp.hidden``); the non-private step is also timed on the
  non-private run's own, wider model.
  DP is timed twice: with the configured expected batch, and with a batch of as many
  trajectories as hold ``federation.batch_size`` segments on average (like for like).
  A DP step includes everything: Poisson sampling, batching, per-unit gradients,
  clipping, CSPRNG noise, the data-independent terms and Adam.
- ``runs``: ``fedskill.train.train`` as ``fedskill-secure train`` runs it, non-private and
  with ``--epsilon`` at each ``--epsilons`` value: final metrics (``metrics.json``'s
  ``average``), each client's epsilon and delta, the mean squared distance a prototype
  moves in the final projection, and the local Jaccard relative to the non-private run.
- ``evidence_ablation``: non-private runs that differ only in L_e, on the objective and
  batches of the DP mode (trajectories, per-unit means, plaintext aggregation): the
  paper's batch-minimum L_e, the per-unit replacement used under DP (at the paper's
  weight and at ``dp.evidence_weight``), and l2 = 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import tempfile
import time
from functools import partial
from pathlib import Path
from typing import Callable
from unittest import mock

import numpy as np
import torch

from fedskill.config import Config, dp_loss_settings, override
from fedskill.data.segments import trajectory_batch
from fedskill.dp_client import PrivateTrainer, data_independent_loss, unit_losses
from fedskill.evaluation import evaluate_client, reference_scores, summarize_metrics
from fedskill.federation_builder import Federation, build_federation
from fedskill.local_update import SiteData, local_update, round_generators
from fedskill.losses import evidence_loss, last_step
from fedskill.model import ContextualPolicy, FedSkillModel, ImitationModel
from fedskill.projection import Projection
from fedskill.rounds.algorithm import run_round
from fedskill.rounds.checkpoints import load_latest_checkpoint
from fedskill.rounds.messages import RoundBroadcast
from fedskill.rounds.server import FederationServer
from fedskill.rounds.site import FederationSite
from fedskill.run_dir import prepare_run_dir
from fedskill.train import SimulatedSites, simulated_sites, train
from fedskill.updates import LocalUpdate
from fedskill.weights import get_shared_vector, set_shared_vector
from privacy.aggregation import PlaintextAggregator

# --- step time ---------------------------------------------------------------------------


def step_time(config: Config, repeats: int) -> dict:
    """Interleaved one-epoch local updates of client 0: non-private, DP, DP like for like.

    A step's time is the interval between consecutive ``on_step`` calls, so it holds one
    whole step and nothing of the round around it. The per-round work of a DP client (the
    budget guard's PRV evaluation) is reported apart, as ``dp_guard_ms`` per round.
    """
    one_epoch = override(config, {"federation.local_epochs": 1})
    federation = build_federation(one_epoch)
    client = federation.clients[0]
    segments_per_trajectory = client.train_segments.n_segments / client.train_segments.n_trajectories
    like_for_like = round(config.federation.batch_size / segments_per_trajectory)
    trainers = {
        "dp": PrivateTrainer(client, one_epoch),
        "dp_like_for_like": PrivateTrainer(client, override(one_epoch, {"dp.expected_batch_units": like_for_like})),
    }
    # The non-private run's own model (dp.hidden does not apply to it).
    non_private = build_federation(dataclasses.replace(one_epoch, dp=dataclasses.replace(one_epoch.dp, epsilon=None)))
    runs: dict[str, Callable[[int, Callable[[float], None]], object]] = {
        "non_private": lambda r, on_step: local_update(
            client, federation.model, federation.server.shared, one_epoch, r, on_step
        ),
        "non_private_own_model": lambda r, on_step: local_update(
            client, non_private.model, non_private.server.shared, one_epoch, r, on_step
        ),
        **{
            kind: partial(trainer.local_update, federation.model, federation.server.shared)
            for kind, trainer in trainers.items()
        },
    }
    intervals: dict[str, list[float]] = {kind: [] for kind in runs}
    repeat_medians: dict[str, list[float]] = {kind: [] for kind in runs}
    guard_ms: list[float] = []
    kinds = list(runs)
    for repeat in range(repeats + 1):  # the first pass warms up (allocator, caches)
        for kind in kinds[repeat % len(kinds) :] + kinds[: repeat % len(kinds)]:  # rotated: no kind always first
            stamps: list[float] = []
            runs[kind](repeat, lambda loss: stamps.append(time.perf_counter()))
            if repeat:
                intervals[kind].extend(1000 * np.diff(stamps))
                repeat_medians[kind].append(statistics.median(1000 * np.diff(stamps)))
        start = time.perf_counter()
        trainers["dp"].engine.check_round()  # a new history each round: a fresh PRV evaluation
        guard_ms.append(1000 * (time.perf_counter() - start))
    median = {kind: statistics.median(values) for kind, values in intervals.items()}
    # The same ratio within each repeat (its kinds run seconds apart), so that the
    # machine's speed drifting between repeats cancels; the median over repeats and range.
    paired = [dp / plain for dp, plain in zip(repeat_medians["dp_like_for_like"], repeat_medians["non_private"])]
    policy, own_policy = federation.model.policy, non_private.model.policy
    assert isinstance(policy, ContextualPolicy) and isinstance(own_policy, ContextualPolicy)  # the FedSkill model
    return {
        "policy_hidden": policy.layers[0].out_features,
        "policy_activation": type(policy.layers[1]).__name__,
        "non_private_ms": round(median["non_private"], 2),
        "non_private_segments_per_step": config.federation.batch_size,
        "non_private_own_model_ms": round(median["non_private_own_model"], 2),
        "non_private_own_model_policy_hidden": own_policy.layers[0].out_features,
        "dp_ratio_to_non_private_own_model": round(median["dp"] / median["non_private_own_model"], 3),
        "dp_ms": round(median["dp"], 2),
        "dp_ratio": round(median["dp"] / median["non_private"], 3),
        "dp_expected_units_per_step": config.dp.expected_batch_units,
        "dp_expected_segments_per_step": round(config.dp.expected_batch_units * segments_per_trajectory, 1),
        "dp_like_for_like_ms": round(median["dp_like_for_like"], 2),
        "dp_like_for_like_ratio": round(median["dp_like_for_like"] / median["non_private"], 3),
        "dp_like_for_like_units_per_step": like_for_like,
        "dp_like_for_like_ratio_paired": {
            "median": round(statistics.median(paired), 3),
            "min": round(min(paired), 3),
            "max": round(max(paired), 3),
        },
        "dp_guard_ms": round(statistics.median(guard_ms[1:]), 1),
        "repeats": repeats,
    }


# --- full runs ---------------------------------------------------------------------------


def _average(metrics: dict) -> dict:
    return {kind: {name: round(v, 4) for name, v in row.items()} for kind, row in metrics["average"].items()}


def _projection_distance(projections: dict[int, Projection]) -> float:
    """Mean squared distance a prototype moves in the final projection (what L_e keeps small)."""
    return round(float(np.mean([p.distance.mean() for p in projections.values()])), 5)


def _parties(federation: Federation) -> tuple[FederationServer, list[FederationSite]]:
    """The round core's server and sites of ``federation`` (its state, not a copy), in a
    fresh run directory of their own."""
    run_dir = Path(tempfile.mkdtemp(prefix="dp-bench-parties-"))
    server = FederationServer(federation.config, federation.server, run_dir)
    return server, simulated_sites(federation, run_dir, server)


def _project(server: FederationServer, sites: list[FederationSite]) -> dict[int, Projection]:
    """Algorithm 2 at every site, under the server's W^g (none for a model kind without prototypes)."""
    projections = {site.id: site.project(server.state.shared) for site in sites}
    return {site: projection for site, projection in projections.items() if projection is not None}


def run_train(config: Config) -> dict:
    """``fedskill-secure train`` with ``config``, in a fresh run directory."""
    run_dir = Path(tempfile.mkdtemp(prefix="dp-bench-")) / "run"
    start = time.perf_counter()
    metrics = train(config, prepare_run_dir(config, run_dir), progress=False)
    seconds = time.perf_counter() - start
    # The final projection again, from the last checkpoint (train keeps it client-side).
    federation = build_federation(config)
    load_latest_checkpoint(run_dir, federation)
    result = {
        "metrics": _average(metrics),
        "projection_sq_distance": _projection_distance(_project(*_parties(federation))),
        "seconds": round(seconds, 1),
    }
    if "privacy" in metrics:
        result["clients"] = {
            c: {"epsilon": round(p["epsilon"], 4), "delta": p["delta"]} for c, p in metrics["privacy"].items()
        }
    return result


# --- the L_e ablation (non-private) --------------------------------------------------------


EVIDENCE: dict[str, Callable[[Config], tuple[float, float]]] = {
    # name: config -> (weight of the per-unit L_e, weight of the paper's batch-minimum L_e)
    "coupled (paper), l2 = loss.l2": lambda c: (0.0, c.loss.l2),
    "per-unit, l2 = loss.l2": lambda c: (c.loss.l2, 0.0),
    "per-unit, l2 = dp.evidence_weight (DP mode)": lambda c: (dp_loss_settings(c).l2, 0.0),
    "none (l2 = 0)": lambda c: (0.0, 0.0),
}


SiteUpdate = Callable[[RoundBroadcast, Callable[[float], None]], LocalUpdate | None]
"""A site's local training, ``FederationSite.local_update``: (W^g broadcast, on_step) -> its update."""


def ablation_trainer(
    client: SiteData, model: ImitationModel, config: Config, evidence: str, batch_units: int
) -> SiteUpdate:
    """Non-private LocalUpdate on the DP mode's objective and unit batches, L_e varied."""
    per_unit_weight, coupled_weight = EVIDENCE[evidence](config)
    unit_config = dataclasses.replace(config.loss, l2=per_unit_weight)
    k = config.model.prototypes

    def update(broadcast: RoundBroadcast, on_step: Callable[[float], None]) -> LocalUpdate:
        assert isinstance(model, FedSkillModel) and client.prototypes is not None  # the L_e ablation's model
        rng = round_generators(config.seed, broadcast.round_index, client.id)
        set_shared_vector(model, broadcast.shared)
        with torch.no_grad():
            model.prototypes.copy_(torch.from_numpy(client.prototypes))
        optimizer = torch.optim.Adam(model.parameters(), lr=config.federation.lr)
        for _ in range(config.federation.local_epochs):
            order = rng.permutation(client.train_segments.n_trajectories)
            for start in range(0, len(order), batch_units):
                batch = trajectory_batch(client.train_segments, order[start : start + batch_units])
                output = model(batch.windows)
                loss = unit_losses(output, batch, unit_config).sum() / batch_units
                if coupled_weight:
                    distance = last_step(output.distance, batch)
                    loss = loss + coupled_weight * evidence_loss(distance, batch.segment_mask) / k
                loss = loss + data_independent_loss(model, config.loss, 0.0, [])
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                on_step(loss.item())
        return LocalUpdate(get_shared_vector(model), model.prototypes.detach().numpy().copy())

    return update


def run_ablation(config: Config, evidence: str, batch_units: int) -> dict:
    """The federation's rounds, driven here (train() has no hook for another LocalUpdate):
    the round core's, each site's local training replaced by the ablation's."""
    start = time.perf_counter()
    federation = build_federation(config)
    server, sites = _parties(federation)
    for site in sites:
        site.local_update = ablation_trainer(  # type: ignore[method-assign, assignment]
            site.client, site.model, config, evidence, batch_units
        )
    channel = SimulatedSites(sites, PlaintextAggregator())
    # Without the sites' training-curve points (an evaluation after each round, which the
    # rounds this drives had none of).
    with mock.patch("fedskill.rounds.site.append_curve_point", lambda *args, **kwargs: None):
        for round_index in range(config.federation.rounds):
            run_round(server, channel, round_index)
    projections = _project(server, sites)
    meta, shared = federation.source.metadata, server.state.shared
    rows = {
        str(site.id): evaluate_client(site.model, shared, site.client, projections.get(site.id), config, meta)
        for site in sites
    }
    references = [
        reference_scores(federation.source.references, c.test_trajectories, config, meta) for c in federation.clients
    ]
    return {
        "metrics": _average(summarize_metrics(rows, references)),
        "projection_sq_distance": _projection_distance(projections),
        "seconds": round(time.perf_counter() - start, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--epsilons", type=float, nargs="+", default=[8.0, 1.0])
    parser.add_argument("--repeats", type=int, default=15, help="timed epochs per kind of step")
    parser.add_argument("--no-ablation", action="store_true", help="skip the three L_e ablation runs")
    parser.add_argument("--step-time-only", action="store_true", help="only the step_time section (about a minute)")
    parser.add_argument("--out", type=Path, help="also write the JSON here (e.g. benchmarks/results/dp-DATE-run1.json)")
    args = parser.parse_args()
    torch.set_num_threads(1)

    base = Config()
    dp_base = override(base, {"dp.epsilon": args.epsilons[0]})
    result: dict = {
        "config": {"federation": dataclasses.asdict(base.federation), "dp": dataclasses.asdict(dp_base.dp)},
        "step_time": step_time(dp_base, args.repeats),
    }
    if args.step_time_only:
        _emit(result["step_time"], args.out)
        return
    runs = {"non_private": run_train(base)}
    for epsilon in args.epsilons:
        runs[f"epsilon_{epsilon:g}"] = run_train(override(base, {"dp.epsilon": epsilon}))
    reference = runs["non_private"]["metrics"]["local"]["jaccard"]
    for row in runs.values():
        row["local_jaccard_vs_non_private"] = round(row["metrics"]["local"]["jaccard"] / reference, 4)
    result["runs"] = runs

    if not args.no_ablation:
        batch_units = math.ceil(dp_base.dp.expected_batch_units)
        result["evidence_ablation"] = {
            "batch_units": batch_units,
            "variants": {evidence: run_ablation(base, evidence, batch_units) for evidence in EVIDENCE},
        }
    _emit(result, args.out)


def _emit(result: dict, out: Path | None) -> None:
    text = json.dumps(result, indent=2)
    print(text)
    if out is not None:
        out.write_text(text + "\n")


if __name__ == "__main__":
    main()
