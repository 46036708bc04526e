"""`fedskill-secure train`: data -> clients -> rounds (checkpointed) -> projection -> metrics.

A run directory holds everything a run produced; ``audit.schema`` names its files and
ledger records, ``docs/audit.md`` describes them. ``--resume RUN_DIR`` reloads the run's
configuration and newest intact checkpoint (damaged newer ones are set aside) and carries
on; all training randomness is derived from (seed, round, client), so the result equals
that of an uninterrupted run.
"""

from __future__ import annotations

import json
import os
import pickle
import sys
import zipfile
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import torch
from tqdm import tqdm

from audit.ledger import read_entries
from audit.schema import (
    ACCOUNTANT_FILE,
    CHECKPOINT_GLOB,
    CHECKPOINTS_DIR,
    CONFIG_FILE,
    DAMAGED_SUFFIX,
    DATA_FILE,
    LEDGER_FILE,
    METRICS_FILE,
    PROTOTYPES_PLOT_FILE,
    SECAGG_PARTICIPATION_FILE,
    LedgerKind,
    RoundRecord,
    RunEndRecord,
    RunStartRecord,
    checkpoint_name,
    site_checkpoint_file,
)
from fedskill.client import Client, LocalUpdate, local_update
from fedskill.config import Config, ConfigError, config_to_dict, dp_model_settings, load_config, save_config
from fedskill.data.segments import segment_trajectories
from fedskill.data.source import SOURCES
from fedskill.data.splits import (
    MAX_DIRICHLET_DRAWS,
    NoPartitionFound,
    action_share,
    dirichlet_partition,
    partition,
    split_trajectories,
)
from fedskill.data.types import Dynamics, ReferencePredictor, SourceData, SourceMetadata, Trajectory
from fedskill.data.windows import scored_steps
from fedskill.dp_client import PrivateTrainer, public_units, run_delta
from fedskill.dp_selftest import SelftestError, decomposability_selftest
from fedskill.dropout import DropoutInjector
from fedskill.explain import plot_prototype_segments, prototype_counts
from fedskill.federation import NoUploads, RoundReport, federated_round
from fedskill.metrics import action_metrics, mean_metrics
from fedskill.model import FedSkillModel, ImitationModel, build_model
from fedskill.parties import ServerParty, SiteParty
from fedskill.projection import Projection, project_prototypes
from fedskill.recording import RunRecorder, git_commit, software_version, write_projection
from fedskill.training_curves import record_training_curves
from fedskill.weights import get_shared_vector, set_shared_vector
from privacy.aggregation import PlaintextAggregator, SumAggregator
from privacy.dp.record import adjacency
from privacy.secagg import ParticipationLog, ParticipationLogError, SecureAggregator, ThresholdError


class RunDirError(ValueError):
    """A run directory that cannot be resumed; the CLI reports it and exits with code 2."""


class ResumableRunDir(RunDirError):
    """``--out`` names an unfinished run; the CLI completes the message with the command that resumes it."""

    def __init__(self, run_dir: Path) -> None:
        super().__init__(f"{run_dir} already exists and is an unfinished run directory")
        self.run_dir = run_dir


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`train`. ``rounds_done`` rounds are checkpointed and ``--resume``
    carries on after them; None if the run's checkpoints had not been read yet."""

    def __init__(self, rounds_done: int | None, rounds: int) -> None:
        super().__init__(rounds_done, rounds)
        self.rounds_done, self.rounds = rounds_done, rounds


@dataclass
class Federation:
    config: Config
    model: ImitationModel  # a workspace module of the kind model.kind: weights are loaded into it per client
    clients: list[Client]
    server: ServerParty
    source: SourceData  # the data drawn: its names, evaluation subset, exact references, notes


def load_source(config: Config) -> SourceData:
    """The configured data source's draw for ``data.seed``."""
    data = config.data
    return SOURCES[data.source](**data.source_settings()).load(data.seed)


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
) -> Client:
    """Client ``i`` of the run, on its training, validation and test trajectories ``part``;
    ``dynamics``: the source's, for the model kinds that roll out a policy (gail, acil)."""
    train, validation, test = part
    # A DP run weights every site by its public size: the true count is not DP.
    public_weight = float(public_units(config)) if config.dp.epsilon is not None else None
    return Client(
        id=i,
        train_trajectories=train,
        test_trajectories=test,
        train_segments=segment_trajectories(train, config.data.segment_length),
        prototypes=None if initial is None else initial.copy(),
        fedavg_weight=public_weight or float(len(train)),
        validation_trajectories=metadata.evaluated(validation),  # scored like the test part
        dynamics=dynamics,
    )


def initial_server(model: ImitationModel, config: Config) -> ServerParty:
    """The server before round 1: the initial model's W^g and P^g."""
    initial = initial_prototypes(model)
    return ServerParty(rounds_done=0, shared=get_shared_vector(model), centroids=_initial_centroids(initial, config))


def _initial_centroids(initial: np.ndarray | None, config: Config) -> np.ndarray | None:
    """The server's P^g: K centroids to align k prototypes per client, or k averaged ones."""
    if initial is None:
        return None
    averaged = config.federation.prototype_aggregation == "average"
    return initial.copy() if averaged else initial[: config.federation.clusters].copy()


def write_data_names(run_dir: Path, metadata: SourceMetadata) -> None:
    """``data.json``: what the run's action ids and feature columns stand for, so that every
    output can name them (a files source's text labels are sorted into ids)."""
    names = {
        "features": list(metadata.feature_names),
        "actions": dict(enumerate(metadata.action_names)),
        "ordinal_actions": metadata.ordinal_actions,
        "evaluated_on": metadata.evaluation_subset,
    }
    (run_dir / DATA_FILE).write_text(json.dumps(names, indent=2))


# --- checkpoints -------------------------------------------------------------------------


# The server's checkpoint holds the server's state only; each site's, in its own directory,
# its prototypes (a model kind without prototypes gives a site nothing to checkpoint). A
# DP site's accountant has its own file, written as soon as its steps are taken.
SITE_PROTOTYPES = "prototypes"
# Run directories from before the split held every site's prototypes in the server's file.
LEGACY_CLIENT_PROTOTYPES = "client_prototypes"


def _server_state(server: ServerParty) -> dict[str, np.ndarray]:
    """The server's part of a checkpoint: W^g, and its centroids for a model with prototypes."""
    return {"shared": server.shared, **({} if server.centroids is None else {"centroids": server.centroids})}


def _save_tensors(final: Path, state: dict[str, torch.Tensor]) -> None:
    final.parent.mkdir(parents=True, exist_ok=True)
    partial = final.with_suffix(".tmp")
    torch.save(state, partial)
    os.replace(partial, final)  # a crash mid-write never leaves a truncated checkpoint


def save_site_checkpoint(path: Path, rounds_done: int, prototypes: np.ndarray) -> None:
    """A site's own checkpoint: its prototypes after ``rounds_done`` rounds."""
    _save_tensors(path, {"rounds_done": torch.tensor(rounds_done), SITE_PROTOTYPES: torch.from_numpy(prototypes)})


def save_server_checkpoint(run_dir: Path, server: ServerParty) -> None:
    """The server's checkpoint, ``checkpoints/round_NNNN.pt``: its rounds, W^g and P^g."""
    rounds = server.rounds_done
    tensors = {name: torch.from_numpy(array) for name, array in _server_state(server).items()}
    _save_tensors(run_dir / CHECKPOINTS_DIR / checkpoint_name(rounds), {"rounds_done": torch.tensor(rounds), **tensors})


def save_checkpoint(run_dir: Path, federation: Federation) -> None:
    """Every site's checkpoint, then the server's: a round's server checkpoint is written
    only once all of its sites' are."""
    rounds = federation.server.rounds_done
    for client in federation.clients:
        if client.prototypes is not None:
            save_site_checkpoint(run_dir / site_checkpoint_file(client.id, rounds), rounds, client.prototypes)
    save_server_checkpoint(run_dir, federation.server)


# What torch.load raises on a truncated, overwritten or foreign file (weights_only=True).
_CHECKPOINT_READ_ERRORS = (
    OSError,
    EOFError,
    RuntimeError,
    KeyError,
    ValueError,
    pickle.UnpicklingError,
    zipfile.BadZipFile,
)


class DamagedCheckpoint(Exception):
    """A checkpoint that cannot be read, or whose tensors do not fit the run's federation."""


Layout = dict[str, tuple[tuple[int, ...], torch.dtype]]  # tensor name -> (shape, dtype)


def _server_layout(server: ServerParty) -> Layout:
    """Every tensor ``save_server_checkpoint`` writes into the server's checkpoint."""
    arrays = _server_state(server)
    return {"rounds_done": ((), torch.int64), **{name: (a.shape, torch.float64) for name, a in arrays.items()}}


def _site_layout(prototype_shape: tuple[int, ...]) -> Layout:
    return {"rounds_done": ((), torch.int64), SITE_PROTOTYPES: (prototype_shape, torch.float64)}


def _prototype_shape(federation: Federation) -> tuple[int, ...] | None:
    """(k, h), every site's; None for a model kind without prototypes."""
    prototypes = federation.clients[0].prototypes
    return None if prototypes is None else prototypes.shape


def read_checkpoint(path: Path, layout: Layout) -> dict[str, torch.Tensor]:
    """The checkpoint's tensors, or :class:`DamagedCheckpoint` saying what is wrong with it."""
    try:
        state = torch.load(path, weights_only=True)
    except _CHECKPOINT_READ_ERRORS as err:
        # torch's messages run to paragraphs; their first sentence says what failed.
        detail = str(err).strip().split("\n")[0].split(". ")[0]
        raise DamagedCheckpoint(f"unreadable: {type(err).__name__}" + (f": {detail}" if detail else "")) from None
    if not isinstance(state, dict):
        raise DamagedCheckpoint(f"holds a {type(state).__name__}, not the named tensors of a checkpoint")
    for name, (shape, dtype) in layout.items():
        tensor = state.get(name)
        if not isinstance(tensor, torch.Tensor):
            raise DamagedCheckpoint(f"has no {name} tensor")
        if (tuple(tensor.shape), tensor.dtype) != (shape, dtype):
            raise DamagedCheckpoint(
                f"its {name} is {tensor.dtype} of shape {tuple(tensor.shape)}; this run needs {dtype} of shape {shape}"
            )
    if path.name != checkpoint_name(int(state["rounds_done"])):
        raise DamagedCheckpoint(f"holds the state after {int(state['rounds_done'])} rounds, not what its name says")
    return state


def restore_server(run_dir: Path, server: ServerParty) -> None:
    """Load the server's newest checkpoint in ``run_dir`` into ``server`` (none: it stays at
    round 0); :class:`DamagedCheckpoint` if it cannot be used. The server's own state only:
    a deployment's sites restore theirs from their own checkpoints."""
    newest = sorted((run_dir / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB))
    if not newest:
        return
    state = read_checkpoint(newest[-1], _server_layout(server))
    server.rounds_done, server.shared = int(state["rounds_done"]), state["shared"].numpy()
    if server.centroids is not None:
        server.centroids = state["centroids"].numpy()


def read_site_checkpoint(path: Path, prototype_shape: tuple[int, ...]) -> np.ndarray:
    """A site's prototypes from its checkpoint ``path`` (:class:`DamagedCheckpoint` if it cannot be used)."""
    return read_checkpoint(path, _site_layout(prototype_shape))[SITE_PROTOTYPES].numpy()


def _sites_prototypes(
    run_dir: Path,
    federation: Federation,
    shape: tuple[int, ...],
    server_path: Path,
    server_state: dict[str, torch.Tensor],
) -> list[np.ndarray] | tuple[Path, str]:
    """Every site's prototypes from its checkpoint of the server checkpoint's round, or the
    first problem: (the file to set aside, what is wrong). A missing site checkpoint makes
    the server's incomplete, so the server's is the one set aside. A run directory from
    before the per-site checkpoints has them all in the server's file."""
    if LEGACY_CLIENT_PROTOTYPES in server_state:
        legacy = server_state[LEGACY_CLIENT_PROTOTYPES]
        expected = (len(federation.clients), *shape)
        if (tuple(legacy.shape), legacy.dtype) != (expected, torch.float64):
            return server_path, f"its {LEGACY_CLIENT_PROTOTYPES} is {legacy.dtype} of shape {tuple(legacy.shape)}"
        return list(legacy.numpy())
    prototypes = []
    for client in federation.clients:
        relative = site_checkpoint_file(client.id, int(server_state["rounds_done"]))
        path = run_dir / relative
        if not path.is_file():
            return server_path, f"client {client.id}'s checkpoint {relative} is missing"
        try:
            prototypes.append(read_checkpoint(path, _site_layout(shape))[SITE_PROTOTYPES].numpy())
        except DamagedCheckpoint as err:
            return path, str(err)
    return prototypes


def load_latest_checkpoint(run_dir: Path, federation: Federation) -> list[tuple[Path, str]]:
    """Load the newest intact checkpoint (the server's and every site's of its round) into
    ``federation`` (none: it stays at round 0).

    Returns the newer checkpoint files that are damaged, newest first, each with what is
    wrong with it; they are left in place (:func:`set_aside` moves them)."""
    damaged = []
    shape = _prototype_shape(federation)
    for path in sorted((run_dir / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB), reverse=True):
        try:
            state = read_checkpoint(path, _server_layout(federation.server))
        except DamagedCheckpoint as err:
            damaged.append((path, str(err)))
            continue
        prototypes = [] if shape is None else _sites_prototypes(run_dir, federation, shape, path, state)
        if isinstance(prototypes, tuple):
            damaged.append(prototypes)
            continue
        federation.server.rounds_done = int(state["rounds_done"])
        federation.server.shared = state["shared"].numpy()
        if shape is not None:
            federation.server.centroids = state["centroids"].numpy()
            for client, own in zip(federation.clients, prototypes):
                client.prototypes = own
        break
    return damaged


def set_aside(damaged: list[tuple[Path, str]]) -> None:
    """Rename each damaged checkpoint to ``<name>.damaged``, so that the next resume does not
    trip on it again and the bytes stay there to inspect, and say so, one line each."""
    for path, problem in damaged:
        aside = path.with_name(path.name + DAMAGED_SUFFIX)
        os.replace(path, aside)
        tqdm.write(f"warning: {path} is damaged ({problem}); moved it aside to {aside.name}", file=sys.stderr)


def _rounds_checkpointed_per_ledger(run_dir: Path) -> int:
    """How many rounds the ledger proves were checkpointed. A round starts only from the
    checkpoint of the one before it, so every round with a round entry but the newest had
    its checkpoint written (the newest may have been interrupted before its own)."""
    rounds = {e["round"] for e in read_entries(run_dir / LEDGER_FILE) if e["kind"] == LedgerKind.ROUND}
    return max(len(rounds) - 1, 0)


def _restore_checkpoint(run_dir: Path, federation: Federation) -> list[tuple[Path, str]]:
    """The newest intact checkpoint into ``federation``; the damaged newer ones, to set aside.
    Refuses to start again from round 1 when rounds were checkpointed but none is intact."""
    damaged = load_latest_checkpoint(run_dir, federation)
    if federation.server.rounds_done == 0 and (damaged or _rounds_checkpointed_per_ledger(run_dir)):
        found = "; ".join(f"{path.name}: {problem}" for path, problem in damaged) or "none found"
        raise RunDirError(
            f"{run_dir / CHECKPOINTS_DIR} has no intact checkpoint ({found}) but the ledger records completed "
            "rounds; refusing to start the run again from round 1"
        )
    return damaged


# --- evaluation --------------------------------------------------------------------------


def _model_metrics(
    model: ImitationModel, shared: np.ndarray, prototypes: np.ndarray | None, windows: np.ndarray, actions: np.ndarray
) -> dict[str, float]:
    set_shared_vector(model, shared)
    model.load_prototypes(prototypes)
    probs = model.action_probabilities(torch.from_numpy(windows)).numpy()
    return action_metrics(actions, probs)


def evaluate(federation: Federation, projections: dict[int, Projection]) -> dict:
    """Table 3's Global and Local rows per client, their average, and the source's references.

    Global: the federated model before projection (W^g with the client's aligned prototypes,
    or the averaged prototypes). Local: the same after the client's local projection. A
    model kind without prototypes has no projection (``projections`` is empty): its local
    model is the global one, and it has no prototype counts.
    Every row is scored on the steps of the client's test trajectories the source evaluates
    on (``SourceMetadata.evaluated``: all of them, or the survivors), the references on
    exactly the same steps as the models; each reference is a row of its own name
    (grid-world: ``oracle`` and ``window_bayes``). Each client also gets its prototype
    counts (``fedskill.explain.prototype_counts``): how many of its k prototypes are
    distinct, and how many are used after projection; and its data: its training and test
    trajectory counts and the share of its training steps taking each action.
    """
    config, meta = federation.config, federation.source.metadata
    rows = {
        str(client.id): evaluate_client(
            federation.model, federation.server.shared, client, projections.get(client.id), config, meta
        )
        for client in federation.clients
    }
    references = [
        reference_scores(federation.source.references, client.test_trajectories, config, meta)
        for client in federation.clients
    ]
    return summarize_metrics(rows, references)


def evaluate_client(
    model: ImitationModel,
    shared: np.ndarray,
    client: Client,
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


# --- the run -----------------------------------------------------------------------------


def prepare_run_dir(config: Config, out: Path) -> Path:
    """Create ``out``, or take it if it is an empty directory (as ``git init`` does), and write
    the run's configuration into it. Anything already in ``out`` is refused, never touched."""
    if (out / CONFIG_FILE).is_file():
        finished = finished_rounds(out)
        if finished is not None:
            raise RunDirError(
                f"{out} already exists and holds a run that finished at round {finished}; choose a new --out"
            )
        raise ResumableRunDir(out)
    try:
        if out.exists() and not out.is_dir():
            raise RunDirError(f"{out} already exists and is not a directory; choose a new --out")
        if out.is_dir() and any(out.iterdir()):
            raise RunDirError(
                f"{out} already exists, is not empty and is not a run directory (no {CONFIG_FILE}); "
                "choose a new or empty --out"
            )
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RunDirError(f"cannot make {out} the run directory: {err.strerror or err}") from None
    save_config(config, out / CONFIG_FILE)
    return out


def finished_rounds(run_dir: Path) -> int | None:
    """The rounds a finished run did (its ledger's run_end record), or None if it has not finished."""
    try:
        ends = [e["rounds_done"] for e in read_entries(run_dir / LEDGER_FILE) if e["kind"] == LedgerKind.RUN_END]
    except ValueError as err:  # an unreadable line: resuming onto it would hide the damage
        raise RunDirError(f"the run's ledger is damaged ({err}); refusing to touch {run_dir}") from None
    return ends[-1] if ends else None


def resume_run_dir(run_dir: Path) -> Config:
    """The configuration of the unfinished run in ``run_dir``; reads, never writes."""
    if not (run_dir / CONFIG_FILE).is_file():
        raise RunDirError(f"{run_dir} is not a run directory (no {CONFIG_FILE})")
    finished = finished_rounds(run_dir)
    if finished is not None:
        raise RunDirError(f"run already finished at round {finished}; nothing to do")
    return load_config(run_dir / CONFIG_FILE)


def build_aggregator(config: Config, recorder: RunRecorder, dropouts: DropoutInjector) -> SumAggregator:
    """Secure aggregation by default; the plaintext reference only when asked for.

    Each client's participation log lives in its own directory of the run, so a resumed
    run keeps it: a re-run round is never unmasked for a second survivor set."""
    if not config.secagg.enabled:
        return PlaintextAggregator(on_instance=recorder.plaintext_instance)
    roster = range(config.federation.clients)
    try:
        participation = {c: ParticipationLog(recorder.client_dir(c) / SECAGG_PARTICIPATION_FILE) for c in roster}
    except ParticipationLogError as err:
        # Starting it afresh would let a server have a re-run round unmasked for a second survivor set.
        raise RunDirError(f"{err}; refusing to go on without it: restore the file from a backup") from None
    return SecureAggregator(
        roster=roster,
        params=config.secagg.params(),
        dropouts=dropouts,
        on_instance=recorder.secure_instance,
        participation=participation,
    )


# --- local training: plain or DP --------------------------------------------------------


@dataclass
class LocalTraining:
    sites: list[SiteParty]  # what the round calls, one per client, in client order
    steps_per_round: int  # local steps of all clients in one round, for the progress bar

    @property
    def private(self) -> dict[int, PrivateTrainer]:
        """The DP trainers by client id (empty for a non-private run)."""
        return {site.id: site.private for site in self.sites if site.private is not None}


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
    spent = _ledger_steps(recorder) if config.dp.epsilon is not None else {}
    sites = [
        site_party(c, config, federation.model, recorder.client_dir(c.id) / ACCOUNTANT_FILE, spent.get(c.id, 0))
        for c in federation.clients
    ]
    if config.dp.epsilon is None:
        fed = config.federation
        steps = sum(fed.local_epochs * -(-c.train_segments.n_segments // fed.batch_size) for c in federation.clients)
    else:
        steps = sum(site.private.engine.plan.steps_per_round for site in sites if site.private is not None)
    return LocalTraining(sites=sites, steps_per_round=steps)


def site_party(client: Client, config: Config, model: ImitationModel, accountant_file: Path, spent: int) -> SiteParty:
    """One site's party: plain local training, or DP-SGD with its accountant continued from
    ``accountant_file`` (``spent``: its DP-SGD steps so far, as its ledger records them)."""
    if config.dp.epsilon is None:
        return SiteParty(client, partial(_plain_update, client, config), model)
    private = PrivateTrainer(client, config)
    _restore_accountant(client.id, private, accountant_file, spent)
    return SiteParty(client, partial(_private_update, private, accountant_file), model, private=private)


def _ledger_steps(recorder: RunRecorder) -> dict[int, int]:
    """Each client's DP-SGD steps so far, as the ledger records them."""
    return {
        e["client"]: e["total_steps"] for e in read_entries(recorder.ledger.path) if e["kind"] == LedgerKind.DP_ROUND
    }


def _restore_accountant(client_id: int, trainer: PrivateTrainer, state_file: Path, recorded: int) -> None:
    """On resume the accountant continues; it never restarts, and never from less than
    the ``recorded`` steps the ledger says were spent (a missing or older state file would
    hide earlier steps)."""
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


@dataclass
class _OnDisk:
    """What a resume would carry on after, kept current while training."""

    rounds_done: int | None = None  # None: the run's checkpoints have not been read yet


def train(
    config: Config,
    run_dir: Path,
    progress: bool = True,
    on_round: Callable[[RoundReport], None] = lambda report: None,
    federation: Federation | None = None,
) -> dict:
    """Train into ``run_dir``, continuing from its newest intact checkpoint if it has one.

    ``federation``, if given, is ``build_federation(config)`` made beforehand (the CLI
    builds it before the run directory, so that bad data writes nothing).

    Ctrl-C raises :class:`TrainingInterrupted` (a ``KeyboardInterrupt``) with the rounds
    checkpointed so far; the ledger then verifies up to its last complete entry."""
    on_disk = _OnDisk()
    try:
        return _train(config, run_dir, progress, on_round, on_disk, federation or build_federation(config))
    except KeyboardInterrupt:
        raise TrainingInterrupted(on_disk.rounds_done, config.federation.rounds) from None


def _train(
    config: Config,
    run_dir: Path,
    progress: bool,
    on_round: Callable[[RoundReport], None],
    on_disk: _OnDisk,
    federation: Federation,
) -> dict:
    for note in federation.source.notes:
        tqdm.write(f"data: {note}")
    write_data_names(run_dir, federation.source.metadata)
    damaged = _restore_checkpoint(run_dir, federation)
    resuming = any(read_entries(run_dir / LEDGER_FILE))
    recorder = RunRecorder(run_dir)
    fed = config.federation
    # It may refuse (a DP client's accountant state is missing): damaged checkpoints stay put until it has not.
    local = build_local_training(federation, config, recorder)
    # It may refuse too (a client's participation log is damaged), before anything is written.
    dropouts = DropoutInjector(fed.dropout_rate, config.seed)
    aggregator = build_aggregator(config, recorder, dropouts)
    set_aside(damaged)
    on_disk.rounds_done = federation.server.rounds_done
    if resuming:
        done = federation.server.rounds_done
        where = f"after round {done} of {fed.rounds}" if done else f"at round 1 of {fed.rounds} (no round was complete)"
        tqdm.write(f"resuming {run_dir} {where}")
    if federation.server.rounds_done == 0 and not resuming:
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
    for round_index in range(federation.server.rounds_done, fed.rounds):
        recorder.round = round_index
        dropouts.start_round(round_index, [c.id for c in federation.clients])
        report = _run_round(round_index, federation, local, config, aggregator, recorder, progress)
        for client_id, trainer in local.private.items():
            recorder.ledger.append(LedgerKind.DP_ROUND, **trainer.ledger_fields(round_index))
        # Before the checkpoint: a crash between the two re-runs the round, whose line then wins.
        record_training_curves(
            federation.model, federation.server.shared, federation.clients, config, round_index, run_dir
        )
        save_checkpoint(run_dir, federation)
        on_disk.rounds_done = federation.server.rounds_done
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
            report = federated_round(round_index, federation.server, local.sites, config, aggregator, on_step)
        except (ThresholdError, NoUploads) as abort:
            # Nothing was committed: the next round starts from the last good state.
            federation.server.rounds_done = round_index + 1
            recorder.ledger.append_record(
                RoundRecord(round=round_index + 1, included=[], skipped=True, reason=str(abort))
            )
            tqdm.write(f"round {round_index + 1}/{fed.rounds}: skipped ({abort})")
            return None
    recorder.ledger.append_record(
        RoundRecord(round=round_index + 1, included=list(report.included), skipped=False, reason=None)
    )
    return report


def project_clients(federation: Federation) -> dict[int, Projection]:
    """Algorithm 2 for every client: its prototypes onto its own training segments, under
    the global model (none for a model kind without prototypes)."""
    model = federation.model
    if not isinstance(model, FedSkillModel):
        return {}
    set_shared_vector(model, federation.server.shared)
    projections = {}
    for client in federation.clients:
        model.load_prototypes(client.prototypes)
        projections[client.id] = project_prototypes(model, client.train_segments)
    return projections


def _project(federation: Federation, recorder: RunRecorder) -> dict[int, Projection]:
    """Algorithm 2, once per client, after the last round; its output stays on the client.

    A client whose projection entry is already in the ledger (a run interrupted during
    projection) is not recorded again: the projection is a function of the final
    checkpoint, so it is the same, and the audit allows one per client. A model kind
    without prototypes has nothing to project: no projection, no entry, no picture."""
    if not federation.model.has_prototypes:
        return {}
    projections = project_clients(federation)
    recorded = {e["client"] for e in read_entries(recorder.ledger.path) if e["kind"] == LedgerKind.PROJECTION}
    for client in federation.clients:
        if client.id in recorded:
            continue
        projection = projections[client.id]
        write_projection_files(recorder.client_dir(client.id), client, projection, federation.source.metadata)
        # The ledger entry last: a recorded projection has all its files.
        recorder.projection(client.id, projection, after_round=federation.config.federation.rounds)
    return projections


def write_projection_files(directory: Path, client: Client, projection: Projection, metadata: SourceMetadata) -> None:
    """A client's projection outputs in its own ``directory``: the projection's arrays
    (``PROJECTION_FILE``) and their picture (``PROTOTYPES_PLOT_FILE``)."""
    last_steps = client.train_segments.step_mask.sum(1) - 1
    windows = client.train_segments.windows[projection.segment_index, last_steps[projection.segment_index]]
    plot_prototype_segments(
        windows,
        projection,
        metadata,
        directory / PROTOTYPES_PLOT_FILE,
        f"client {client.id}: projected prototypes (share of its training segments)",
    )
    write_projection(directory, projection, windows)
