"""FedSkill training on Flower's deployment runtime: the round core's calls as messages.

The round (``fedskill.rounds.algorithm.run_round``) and every record it leaves belong to
the round core; this module only carries its calls. The ServerApp runs the round over
``FlowerSites``, whose three calls become messages:

- ``train(broadcast, first)``: one ``train`` message to every site, carrying the round's
  W^g and P^g, the configuration (public; each site checks it is the one it agreed to),
  the previous round's outcome to commit, and the first upload request. In one ClientApp
  process the site commits the previous round, trains this one, computes its upload, and
  answers the instance's AdvertiseKeys in the same reply. Only this stage and ``finish``
  import torch.
- ``aggregate(request, sites)``: one ``request`` message to each site still in the round
  opens the next instance (a clustering iteration, the averaged prototypes); the site
  computes its upload from its round in progress (numpy only) and advertises its keys.
- every instance's later stages are :class:`~fedskill.deploy.secagg_app.InstanceDriver`'s,
  over the upload the site stored, with its participation log guarding Unmask.

After the last round one ``finish`` message carries the last outcome: each site commits
it, projects (Algorithm 2), evaluates and writes its own metrics; nothing goes back.

A site's state between ClientApp processes lives only in its site directory, under the
file names a simulated site uses in ``clients/<id>/`` (``audit.schema``). The server's
run directory holds only the server's; the runtime's own records (per-stage progress,
per-round seconds) go to ``out-dir/flower/``.
"""

from __future__ import annotations

import base64
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from flwr.app import ConfigRecord, Context, Message, RecordDict
from flwr.serverapp import Grid

from audit.ledger import PrivacyLedger
from audit.schema import CONFIG_FILE, DATA_FILE, LEDGER_FILE, SECAGG_PARTICIPATION_FILE
from fedskill.config import Config, config_to_dict, load_config
from fedskill.deploy.codec import (
    ROUND_FILES,
    TRAIN_RECORD,
    MessageError,
    decode_broadcast,
    decode_commit,
    decode_config,
    decode_request,
    encode_broadcast,
    encode_commit,
    encode_request,
)
from fedskill.deploy.roster import position_of, read_roster
from fedskill.deploy.secagg_app import (
    InstanceDriver,
    Opening,
    ServerSettings,
    run_config_path,
    run_config_positive,
    shared_run_config,
    wait_for_nodes,
)
from fedskill.deploy.secagg_site import ROSTER_KEY, SITE_DIR_KEY, Agreement, answer_stage, check_opening
from fedskill.deploy.site_data import read_site_data
from fedskill.deploy.site_identity import SiteError, load_site
from fedskill.federation_builder import initial_prototypes, initial_server, make_client, new_model, source_dynamics
from fedskill.rounds.algorithm import NoUploads, run_round
from fedskill.rounds.checkpoints import restore_server
from fedskill.rounds.messages import RoundBroadcast, RoundOutcome, Upload, UploadRequest
from fedskill.rounds.pending import LocalUpdate, PendingRound, upload_for
from fedskill.rounds.server import FederationServer
from fedskill.rounds.site import FederationSite, SiteFiles
from privacy.aggregation import AggregateResult
from privacy.secagg import ParticipationLog, ServerView
from privacy.secagg.encoding import FixedPoint
from privacy.secagg.graph import Graph
from privacy.secagg.simulation import new_session

UPLOAD_FILE = "upload.npy"  # the site's upload of the instance in progress, read by its secagg stages
RUNTIME_DIR = "flower"  # under the server's run directory: the runtime's progress and timings
TRAIN = "query.train"  # the message that opens a round (and its first instance's AdvertiseKeys)
REQUEST = "query.request"  # the message that opens each later instance of a round
FINISH = "query.finish"  # the message after the last round
FINISH_LOG = "finish.json"  # in RUNTIME_DIR: the finish stage's seconds and failures
ROUNDS_LOG = "rounds.jsonl"  # in RUNTIME_DIR: one line per round (included sites, seconds per instance)
COMMIT_FILE = "commit.json"  # in RUNTIME_DIR: the outcome the next message carries, across a server restart
ROUND_MODEL = "round-model"  # in a site's context.state: the digest of the model it trained this round from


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
            train_timeout=run_config_positive(run_config, "train-timeout"),
            **shared_run_config(run_config),
        )


@dataclass(frozen=True)
class DeployedInstance:
    """The server's own account of a completed instance, for ``ServerRecords.secure_instance``."""

    sum: np.ndarray
    included: tuple[int, ...]
    clip_events: None  # counted by each site in its own log, never sent to the server
    server_view: ServerView
    session_id: bytes
    encoding: FixedPoint
    threshold: int
    graph: Graph
    responded: dict[str, tuple[int, ...]]


def upload_length(request: UploadRequest, config: Config, broadcast: RoundBroadcast) -> int:
    """Coordinates of every site's upload for ``request``, from the public shapes alone: a
    site of zeros computes it."""
    prototypes = (
        None if broadcast.centroids is None else np.zeros((config.model.prototypes, broadcast.centroids.shape[1]))
    )
    update = LocalUpdate(np.zeros_like(broadcast.shared), prototypes)
    continuing = request.kind.value if request.kind in (Upload.KMEANS, Upload.GMM) else ""
    shape_only = PendingRound(request.round_index, 0, 1.0, config.federation.match, update, continuing)
    vector, _ = shape_only.upload(request)
    return len(vector)


class FlowerSites:
    """``fedskill.rounds.algorithm.Sites`` over Flower's grid: each call is messages to the sites."""

    def __init__(self, grid: Grid, nodes: list[int], settings: TrainSettings, server: FederationServer) -> None:
        self.grid, self.nodes, self.settings, self.server = grid, nodes, settings, server
        self.config = server.config
        self.keys = list(read_roster(settings.roster).public_keys().values())
        self.runtime_dir = settings.run_dir / RUNTIME_DIR
        self.runtime_dir.mkdir(exist_ok=True)
        self.node_of: dict[int, int] = {}  # site id -> node, as its last advertised keys said
        self.broadcast: RoundBroadcast | None = None
        self.seconds: dict[str, float] = {}  # this round's instances, by purpose
        self.to_commit = read_commit(self.runtime_dir)  # the previous round's outcome, for the next message

    def _records(self, broadcast: RoundBroadcast) -> dict[str, Any]:
        return encode_broadcast(broadcast, self.config) | (self.to_commit or {})

    def train(self, broadcast: RoundBroadcast, first: UploadRequest) -> AggregateResult:
        self.broadcast, self.seconds = broadcast, {}
        content = ConfigRecord(self._records(broadcast) | encode_request(first))
        opening = Opening(TRAIN, {TRAIN_RECORD: content}, self.settings.train_timeout)
        return self._instance(first, self.nodes, opening)

    def aggregate(self, request: UploadRequest, sites: Sequence[int]) -> AggregateResult:
        assert self.broadcast is not None, "an instance of a round opens after its train message"
        content = ConfigRecord(encode_broadcast(self.broadcast, self.config) | encode_request(request))
        opening = Opening(REQUEST, {TRAIN_RECORD: content}, self.settings.stage_timeout)
        return self._instance(request, [self.node_of[i] for i in sites if i in self.node_of], opening)

    def commit(self, broadcast: RoundBroadcast, outcome: RoundOutcome | None) -> None:
        """The outcome goes out with the next message (the next round's, or finish)."""
        self.to_commit = encode_commit(broadcast.round_index, outcome)
        write_commit(self.runtime_dir, self.to_commit)

    def _instance(self, request: UploadRequest, nodes: list[int], opening: Opening) -> AggregateResult:
        assert self.broadcast is not None
        params = self.config.secagg.params()
        session = new_session(params, self.keys, upload_length(request, self.config, self.broadcast))
        settings = ServerSettings(
            self.runtime_dir, self.settings.roster, session.length, self.settings.stage_timeout,
            self.settings.nodes_timeout, params,
        )  # fmt: skip
        driver = InstanceDriver(self.grid, session, settings, self.broadcast.digest)
        started = time.perf_counter()
        try:
            driver.run(nodes, request.purpose, opening)
        finally:
            self.seconds[request.purpose] = time.perf_counter() - started
        if not driver.node_of:
            raise NoUploads("no site had an update to upload")
        self.node_of |= driver.node_of
        output = driver.server.output()
        decoded = session.encoding.decode(output.integer_sum)
        instance = DeployedInstance(
            sum=decoded,
            included=output.included,
            clip_events=None,
            server_view=ServerView(tuple(driver.server.view)),
            session_id=session.session_id,
            encoding=session.encoding,
            threshold=session.threshold,
            graph=output.graph,
            responded={label: record.accepted for label, record in driver.stages.items()},
        )
        # The roster's order is the client ids': protocol index i is client i.
        self.server.records.secure_instance(request.purpose, tuple(range(len(self.keys))), instance)
        return AggregateResult(decoded, output.included)

    def finish(self) -> None:
        """The finish message to every site; its seconds and the sites that failed it, in the runtime's records."""
        started = time.perf_counter()
        state = self.server.state
        broadcast = RoundBroadcast(state.rounds_done, state.shared, state.centroids)
        content = RecordDict({TRAIN_RECORD: ConfigRecord(self._records(broadcast))})
        timeout = self.settings.train_timeout
        messages = [self.grid.create_message(content, FINISH, node, FINISH, ttl=timeout) for node in self.nodes]
        failed = {
            str(reply.metadata.src_node_id): f"error reply {reply.error.code}: {reply.error.reason}"
            for reply in self.grid.send_and_receive(messages, timeout=timeout)
            if reply.has_error()
        }
        finished = {"seconds": time.perf_counter() - started, "failed": failed}
        (self.runtime_dir / FINISH_LOG).write_text(json.dumps(finished) + "\n")


def write_commit(runtime_dir: Path, content: dict[str, Any]) -> None:
    """The outcome to send with the next message, kept so that a restarted server still sends it."""
    readable = {
        key: {"base64": base64.b64encode(v).decode()} if isinstance(v, bytes) else v for key, v in content.items()
    }
    partial = runtime_dir / (COMMIT_FILE + ".tmp")
    partial.write_text(json.dumps(readable))
    os.replace(partial, runtime_dir / COMMIT_FILE)


def read_commit(runtime_dir: Path) -> dict[str, Any] | None:
    path = runtime_dir / COMMIT_FILE
    if not path.is_file():
        return None
    stored = json.loads(path.read_text())
    return {key: base64.b64decode(v["base64"]) if isinstance(v, dict) else v for key, v in stored.items()}


class TrainingServer:
    """The server's side of the run: its party over the grid's sites."""

    def __init__(self, grid: Grid, settings: TrainSettings) -> None:
        self.grid, self.settings = grid, settings
        config = load_config(settings.run_dir / CONFIG_FILE)
        names = json.loads((settings.run_dir / DATA_FILE).read_text())
        state = initial_server(new_model(config, len(names["features"]), len(names["actions"])), config)
        restore_server(settings.run_dir, state)  # a restarted server carries on after its last checkpoint
        self.server = FederationServer(config, state, settings.run_dir)

    def run(self) -> None:
        config, server = self.server.config, self.server
        server.start()
        roster = read_roster(self.settings.roster)
        nodes = wait_for_nodes(self.grid, len(roster.entries), self.settings.nodes_timeout)
        sites = FlowerSites(self.grid, nodes, self.settings, server)
        for round_index in range(server.state.rounds_done, config.federation.rounds):
            started = time.perf_counter()
            report = run_round(server, sites, round_index)
            included = None if report.skipped is not None else list(report.included)
            line = {"round": round_index + 1, "included": included, "seconds": time.perf_counter() - started}
            with (sites.runtime_dir / ROUNDS_LOG).open("a") as log:
                log.write(json.dumps({**line, "stages": sites.seconds}) + "\n")
        sites.finish()
        server.finish()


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


def open_site(context: Context, request: ConfigRecord) -> FederationSite:
    """The site's party, rebuilt from its directory and the server's message (its agreed
    configuration): its own data, model, prototypes and accountant, and its own ledger."""
    site = load_site(Path(str(context.node_config[SITE_DIR_KEY])))
    config = agreed_config(decode_config(request), site.path)
    parts, metadata = read_site_data(Path(site.record.data))
    model = new_model(config, metadata.n_features, metadata.n_actions)
    roster = Path(str(context.node_config[ROSTER_KEY]))
    client_id = position_of(read_roster(roster), site.entry, str(roster))
    client = make_client(client_id, parts, config, metadata, initial_prototypes(model), source_dynamics(config))
    files = SiteFiles(site.path, PrivacyLedger(site.path / LEDGER_FILE), own_run=True)
    party = FederationSite(client, config, metadata, model, files)
    party.restore_newest_prototypes()
    return party


def _commit_previous(
    party: FederationSite, previous: tuple[int, RoundOutcome | None] | None, broadcast: RoundBroadcast
) -> None:
    """Commit the round a message reports the outcome of (``previous``), under the W^g it broadcasts."""
    if previous is not None:
        round_index, outcome = previous
        party.commit(RoundBroadcast(round_index, broadcast.shared, broadcast.centroids), outcome)


def _answer_with_upload(
    message: Message, context: Context, site_dir: Path, vector: np.ndarray, agreement: Agreement
) -> Message:
    """Store the instance's upload in the site's directory and answer its AdvertiseKeys,
    under the site's own ``agreement`` (the purpose it derived, its secagg settings)."""
    upload, participation = site_dir / UPLOAD_FILE, site_dir / SECAGG_PARTICIPATION_FILE
    partial = site_dir / (UPLOAD_FILE + ".tmp")
    with partial.open("wb") as out:
        np.save(out, vector, allow_pickle=False)
    os.replace(partial, upload)
    # Where this instance's later stages find the upload and the participation log.
    context.state[ROUND_FILES] = ConfigRecord({"upload": str(upload), "participation": str(participation)})
    return answer_stage(
        message,
        context,
        lambda site: np.load(upload, allow_pickle=False),
        lambda site: ParticipationLog(participation),
        agreement,
    )


def site_train(message: Message, context: Context) -> Message:
    """Commit the previous round, train this one, and answer its first instance's
    AdvertiseKeys with the upload (no reply to the protocol: nothing to upload)."""
    request = message.content.config_records[TRAIN_RECORD]
    party = open_site(context, request)
    first, broadcast = decode_request(request), decode_broadcast(request)
    agreement = Agreement(first.purpose, party.config.secagg.params(), broadcast.digest)
    check_opening(message, context, agreement)  # before it commits, trains or spends anything
    previous = decode_commit(request)
    party.check_order(broadcast.round_index, None if previous is None else previous[0])
    # Every instance of the round is bound to the model this site trained from.
    context.state[ROUND_MODEL] = ConfigRecord({"digest": broadcast.digest})
    _commit_previous(party, previous, broadcast)
    party.start()
    if not party.train(broadcast):
        return Message(RecordDict({TRAIN_RECORD: ConfigRecord({})}), reply_to=message)
    return _answer_with_upload(message, context, party.files.directory, party.upload(first), agreement)


def site_request(message: Message, context: Context) -> Message:
    """Open a later instance of the round: the upload from the site's round in progress (no torch)."""
    site_dir = load_site(Path(str(context.node_config[SITE_DIR_KEY]))).path
    request = decode_request(message.content.config_records[TRAIN_RECORD])
    model = context.state.config_records[ROUND_MODEL]["digest"]
    if not isinstance(model, bytes):
        raise MessageError("the site's record of its round's model is not a digest")
    agreement = Agreement(request.purpose, load_config(site_dir / CONFIG_FILE).secagg.params(), model)
    check_opening(message, context, agreement)  # before its round in progress moves on
    return _answer_with_upload(message, context, site_dir, upload_for(site_dir, request), agreement)


def site_finish(message: Message, context: Context) -> Message:
    """Commit the last round, project, evaluate; the metrics stay in the site's directory."""
    request = message.content.config_records[TRAIN_RECORD]
    party, broadcast = open_site(context, request), decode_broadcast(request)
    _commit_previous(party, decode_commit(request), broadcast)
    party.finish(broadcast.shared)
    return Message(RecordDict({TRAIN_RECORD: ConfigRecord({})}), reply_to=message)
