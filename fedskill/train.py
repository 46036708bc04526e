"""`fedskill-secure train`: data -> clients -> rounds (checkpointed) -> projection -> metrics.

A run directory holds everything a run produced; ``audit.schema`` names its files and
ledger records, ``docs/audit.md`` describes them. ``--resume RUN_DIR`` reloads the run's
configuration and newest checkpoint and carries on; all training randomness is derived
from (seed, round, client), so the result equals that of an uninterrupted run.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from audit.ledger import read_entries
from audit.schema import (
    ACCOUNTANT_FILE,
    CHECKPOINT_GLOB,
    CHECKPOINTS_DIR,
    CONFIG_FILE,
    METRICS_FILE,
    PROTOTYPES_PLOT_FILE,
    SECAGG_PARTICIPATION_FILE,
    LedgerKind,
    RoundRecord,
    RunEndRecord,
    RunStartRecord,
    checkpoint_name,
)
from fedskill.client import Client, LocalUpdate, local_update
from fedskill.config import Config, config_to_dict, dp_model_settings, load_config, save_config
from fedskill.data.gridworld import N_ACTIONS, Expert, generate_gridworld
from fedskill.data.references import WindowBayesPredictor, oracle_action_probs
from fedskill.data.segments import segment_trajectories
from fedskill.data.splits import partition, split_trajectories
from fedskill.data.types import Trajectory
from fedskill.data.windows import step_windows
from fedskill.dp_client import PrivateTrainer, public_units, run_delta
from fedskill.dp_selftest import SelftestError, decomposability_selftest
from fedskill.dropout import DropoutInjector
from fedskill.explain import plot_prototype_segments, prototype_counts
from fedskill.federation import LocalTrainer, NoUploads, RoundReport, ServerState, federated_round
from fedskill.metrics import action_metrics, mean_metrics
from fedskill.model import FedSkillModel
from fedskill.projection import Projection, project_prototypes
from fedskill.recording import RunRecorder, git_commit, software_version
from fedskill.weights import get_shared_vector, set_shared_vector
from privacy.aggregation import PlaintextAggregator, SumAggregator
from privacy.dp.record import adjacency
from privacy.secagg import ParticipationLog, SecureAggregator, ThresholdError


class RunDirError(ValueError):
    """A run directory that cannot be resumed; the CLI reports it and exits with code 2."""


@dataclass
class Federation:
    config: Config
    model: FedSkillModel  # a workspace module: weights are loaded into it per client
    clients: list[Client]
    server: ServerState


def build_federation(config: Config) -> Federation:
    trajectories = generate_gridworld(
        config.data.n_trajectories, seed=config.data.seed, exploration=config.data.exploration
    )
    train, _validation, test = split_trajectories(trajectories, seed=config.data.seed)
    n = config.federation.clients
    train_parts = partition(train, n, seed=config.seed)
    test_parts = partition(test, n, seed=config.seed)
    if min(len(part) for part in train_parts) == 0 or min(len(part) for part in test_parts) == 0:
        raise RunDirError(f"{len(train)} training trajectories cannot be shared by {n} clients")
    m = config.data.segment_length
    torch.manual_seed(config.seed)
    model = FedSkillModel(dp_model_settings(config), m, trajectories[0].states.shape[1], N_ACTIONS)
    # Round 0 starts every client, and the clustering, from the server's initial P^g.
    initial = model.prototypes.detach().double().numpy()
    # A DP run weights every site by its public size: the true count is not DP.
    public_weight = float(public_units(config)) if config.dp.epsilon is not None else None
    clients = [
        Client(
            id=i,
            train_trajectories=train_parts[i],
            test_trajectories=test_parts[i],
            train_segments=segment_trajectories(train_parts[i], m),
            prototypes=initial.copy(),
            fedavg_weight=public_weight or float(len(train_parts[i])),
        )
        for i in range(n)
    ]
    # The server's P^g: K centroids to align k prototypes per client, or k averaged ones.
    averaged = config.federation.prototype_aggregation == "average"
    centroids = initial.copy() if averaged else initial[: config.federation.clusters].copy()
    server = ServerState(rounds_done=0, shared=get_shared_vector(model), centroids=centroids)
    return Federation(config, model, clients, server)


# --- checkpoints -------------------------------------------------------------------------


def save_checkpoint(run_dir: Path, federation: Federation) -> None:
    state = {
        "rounds_done": torch.tensor(federation.server.rounds_done),
        "shared": torch.from_numpy(federation.server.shared),
        "centroids": torch.from_numpy(federation.server.centroids),
        "client_prototypes": torch.from_numpy(np.stack([c.prototypes for c in federation.clients])),
    }
    directory = run_dir / CHECKPOINTS_DIR
    directory.mkdir(exist_ok=True)
    final = directory / checkpoint_name(federation.server.rounds_done)
    partial = final.with_suffix(".tmp")
    torch.save(state, partial)
    os.replace(partial, final)  # a crash mid-write never leaves a truncated checkpoint


def load_latest_checkpoint(run_dir: Path, federation: Federation) -> None:
    checkpoints = sorted((run_dir / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB))
    if not checkpoints:
        return
    state = torch.load(checkpoints[-1], weights_only=True)
    federation.server.rounds_done = int(state["rounds_done"])
    federation.server.shared = state["shared"].numpy()
    federation.server.centroids = state["centroids"].numpy()
    for client, prototypes in zip(federation.clients, state["client_prototypes"].numpy()):
        client.prototypes = prototypes


# --- evaluation --------------------------------------------------------------------------


def _test_steps(trajectories: list[Trajectory], m: int, expert: Expert) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    windows = np.concatenate([step_windows(t.states, m) for t in trajectories])
    actions = np.concatenate([t.actions for t in trajectories])
    if any(t.style is None for t in trajectories):
        raise ValueError("the oracle reference needs every test trajectory's latent style")
    oracle = np.concatenate([oracle_action_probs(t.states, t.style or 0, expert) for t in trajectories])
    return windows, actions, oracle


def _model_metrics(
    model: FedSkillModel, shared: np.ndarray, prototypes: np.ndarray, windows: np.ndarray, actions: np.ndarray
) -> dict[str, float]:
    set_shared_vector(model, shared)
    with torch.no_grad():
        model.prototypes.copy_(torch.from_numpy(prototypes))
    probs = model.action_probabilities(torch.from_numpy(windows)).numpy()
    return action_metrics(actions, probs)


def evaluate(federation: Federation, projections: dict[int, Projection]) -> dict:
    """Table 3's Global and Local rows per client, their average, and the two references.

    Global: the federated model before projection (W^g with the client's aligned prototypes,
    or the averaged prototypes). Local: the same after the client's local projection.
    The references are scored on exactly the same test steps as the models. Each client
    also gets its prototype counts (``fedskill.explain.prototype_counts``): how many of its
    k prototypes are distinct, and how many are used after projection.
    """
    config, model, server = federation.config, federation.model, federation.server
    m = config.data.segment_length
    expert = Expert(config.data.exploration)
    bayes = WindowBayesPredictor(expert, m)
    clients: dict[str, dict[str, dict[str, float] | dict[str, int]]] = {}
    # The rows scored alike: the models' Global and Local, and the two references.
    scores: dict[str, list[dict[str, float]]] = {"global": [], "local": [], "oracle": [], "window_bayes": []}
    for client in federation.clients:
        windows, actions, oracle = _test_steps(client.test_trajectories, m, expert)
        global_metrics = _model_metrics(model, server.shared, client.prototypes, windows, actions)
        local_metrics = _model_metrics(model, server.shared, projections[client.id].prototypes, windows, actions)
        clients[str(client.id)] = {
            "global": global_metrics,
            "local": local_metrics,
            "prototypes": prototype_counts(client.prototypes, projections[client.id]).as_dict(),
        }
        scores["global"].append(global_metrics)
        scores["local"].append(local_metrics)
        scores["oracle"].append(action_metrics(actions, oracle))
        scores["window_bayes"].append(action_metrics(actions, bayes.predict(windows)))
    return {
        "average": {kind: mean_metrics(scores[kind]) for kind in ("global", "local")},
        "clients": clients,
        "oracle": mean_metrics(scores["oracle"]),
        "window_bayes": mean_metrics(scores["window_bayes"]),
    }


# --- the run -----------------------------------------------------------------------------


def prepare_run_dir(config: Config, out: Path) -> Path:
    if out.exists():
        raise RunDirError(f"{out} already exists; choose a new --out or --resume it")
    out.mkdir(parents=True)
    save_config(config, out / CONFIG_FILE)
    return out


def resume_run_dir(run_dir: Path) -> Config:
    if not (run_dir / CONFIG_FILE).is_file():
        raise RunDirError(f"{run_dir} is not a run directory (no {CONFIG_FILE})")
    return load_config(run_dir / CONFIG_FILE)


def build_aggregator(config: Config, recorder: RunRecorder, dropouts: DropoutInjector) -> SumAggregator:
    """Secure aggregation by default; the plaintext reference only when asked for.

    Each client's participation log lives in its own directory of the run, so a resumed
    run keeps it: a re-run round is never unmasked for a second survivor set."""
    if not config.secagg.enabled:
        return PlaintextAggregator(on_instance=recorder.plaintext_instance)
    roster = range(config.federation.clients)
    return SecureAggregator(
        roster=roster,
        params=config.secagg.params(),
        dropouts=dropouts,
        on_instance=recorder.secure_instance,
        participation={c: ParticipationLog(recorder.client_dir(c) / SECAGG_PARTICIPATION_FILE) for c in roster},
    )


# --- local training: plain or DP --------------------------------------------------------


@dataclass
class LocalTraining:
    trainers: dict[int, LocalTrainer]  # what the round calls, per client
    private: dict[int, PrivateTrainer]  # the DP trainers (empty for a non-private run)
    steps_per_round: int  # local steps of all clients in one round, for the progress bar


def privacy_declaration(config: Config) -> dict:
    """run_start's privacy block: what a DP run claims and what it takes as public, or
    explicit nulls for a non-private one. Every value comes from the configuration."""
    dp = config.dp
    if dp.epsilon is None:
        return {
            "unit": None,
            "adjacency": None,
            "target_epsilon": None,
            "delta": None,
            "accountant": None,
            "public_units": None,
        }
    return {
        "unit": dp.privacy_unit,
        "adjacency": adjacency(dp.privacy_unit),
        "target_epsilon": dp.epsilon,
        "delta": run_delta(config),
        "accountant": f"opacus.{dp.accountant}",
        "public_units": public_units(config),  # each site's declared size: FedAvg weight, Poisson rate, step plan
    }


def build_local_training(federation: Federation, config: Config, recorder: RunRecorder) -> LocalTraining:
    fed = config.federation
    if config.dp.epsilon is None:
        return LocalTraining(
            trainers={c.id: partial(_plain_update, c, config) for c in federation.clients},
            private={},
            steps_per_round=sum(
                fed.local_epochs * -(-c.train_segments.n_segments // fed.batch_size) for c in federation.clients
            ),
        )
    private = {c.id: PrivateTrainer(c, config) for c in federation.clients}
    spent = _ledger_steps(recorder)
    for client_id, trainer in private.items():
        _restore_accountant(client_id, trainer, recorder.client_dir(client_id) / ACCOUNTANT_FILE, spent)
    return LocalTraining(
        trainers={
            c: partial(_private_update, trainer, recorder.client_dir(c) / ACCOUNTANT_FILE)
            for c, trainer in private.items()
        },
        private=private,
        steps_per_round=sum(t.engine.plan.steps_per_round for t in private.values()),
    )


def _ledger_steps(recorder: RunRecorder) -> dict[int, int]:
    """Each client's DP-SGD steps so far, as the ledger records them."""
    return {
        e["client"]: e["total_steps"] for e in read_entries(recorder.ledger.path) if e["kind"] == LedgerKind.DP_ROUND
    }


def _restore_accountant(client_id: int, trainer: PrivateTrainer, state_file: Path, spent: dict[int, int]) -> None:
    """On resume the accountant continues; it never restarts, and never from less than
    the ledger says was spent (a missing or older state file would hide earlier steps)."""
    recorded = spent.get(client_id, 0)
    if not state_file.exists():
        if recorded:
            raise RunDirError(
                f"client {client_id} has spent {recorded} DP-SGD steps (ledger) but its accountant state "
                f"{state_file} is missing; refusing to resume, its epsilon would restart from zero"
            )
        return
    try:
        trainer.load_state_dict(json.loads(state_file.read_text()))
    except (ValueError, KeyError, TypeError) as err:
        raise RunDirError(f"client {client_id}'s accountant state {state_file} cannot be read: {err}") from None
    if trainer.engine.accountant.total_steps < recorded:
        raise RunDirError(
            f"client {client_id}'s accountant state {state_file} holds {trainer.engine.accountant.total_steps} "
            f"DP-SGD steps, fewer than the {recorded} in the ledger; refusing to resume"
        )


def _plain_update(client: Client, config: Config, model, shared, round_index, on_step) -> LocalUpdate:
    return local_update(client, model, shared, config, round_index, on_step)


def _private_update(trainer: PrivateTrainer, state_file: Path, model, shared, round_index, on_step):
    update = trainer.local_update(model, shared, round_index, on_step)
    # Saved as soon as the steps are taken: a crash after this point still counts them.
    _write_atomically(state_file, json.dumps(trainer.state_dict()))
    return update


def _write_atomically(path: Path, text: str) -> None:
    partial_file = path.with_suffix(".tmp")
    partial_file.write_text(text)
    os.replace(partial_file, path)


def _account_interrupted_attempt(private: dict[int, PrivateTrainer], recorder: RunRecorder, round_index: int) -> None:
    """After a crash mid-round, steps taken in the lost attempt are in the accountant but in
    no ledger entry; record them, so the ledger still adds up to what was spent."""
    recorded = _ledger_steps(recorder)
    for client_id, trainer in private.items():
        missing = trainer.engine.accountant.total_steps - recorded.get(client_id, 0)
        if missing > 0:
            record = trainer.engine.record(client_id, round_index, missing, False, "interrupted attempt before resume")
            recorder.ledger.append_record(record)


# --- the run -----------------------------------------------------------------------------


def train(
    config: Config,
    run_dir: Path,
    progress: bool = True,
    on_round: Callable[[RoundReport], None] = lambda report: None,
) -> dict:
    federation = build_federation(config)
    load_latest_checkpoint(run_dir, federation)
    recorder = RunRecorder(run_dir)
    fed = config.federation
    local = build_local_training(federation, config, recorder)
    if federation.server.rounds_done == 0 and not any(read_entries(recorder.ledger.path)):
        recorder.ledger.append_record(
            RunStartRecord(
                config=config_to_dict(config),
                secagg=config.secagg.enabled,
                privacy=privacy_declaration(config),
                software_version=software_version(),
                git_commit=git_commit(),
            )
        )
        if local.private:
            try:
                selftest = decomposability_selftest(federation.model, federation.clients[0].train_segments, config)
            except SelftestError as err:
                raise RunDirError(str(err)) from None
            recorder.ledger.append_record(selftest.ledger_record())
            if not selftest.passed:
                raise RunDirError(f"DP self-test failed, refusing to train: {selftest.summary()}")
    _account_interrupted_attempt(local.private, recorder, federation.server.rounds_done)
    dropouts = DropoutInjector(fed.dropout_rate, config.seed)
    aggregator = build_aggregator(config, recorder, dropouts)
    for round_index in range(federation.server.rounds_done, fed.rounds):
        recorder.round = round_index
        dropouts.start_round(round_index, [c.id for c in federation.clients])
        report = _run_round(round_index, federation, local, config, aggregator, recorder, progress)
        for client_id, trainer in local.private.items():
            recorder.ledger.append(LedgerKind.DP_ROUND, **trainer.ledger_fields(round_index))
        save_checkpoint(run_dir, federation)
        if report is not None:
            on_round(report)
    projections = _project(federation, recorder)
    metrics = evaluate(federation, projections)
    if local.private:
        metrics["privacy"] = {str(c): {"epsilon": t.epsilon, "delta": t.delta} for c, t in local.private.items()}
    (run_dir / METRICS_FILE).write_text(json.dumps(metrics, indent=2))
    recorder.ledger.append_record(RunEndRecord(rounds_done=federation.server.rounds_done))
    return metrics


def _run_round(round_index, federation, local, config, aggregator, recorder, progress) -> RoundReport | None:
    """One round with a progress bar; a round that aborts is logged and leaves no trace."""
    fed = config.federation
    with tqdm(
        total=local.steps_per_round,
        desc=f"round {round_index + 1}/{fed.rounds}",
        disable=not progress,
        dynamic_ncols=True,
    ) as bar:
        running: list[float] = []

        def on_step(loss: float) -> None:
            running.append(loss)
            bar.update()
            bar.set_postfix(loss=f"{np.mean(running[-20:]):.3f}")

        try:
            report = federated_round(
                round_index,
                federation.server,
                federation.clients,
                local.trainers,
                federation.model,
                config,
                aggregator,
                on_step,
            )
        except (ThresholdError, NoUploads) as abort:
            # Nothing was committed: the next round starts from the last good state.
            federation.server.rounds_done = round_index + 1
            recorder.ledger.append_record(
                RoundRecord(round=round_index + 1, included=[], skipped=True, reason=str(abort))
            )
            if progress:
                tqdm.write(f"round {round_index + 1}: skipped ({abort})")
            return None
    recorder.ledger.append_record(
        RoundRecord(round=round_index + 1, included=list(report.included), skipped=False, reason=None)
    )
    return report


def project_clients(federation: Federation) -> dict[int, Projection]:
    """Algorithm 2 for every client: its prototypes onto its own training segments, under
    the global model."""
    set_shared_vector(federation.model, federation.server.shared)
    projections = {}
    for client in federation.clients:
        with torch.no_grad():
            federation.model.prototypes.copy_(torch.from_numpy(client.prototypes))
        projections[client.id] = project_prototypes(federation.model, client.train_segments)
    return projections


def _project(federation: Federation, recorder: RunRecorder) -> dict[int, Projection]:
    """Algorithm 2, once per client, after the last round; its output stays on the client."""
    projections = project_clients(federation)
    for client in federation.clients:
        projection = projections[client.id]
        last_steps = client.train_segments.step_mask.sum(1) - 1
        windows = client.train_segments.windows[projection.segment_index, last_steps[projection.segment_index]]
        recorder.projection(client.id, projection, windows, after_round=federation.config.federation.rounds)
        plot_prototype_segments(
            windows,
            projection,
            recorder.client_dir(client.id) / PROTOTYPES_PLOT_FILE,
            f"client {client.id}: projected prototypes (share of its training segments)",
        )
    return projections
