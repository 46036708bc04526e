"""FedSkill training on Flower's deployment runtime: what the server's and the sites' apps do.

The Flower apps themselves are in :mod:`fedskill.deploy.train_app`, which imports this
module (and with it torch) only in the stages that need it.

The server and every site are separate processes; Flower carries their messages. The
round is the simulation's ``federation.alignment: single`` round (``fedskill.federation``:
``single_round_upload`` at each site, ``finish_single_round`` at the server), so the two
engines compute the same thing. Per round, the ServerApp opens

1. ``train`` (one message to every site): the round, W^g and P^g, the configuration (it
   is public), and the previous round's outcome (who is in its sum). In one ClientApp
   process the site commits the previous round (matches its prototypes, checkpoints
   them, appends its training-curve point), then trains round r from W^g (plain or
   DP-SGD, its accountant in its directory) and stores its one upload vector in its
   directory (``upload.npy``; ``np.save``, never pickle). Only this stage imports torch.
2. the five stages of one secure aggregation instance over the stored vectors of the
   sites that trained (:class:`~fedskill.deploy.secagg_app.InstanceDriver`, with the
   site's participation log guarding Unmask). The server decodes the sum, takes the
   server step, writes its ledger entries and its view, and checkpoints.

After the last round, one ``finish`` message: each site commits the last round, projects
its prototypes onto its own training segments (Algorithm 2), evaluates on its own test
split and writes its own ``metrics.json``. Nothing of it goes back to the server.

A site's state between ClientApp processes lives only in its site directory, under the
file names a simulated run uses in ``clients/<id>/`` (``audit.schema``): its checkpoints
(``weights_only`` torch files), accountant, participation log, training curves,
projection, its own hash-chained ledger, and the round's pending update (``pending.npz``)
until the round is committed. The server's run directory (``out-dir``) holds only the
server's: config.yaml, data.json, checkpoints, server_view/, its ledger; the runtime's own
records (per-stage progress, per-round seconds) go to ``out-dir/flower/``.
"""

from __future__ import annotations

import io
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from flwr.app import ConfigRecord, Context, Message, RecordDict
from flwr.serverapp import Grid

from audit.ledger import PrivacyLedger, read_entries
from audit.schema import (
    ACCOUNTANT_FILE,
    CHECKPOINT_GLOB,
    CHECKPOINTS_DIR,
    CONFIG_FILE,
    DATA_FILE,
    LEDGER_FILE,
    METRICS_FILE,
    PROJECTION_FILE,
    SECAGG_PARTICIPATION_FILE,
    TRAINING_CURVES_FILE,
    LedgerKind,
    ProjectionRecord,
    RoundRecord,
    RunEndRecord,
    RunStartRecord,
    checkpoint_name,
)
from fedskill.client import LocalUpdate
from fedskill.config import Config, config_from_dict, config_to_dict, load_config
from fedskill.dp_selftest import decomposability_selftest
from fedskill.federation import (
    finish_single_round,
    join_single_round,
    single_purpose,
    single_round_outcome,
    single_round_upload,
)
from fedskill.model import FedSkillModel
from fedskill.parties import RoundBroadcast, RoundOutcome, ServerParty, SiteParty
from fedskill.projection import project_prototypes
from fedskill.recording import RunRecorder, git_commit, software_version
from fedskill.train import (
    evaluate_client,
    initial_prototypes,
    initial_server,
    make_client,
    new_model,
    privacy_declaration,
    read_site_checkpoint,
    restore_server,
    save_server_checkpoint,
    save_site_checkpoint,
    site_party,
    write_projection_files,
)
from fedskill.training_curves import append_curve_point
from fedskill.weights import set_shared_vector
from privacy.aggregation import AggregateResult
from privacy.clustering import KMeansClient
from privacy.secagg import ParticipationLog, ServerView, ThresholdError
from privacy.secagg.constants import Stage
from privacy.secagg.encoding import FixedPoint
from privacy.secagg.graph import Graph
from privacy.secagg.simulation import new_session

from .roster import position_of, read_roster
from .secagg_app import (
    ROSTER_KEY,
    SITE_DIR_KEY,
    InstanceDriver,
    Opening,
    ServerSettings,
    answer_stage,
    run_config_path,
    run_config_positive,
    wait_for_nodes,
)
from .site import Site, SiteError, load_site
from .site_data import read_site_data
from .train_app import ROUND_FILES

TRAIN_RECORD = "train"  # the ConfigRecord of the train and finish messages and their replies
UPLOAD_FILE = "upload.npy"  # the site's upload of the round in progress, read by its secagg stages
PENDING_FILE = "pending.npz"  # the site's trained update of the round in progress, until it is committed
RUNTIME_DIR = "flower"  # under the server's run directory: the runtime's progress and timings
TRAIN = "query.train"  # the message that opens a round (and its instance's AdvertiseKeys)
FINISH = "query.finish"  # the message after the last round
FINISH_LOG = "finish.json"  # in RUNTIME_DIR: the finish stage's seconds and failures
ROUNDS_LOG = "rounds.jsonl"  # in RUNTIME_DIR: one line per round (included sites, seconds per stage)

# -- messages: arrays as .npy bytes (never pickle), the configuration as YAML -----------------


def array_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array, dtype=np.float64), allow_pickle=False)
    return buffer.getvalue()


def bytes_array(raw: Any) -> np.ndarray:
    if not isinstance(raw, bytes):
        raise ValueError(f"expected an array as .npy bytes, got {type(raw).__name__}")
    return np.load(io.BytesIO(raw), allow_pickle=False)


def config_text(config: Config) -> str:
    return yaml.safe_dump(config_to_dict(config), sort_keys=False)


def _round_message(
    config: Config, round_index: int, server: ServerParty, previous: tuple[int, ...] | None
) -> dict[str, Any]:
    """The train (or finish) message's content: the round, W^g, P^g, the configuration, and
    the previous round's outcome: the sites in its sum, or none (it was skipped, or there
    was none)."""
    content: dict[str, Any] = {
        "round": round_index,
        "config": config_text(config),
        "shared": array_bytes(server.shared),
        "committed": previous is not None,
        "included": list(previous or ()),
    }
    if server.centroids is not None:
        content["centroids"] = array_bytes(server.centroids)
    return content


# -- the server ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainSettings:
    """The ServerApp's run config (``[tool.flwr.app.config]`` in train_app_dir/pyproject.toml)."""

    run_dir: Path  # the server's run directory: config.yaml and data.json in it before the run
    roster: Path
    train_timeout: float  # seconds the train and finish stages wait for the sites
    stage_timeout: float  # seconds each secure aggregation stage waits
    nodes_timeout: float

    @classmethod
    def from_run_config(cls, run_config: dict[str, Any]) -> "TrainSettings":
        return cls(
            run_dir=run_config_path(run_config, "out-dir"),
            roster=run_config_path(run_config, "roster"),
            train_timeout=run_config_positive(run_config, "train-timeout"),
            stage_timeout=run_config_positive(run_config, "stage-timeout"),
            nodes_timeout=run_config_positive(run_config, "nodes-timeout"),
        )


@dataclass(frozen=True)
class DeployedInstance:
    """The server's own account of a completed instance, for ``RunRecorder.secure_instance``."""

    sum: np.ndarray
    included: tuple[int, ...]
    clip_events: tuple[int, ...]  # as the sites reported them with their masked inputs
    server_view: ServerView
    session_id: bytes
    encoding: FixedPoint
    threshold: int
    graph: Graph
    responded: dict[str, tuple[int, ...]]


def upload_length(config: Config, server: ServerParty) -> int:
    """Coordinates of every site's ``single_round_upload`` this round (public: from the shapes alone)."""
    n_weights = len(server.shared)
    if server.centroids is None:
        return n_weights + 1
    if config.federation.prototype_aggregation == "average":
        return n_weights + server.centroids.size + 1
    # K-means: [n W | n | the statistics' layout, as a client with K prototypes uploads them]
    statistics = KMeansClient(0, server.centroids, config.federation.match).upload(server.centroids)
    return n_weights + 1 + len(statistics)


class TrainingServer:
    """The server's side of the run: its party, its run directory, and the grid."""

    def __init__(self, grid: Grid, settings: TrainSettings) -> None:
        self.grid, self.settings = grid, settings
        self.config = load_config(settings.run_dir / CONFIG_FILE)
        names = json.loads((settings.run_dir / DATA_FILE).read_text())
        model = new_model(self.config, len(names["features"]), len(names["actions"]))
        self.server = initial_server(model, self.config)
        restore_server(settings.run_dir, self.server)  # a restarted server carries on after its last checkpoint
        self.keys = list(read_roster(settings.roster).public_keys().values())
        self.recorder = RunRecorder(settings.run_dir)
        self.runtime_dir = settings.run_dir / RUNTIME_DIR
        self.runtime_dir.mkdir(exist_ok=True)

    def run(self) -> None:
        config = self.config
        entries = list(read_entries(self.recorder.ledger.path))
        if not entries:
            self.recorder.ledger.append_record(
                RunStartRecord(
                    config=config_to_dict(config),
                    secagg=True,
                    privacy=privacy_declaration(config),
                    software_version=software_version(),
                    git_commit=git_commit(),
                )
            )
        nodes = wait_for_nodes(self.grid, len(self.keys), self.settings.nodes_timeout)
        previous = _outcome_of(entries, self.server.rounds_done)
        for round_index in range(self.server.rounds_done, config.federation.rounds):
            started = time.perf_counter()
            self.recorder.round = round_index
            outcome, stages, reason = self._round(nodes, round_index, previous)
            if outcome is None:
                self.server.rounds_done = round_index + 1
                self.recorder.ledger.append_record(
                    RoundRecord(round=round_index + 1, included=[], skipped=True, reason=reason)
                )
            else:
                self.server.commit(round_index, outcome)
                self.recorder.ledger.append_record(
                    RoundRecord(round=round_index + 1, included=list(outcome.included), skipped=False, reason=None)
                )
            save_server_checkpoint(self.settings.run_dir, self.server)
            previous = None if outcome is None else outcome.included
            self._log_round(round_index, previous, time.perf_counter() - started, stages)
        self._finish(nodes, previous)
        self.recorder.ledger.append_record(RunEndRecord(rounds_done=self.server.rounds_done))

    def _finish(self, nodes: list[int], previous: tuple[int, ...] | None) -> None:
        """The finish message to every site; its seconds and the sites that failed it, in the runtime's records."""
        started = time.perf_counter()
        rounds = self.config.federation.rounds
        content = RecordDict({TRAIN_RECORD: ConfigRecord(_round_message(self.config, rounds, self.server, previous))})
        timeout = self.settings.train_timeout
        messages = [self.grid.create_message(content, FINISH, node, FINISH, ttl=timeout) for node in nodes]
        failed = {
            str(reply.metadata.src_node_id): f"error reply {reply.error.code}: {reply.error.reason}"
            for reply in self.grid.send_and_receive(messages, timeout=timeout)
            if reply.has_error()
        }
        finished = {"seconds": time.perf_counter() - started, "failed": failed}
        (self.runtime_dir / FINISH_LOG).write_text(json.dumps(finished) + "\n")

    def _round(
        self, nodes: list[int], round_index: int, previous: tuple[int, ...] | None
    ) -> tuple[RoundOutcome | None, dict[str, float], str | None]:
        """One round: the train message opens the round's secure aggregation instance (each
        site trains, then advertises its keys in its reply), whose sum the server finishes
        the round from; (None, seconds per stage, why) if the round must be skipped."""
        config = self.config
        has_prototypes = self.server.centroids is not None
        purpose = f"round{round_index + 1}/{single_purpose(config.federation, has_prototypes)}"
        params = config.secagg.params()
        session = new_session(params, self.keys, upload_length(config, self.server))
        settings = ServerSettings(
            out_dir=self.runtime_dir,
            roster=self.settings.roster,
            length=session.length,
            stage_timeout=self.settings.stage_timeout,
            nodes_timeout=self.settings.nodes_timeout,
            params=params,
        )
        driver = InstanceDriver(self.grid, session, settings)
        content = ConfigRecord(_round_message(config, round_index, self.server, previous))
        opening = Opening(TRAIN, {TRAIN_RECORD: content}, self.settings.train_timeout)
        try:
            driver.run(nodes, purpose, opening)
        except ThresholdError as abort:
            return None, _seconds(driver), str(abort)
        output = driver.server.output()
        decoded = session.encoding.decode(output.integer_sum)
        clip_events = {node: n for record in driver.stages.values() for node, n in record.clip_events.items()}
        instance = DeployedInstance(
            sum=decoded,
            included=output.included,
            clip_events=tuple(clip_events.get(driver.node_of.get(i, -1), 0) for i in range(len(self.keys))),
            server_view=ServerView(tuple(driver.server.view)),
            session_id=session.session_id,
            encoding=session.encoding,
            threshold=session.threshold,
            graph=output.graph,
            responded={label: record.accepted for label, record in driver.stages.items()},
        )
        # The roster's order is the client ids': protocol index i is client i.
        self.recorder.secure_instance(purpose, tuple(range(len(self.keys))), instance)
        outcome = finish_single_round(self.server, config.federation, AggregateResult(decoded, output.included))
        return outcome, _seconds(driver), None

    def _log_round(
        self, round_index: int, included: tuple[int, ...] | None, seconds: float, stages: dict[str, float]
    ) -> None:
        line = {"round": round_index + 1, "included": None if included is None else list(included)}
        with (self.runtime_dir / ROUNDS_LOG).open("a") as log:
            log.write(json.dumps({**line, "seconds": seconds, "stages": stages}) + "\n")


def _outcome_of(entries: list[dict[str, Any]], round_number: int) -> tuple[int, ...] | None:
    """The sites in round ``round_number``'s sum, as the server's ledger's last entry for it
    records them; None if it was skipped, or there is none (round 0: the run's start)."""
    rounds = [e for e in entries if e["kind"] == LedgerKind.ROUND and e["round"] == round_number]
    if not rounds or rounds[-1]["skipped"]:
        return None
    return tuple(rounds[-1]["included"])


def _seconds(driver: InstanceDriver) -> dict[str, float]:
    """Seconds per stage; the train message opens AdvertiseKeys."""
    labels = {Stage.ADVERTISE.label: f"train+{Stage.ADVERTISE.label}"}
    return {labels.get(label, label): record.seconds for label, record in driver.stages.items()}


def server_main(grid: Grid, context: Context) -> None:
    TrainingServer(grid, TrainSettings.from_run_config(dict(context.run_config))).run()


# -- the site -----------------------------------------------------------------------------


def _differing_keys(ours: Any, theirs: Any, prefix: str = "") -> list[str]:
    """The dotted keys at which two configuration dictionaries differ."""
    if not (isinstance(ours, dict) and isinstance(theirs, dict)):
        return [] if ours == theirs else [prefix.rstrip(".") or "(the whole configuration)"]
    return [
        key
        for name in sorted(set(ours) | set(theirs))
        for key in _differing_keys(ours.get(name), theirs.get(name), f"{prefix}{name}.")
    ]


def agreed_config(sent: Config, site_dir: Path) -> Config:
    """The server's configuration, if it is exactly the one the site agreed to (its own
    ``config.yaml``): a server must not be able to change what a site trains under, least
    of all its privacy settings."""
    own_file = site_dir / CONFIG_FILE
    if not own_file.is_file():
        raise SiteError(
            f"{own_file} is missing: a site trains only under the configuration it agreed to; "
            f"put the federation's {CONFIG_FILE} there"
        )
    differing = _differing_keys(config_to_dict(load_config(own_file)), config_to_dict(sent))
    if differing:
        raise SiteError(
            f"the server's configuration differs from this site's {own_file} at {', '.join(differing)}; "
            "refusing to train under it"
        )
    return sent


class SiteRun:
    """One site's side of the run in one ClientApp process, rebuilt from its directory and
    the server's message: its client (its own data), its party and its ledger."""

    def __init__(self, site: Site, roster: Path, request: ConfigRecord) -> None:
        self.site, self.dir = site, site.path
        self.config = agreed_config(
            config_from_dict(yaml.safe_load(str(request["config"])), "the server's configuration"), site.path
        )
        self.fed = self.config.federation
        parts, self.metadata = read_site_data(Path(site.record.data))
        self.model = new_model(self.config, self.metadata.n_features, self.metadata.n_actions)
        client_id = position_of(read_roster(roster), site.entry, str(roster))
        self.client = make_client(client_id, parts, self.config, self.metadata, initial_prototypes(self.model))
        self.ledger = PrivacyLedger(self.dir / LEDGER_FILE)
        self._restore_prototypes()
        recorded = [e["total_steps"] for e in read_entries(self.ledger.path) if e["kind"] == LedgerKind.DP_ROUND]
        self.party: SiteParty = site_party(
            self.client, self.config, self.model, self.dir / ACCOUNTANT_FILE, recorded[-1] if recorded else 0
        )
        self.shared = bytes_array(request["shared"])
        self.centroids = bytes_array(request["centroids"]) if "centroids" in request else None

    def _restore_prototypes(self) -> None:
        """The site's prototypes of its newest checkpoint (none yet: the initial ones)."""
        if self.client.prototypes is None:
            return
        newest = sorted((self.dir / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB))
        if newest:
            self.client.prototypes = read_site_checkpoint(newest[-1], self.client.prototypes.shape)

    def commit_previous(self, request: ConfigRecord) -> None:
        """Commit the round whose update is pending, as the server's message reports it:
        match (or take the averaged prototypes) if this site is in its sum, else keep the
        pre-round prototypes; then checkpoint and append the training-curve point."""
        pending = self.dir / PENDING_FILE
        if not pending.is_file():
            return
        with np.load(pending, allow_pickle=False) as stored:
            round_index = int(stored["round"])
            update = (
                LocalUpdate(stored["shared"], stored["prototypes"] if "prototypes" in stored else None)
                if "shared" in stored
                else None
            )
        pending.unlink()
        (self.dir / UPLOAD_FILE).unlink(missing_ok=True)
        if _round(request) != round_index + 1:
            return  # the site missed the round's outcome (it was away): it keeps its pre-round prototypes
        included = tuple(int(i) for i in request["included"])  # type: ignore[union-attr]
        if update is not None and bool(request["committed"]):
            self.party.restore_update(update)
            join_single_round(self.party, self.fed, self.centroids)
            self.party.leave_clustering_unless_in(included)
            self.party.end_round(single_round_outcome(self.fed, self.shared, self.centroids, included))
        rounds = round_index + 1
        if self.client.prototypes is not None:
            save_site_checkpoint(self.dir / CHECKPOINTS_DIR / checkpoint_name(rounds), rounds, self.client.prototypes)
        append_curve_point(
            self.model, self.shared, self.client, self.config, round_index, self.dir / TRAINING_CURVES_FILE
        )

    def start(self) -> None:
        """Once, at the site's first message: its run_start (and a DP site's self-test) in its own ledger."""
        if any(read_entries(self.ledger.path)):
            return
        self.ledger.append_record(
            RunStartRecord(
                config=config_to_dict(self.config),
                secagg=True,
                privacy=privacy_declaration(self.config),
                software_version=software_version(),
                git_commit=git_commit(),
            )
        )
        if self.party.private is not None:
            selftest = decomposability_selftest(self.model, self.client.train_segments, self.config)
            self.ledger.append_record(selftest.ledger_record())
            if not selftest.passed:
                raise RuntimeError(f"DP self-test failed, refusing to train: {selftest.summary()}")

    def train(self, round_index: int) -> bool:
        """LocalUpdate from W^g; stores the upload and the pending update (none: the site
        trained nothing, e.g. its DP budget is spent); False: nothing to upload."""
        trained = self.party.local_update(RoundBroadcast(round_index, self.shared, self.centroids), lambda loss: None)
        if self.party.private is not None:
            self.ledger.append(LedgerKind.DP_ROUND, **self.party.private.ledger_fields(round_index))
        arrays: dict[str, np.ndarray] = {"round": np.array(round_index)}
        if trained:
            upload = single_round_upload(self.party, self.fed, self.centroids)
            _save_atomically(self.dir / UPLOAD_FILE, lambda out: np.save(out, upload, allow_pickle=False))
            arrays["shared"] = self.party.update.shared
            if self.party.update.prototypes is not None:
                arrays["prototypes"] = self.party.update.prototypes
        _save_atomically(self.dir / PENDING_FILE, lambda out: np.savez(out, **arrays))  # type: ignore[arg-type]
        return trained

    def finish(self) -> None:
        """After the last round: project (Algorithm 2), evaluate on the own test split, write metrics.json."""
        projection = None
        if isinstance(self.model, FedSkillModel) and self.client.prototypes is not None:
            set_shared_vector(self.model, self.shared)
            self.model.load_prototypes(self.client.prototypes)
            projection = project_prototypes(self.model, self.client.train_segments)
            if not any(e["kind"] == LedgerKind.PROJECTION for e in read_entries(self.ledger.path)):
                write_projection_files(self.dir, self.client, projection, self.metadata)
                self.ledger.append_record(
                    ProjectionRecord(
                        client=self.client.id,
                        n_prototypes=len(projection.prototypes),
                        after_round=self.fed.rounds,
                        file=PROJECTION_FILE,
                    )
                )
        metrics = evaluate_client(self.model, self.shared, self.client, projection, self.config, self.metadata)
        if self.party.private is not None:
            metrics["privacy"] = {"epsilon": self.party.private.epsilon, "delta": self.party.private.delta}
        (self.dir / METRICS_FILE).write_text(json.dumps({"client": self.client.id, **metrics}, indent=2))
        if not any(e["kind"] == LedgerKind.RUN_END for e in read_entries(self.ledger.path)):  # finished once
            self.ledger.append_record(RunEndRecord(rounds_done=self.fed.rounds))


def _round(request: ConfigRecord) -> int:
    value = request["round"]
    if not isinstance(value, int):
        raise ValueError(f"the server's 'round' is {type(value).__name__}, not an integer")
    return value


def _save_atomically(path: Path, write: Any) -> None:
    partial = path.with_name(path.name + ".tmp")
    with partial.open("wb") as out:
        write(out)
    os.replace(partial, path)


def _site_run(message: Message, context: Context) -> tuple[SiteRun, ConfigRecord]:
    site = load_site(Path(str(context.node_config[SITE_DIR_KEY])))
    request = message.content.config_records[TRAIN_RECORD]
    return SiteRun(site, Path(str(context.node_config[ROSTER_KEY])), request), request


def site_train(message: Message, context: Context) -> Message:
    """Commit the previous round, train this one and store the upload; then, with something
    to upload, answer the round's AdvertiseKeys in the same reply."""
    started = time.perf_counter()
    run, request = _site_run(message, context)
    run.commit_previous(request)
    run.start()
    trained = run.train(_round(request))
    # Where this round's secure aggregation stages find the upload and the participation log.
    upload, participation = run.dir / UPLOAD_FILE, run.dir / SECAGG_PARTICIPATION_FILE
    context.state[ROUND_FILES] = ConfigRecord({"upload": str(upload), "participation": str(participation)})
    reply = ConfigRecord({"trained": trained, "seconds": time.perf_counter() - started})
    if not trained:
        return Message(RecordDict({TRAIN_RECORD: reply}), reply_to=message)
    answer = answer_stage(
        message, context, lambda site: np.load(upload, allow_pickle=False), lambda site: ParticipationLog(participation)
    )
    answer.content[TRAIN_RECORD] = reply
    return answer


def site_finish(message: Message, context: Context) -> Message:
    """Commit the last round, project, evaluate; the metrics stay in the site's directory."""
    started = time.perf_counter()
    run, request = _site_run(message, context)
    run.commit_previous(request)
    run.finish()
    reply = ConfigRecord({"seconds": time.perf_counter() - started})
    return Message(RecordDict({TRAIN_RECORD: reply}), reply_to=message)
