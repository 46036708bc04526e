"""One secure aggregation instance on Flower's deployment runtime: the ServerApp and the ClientApp.

The parties are the project's own (:mod:`privacy.secagg`): the ServerApp drives one
:class:`Server` and each site's ClientApp one :class:`Client`. Flower only carries their
byte messages, each inside a ``ConfigRecord`` of a ``query.secagg`` message:

- Each stage is one broadcast and its replies (``Grid.send_and_receive`` with the stage's
  timeout). AdvertiseKeys is opened by the session configuration (the same to every
  node); every later stage by the server's message to each client. A site whose reply
  does not arrive in time, arrives as an error (its SuperNode is gone, its ClientApp
  failed), or is refused by the server, has dropped out of this instance; the protocol's
  recovery (Shamir unmasking of its pairwise masks) completes the sum if enough remain.
- A node becomes client i by advertising keys signed by roster key i; the server then
  keeps that node as client i's channel for the rest of the instance.
- The server reads the roster (``roster.json``, :mod:`fedskill.deploy.roster`) named by its
  run config. Each site's SuperNode is given its site directory (``site-dir``, made by
  ``fedskill-secure site init``; its key is read by :func:`~fedskill.deploy.site_identity.load_site`
  only) and its own copy of the roster (``roster``) in its node config, and takes part only
  in an instance whose roster is exactly that one (:func:`client_index`).
- The SuperNode runs a fresh ClientApp process for every message, so the client's state
  between stages is its snapshot (:mod:`privacy.secagg.snapshot`) in the node's
  ``context.state``, which stays at the site. Protocol stages import no torch.

The ServerApp writes to ``out-dir``: ``sum.npy`` (the decoded sum, if the instance
completed), ``view.bin`` (:class:`ServerView`: every message the server received),
``result.json`` (status, included clients, per-stage seconds, bytes and dropouts) and
``progress.jsonl`` (one line as each stage is opened).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from flwr.app import ConfigRecord, Context, Message, RecordDict
from flwr.clientapp import ClientApp
from flwr.serverapp import Grid, ServerApp

from privacy.secagg import ParticipationLog, SecAggError, SecAggParams, ServerView, ThresholdError
from privacy.secagg.client import Client
from privacy.secagg.config import SessionConfig
from privacy.secagg.constants import Stage
from privacy.secagg.encoding import check_vector
from privacy.secagg.errors import ConfigurationError
from privacy.secagg.participation import UnmaskGuard
from privacy.secagg.server import Server
from privacy.secagg.simulation import new_session, rounding_generator
from privacy.secagg.snapshot import decode_config, encode_config, restore_client, snapshot_client
from privacy.secagg.wire import read_header

from .inputs import load_input
from .roster import Roster, RosterError, position_of, read_roster
from .site_identity import Site, load_site

ACTION = "query.secagg"
RECORD = "secagg"  # the ConfigRecord carrying the protocol's bytes, in messages and in context.state
SITE_DIR_KEY = "site-dir"  # the SuperNode's --node-config key naming its site directory
ROSTER_KEY = "roster"  # and the one naming the site's own copy of the roster (checked with `site check`)
SITE_LOG = "secagg_stages.jsonl"  # in a site's directory: its seconds and clipping counts per stage, never sent

server_app = ServerApp()
client_app = ClientApp()


# -- the server ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ServerSettings:
    """The ServerApp's run config (``[tool.flwr.app.config]`` in app/pyproject.toml, overridable)."""

    out_dir: Path
    roster: Path  # roster.json (fedskill.deploy.roster): entry i is client i
    length: int  # coordinates of the vectors
    stage_timeout: float  # seconds a stage waits for replies; who has not answered has dropped
    nodes_timeout: float  # seconds to wait for the roster's SuperNodes to connect
    params: SecAggParams

    @classmethod
    def from_run_config(cls, run_config: dict[str, Any]) -> "ServerSettings":
        return cls(
            out_dir=run_config_path(run_config, "out-dir"),
            roster=run_config_path(run_config, "roster"),
            length=int(run_config_positive(run_config, "length")),
            stage_timeout=run_config_positive(run_config, "stage-timeout"),
            nodes_timeout=run_config_positive(run_config, "nodes-timeout"),
            params=SecAggParams(
                threshold=_threshold(run_config["threshold"]),
                graph=str(run_config["graph"]),
                clip=float(run_config["clip"]),
                bits=int(run_config["bits"]),
            ),
        )


def run_config_path(run_config: dict[str, Any], key: str) -> Path:
    value = str(run_config.get(key, ""))
    if not value:
        raise ConfigurationError(f"run config {key!r} must name a path")
    return Path(value)


def run_config_positive(run_config: dict[str, Any], key: str) -> float:
    value = float(run_config[key])
    if not value > 0:
        raise ConfigurationError(f"run config {key!r} must be positive, not {value}")
    return value


def _threshold(value: Any) -> int | float:
    """A TOML integer is a count of clients; a string is a fraction of the roster, e.g. "2/3" (exact)."""
    if isinstance(value, int):
        return value
    try:
        return float(Fraction(str(value)))
    except (ValueError, ZeroDivisionError):
        raise ConfigurationError(f"run config 'threshold' must be a count or a fraction such as \"2/3\", not {value!r}")


@dataclass
class StageRecord:
    """What happened in one stage, for result.json and the benchmark."""

    seconds: float = 0.0
    sent: dict[int, int] = field(default_factory=dict)  # node -> bytes of the server's message to it
    received: dict[int, int] = field(default_factory=dict)  # node -> bytes of its reply
    failed: dict[int, str] = field(default_factory=dict)  # node -> why it dropped (error reply, refusal)
    accepted: tuple[int, ...] = ()  # client indices whose message the server accepted

    def as_json(self) -> dict[str, Any]:
        return {
            "seconds": self.seconds,
            "sent_bytes": _by_node(self.sent),
            "received_bytes": _by_node(self.received),
            "failed": _by_node(self.failed),
            "accepted": list(self.accepted),
        }


def _by_node(values: dict[int, Any]) -> dict[str, Any]:
    return {str(node): value for node, value in sorted(values.items())}


@dataclass(frozen=True)
class Opening:
    """How AdvertiseKeys is opened: by its own ``query.secagg`` message (the default), or
    inside another message that carries ``records`` along and whose reply carries the
    AdvertiseKeys (a training round's train message, :mod:`fedskill.deploy.training`: one
    stage fewer per round). ``timeout``: seconds to wait for its replies (None: the
    instance's stage timeout)."""

    message_type: str = ACTION
    records: Mapping[str, ConfigRecord] = field(default_factory=dict)
    timeout: float | None = None


class InstanceDriver:
    """Steps one :class:`Server` through the stages, as broadcasts and replies over ``grid``."""

    def __init__(self, grid: Grid, config: SessionConfig, settings: ServerSettings, context: bytes = b"") -> None:
        self.grid = grid
        self.config = config
        self.settings = settings
        self.server = Server(config, context)
        self.node_of: dict[int, int] = {}  # client index -> node id, fixed by its signed advertised keys
        self.stages: dict[str, StageRecord] = {}

    def run(self, nodes: Iterable[int], purpose: str | None = None, opening: Opening = Opening()) -> None:
        """Run all stages; raises :class:`ThresholdError` if the instance must abort (nothing revealed).

        ``purpose``, if given, names the instance to the sites that keep a participation
        log (:class:`~privacy.secagg.ParticipationLog`): each then helps unmask it for one
        survivor set only, across restarts. ``opening`` says how AdvertiseKeys is opened."""
        first: dict[str, Any] = {"config": encode_config(self.config)}
        contents = dict.fromkeys(nodes, first if purpose is None else {**first, "purpose": purpose})
        for stage in Stage:
            downloads = self._stage(stage, contents, opening if stage is Stage.ADVERTISE else Opening())
            contents = {self.node_of[client]: {"message": raw} for client, raw in downloads.items()}

    def _stage(self, stage: Stage, contents: dict[int, dict[str, Any]], opening: Opening) -> dict[int, bytes]:
        record = StageRecord()
        self.stages[stage.label] = record
        _progress(self.settings.out_dir, stage.label, sorted(contents))
        started = time.perf_counter()
        timeout = opening.timeout or self.settings.stage_timeout
        messages = [
            self.grid.create_message(
                RecordDict({RECORD: ConfigRecord(content), **opening.records}),
                opening.message_type,
                node,
                stage.label,
                ttl=timeout,
            )
            for node, content in contents.items()
        ]
        for node, content in contents.items():
            record.sent[node] = sum(map(len, content.values()))
        index_of = {node: client for client, node in self.node_of.items()}
        for reply in self.grid.send_and_receive(messages, timeout=timeout):
            node = reply.metadata.src_node_id
            if reply.has_error():
                record.failed[node] = f"error reply {reply.error.code}: {reply.error.reason}"
                continue
            if RECORD not in reply.content.config_records:  # a site with nothing to aggregate this time
                record.failed[node] = "no secure aggregation reply"
                continue
            answer = reply.content.config_records[RECORD]
            raw = _bytes(answer, "message")
            record.received[node] = len(raw)
            try:
                sender = index_of[node] if stage is not Stage.ADVERTISE else read_header(raw)[0].sender
                if stage is Stage.ADVERTISE and sender in self.node_of:
                    raise SecAggError(f"client {sender} already advertised from node {self.node_of[sender]}")
                self.server.receive(raw, sender)
            except (SecAggError, KeyError) as error:
                record.failed[node] = f"refused: {error}"
                continue
            if stage is Stage.ADVERTISE:
                self.node_of[sender] = node
        record.accepted = tuple(sorted(self.server.inbox))
        try:
            return self.server.close_stage()
        finally:
            record.seconds = time.perf_counter() - started


def wait_for_nodes(grid: Grid, count: int, timeout: float) -> list[int]:
    """The connected nodes, once ``count`` are there; a clear error after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        nodes = sorted(grid.get_node_ids())
        if len(nodes) >= count:
            return nodes
        if time.monotonic() > deadline:
            raise TimeoutError(f"{len(nodes)} of the roster's {count} SuperNodes connected within {timeout:.0f} s")
        time.sleep(1.0)


@server_app.main()
def server_main(grid: Grid, context: Context) -> None:
    settings = ServerSettings.from_run_config(dict(context.run_config))
    settings.out_dir.mkdir(parents=True, exist_ok=True)
    roster = read_roster(settings.roster)
    keys = list(roster.public_keys().values())  # in client-id order
    config = new_session(settings.params, keys, settings.length)
    started = time.perf_counter()
    nodes = wait_for_nodes(grid, len(keys), settings.nodes_timeout)
    waited = time.perf_counter() - started
    driver = InstanceDriver(grid, config, settings)
    result: dict[str, Any] = {"nodes_wait_seconds": waited, "num_clients": len(keys), "length": settings.length}
    try:
        driver.run(nodes)
    except ThresholdError as error:
        result |= {"status": "aborted", "reason": str(error)}
    else:
        output = driver.server.output()
        np.save(settings.out_dir / "sum.npy", config.encoding.decode(output.integer_sum), allow_pickle=False)
        result |= {"status": "completed", "included": list(output.included)}
    result |= {
        "seconds": time.perf_counter() - started,
        "nodes": {str(client): node for client, node in sorted(driver.node_of.items())},
        "stages": {label: record.as_json() for label, record in driver.stages.items()},
    }
    (settings.out_dir / "view.bin").write_bytes(ServerView(tuple(driver.server.view)).to_bytes())
    (settings.out_dir / "result.json").write_text(json.dumps(result, indent=2) + "\n")


def _progress(out_dir: Path, label: str, nodes: list[int]) -> None:
    """One line per opened stage, written before its messages go out (tests and operators follow it)."""
    with (out_dir / "progress.jsonl").open("a") as log:
        log.write(json.dumps({"stage": label, "nodes": nodes, "time": time.time()}) + "\n")


# -- the site -----------------------------------------------------------------------------


@client_app.query("secagg")
def client_answer(message: Message, context: Context) -> Message:
    """Answer one stage with the site's input vector, ``input.npy`` (:mod:`fedskill.deploy.inputs`)."""
    return answer_stage(message, context, lambda site: load_input(site.path))


@dataclass(frozen=True)
class Agreement:
    """What a site of a training run checks an instance against at AdvertiseKeys, by itself:
    the purpose it derives from the round it is in, and the secure aggregation settings of
    its own configuration. Nothing of it is taken from the server."""

    purpose: str
    params: SecAggParams
    context: bytes = b""  # bound into its survivor-list signature: the round's model as it received it


class InstanceRefused(SecAggError):
    """An instance whose purpose or public parameters are not the ones the site agreed to."""


def check_agreed(config: SessionConfig, server_purpose: str, agreement: Agreement) -> None:
    """Refuse an instance the server names otherwise than the site does, or whose threshold,
    graph, degree or encoding differ from what the site's own settings give for its roster."""
    if server_purpose != agreement.purpose:
        raise InstanceRefused(
            f"the server names this instance {server_purpose!r}; this site derives {agreement.purpose!r} "
            "from the round it is in; refusing to take part"
        )
    expected = new_session(agreement.params, config.roster, config.length)
    for name in ("federation_size", "threshold_spec", "graph", "degree", "encoding"):
        sent, agreed = getattr(config, name), getattr(expected, name)
        if sent != agreed:
            raise InstanceRefused(
                f"the instance's {name} is {sent}, not the {agreed} this site's secagg settings give; "
                "refusing to take part"
            )


def check_opening(message: Message, context: Context, agreement: Agreement) -> None:
    """Refuse an instance's opening message (AdvertiseKeys) whose roster is not the site's
    own copy (:func:`client_index`) or that ``agreement`` does not allow
    (:func:`check_agreed`), before the site does anything for it."""
    request = message.content.config_records[RECORD]
    config = decode_config(_bytes(request, "config"))
    site = load_site(Path(str(context.node_config[SITE_DIR_KEY])))
    roster_path = Path(str(context.node_config[ROSTER_KEY]))
    client_index(config, read_roster(roster_path), site, str(roster_path))
    check_agreed(config, str(request.get("purpose", "")), agreement)


def answer_stage(
    message: Message,
    context: Context,
    read_input: Callable[[Site], np.ndarray],
    participation: Callable[[Site], ParticipationLog] | None = None,
    agreement: Agreement | None = None,
) -> Message:
    """Answer one stage with the site's own client, restored from and saved to ``context.state``.

    ``read_input`` reads the site's input vector from its directory. ``participation``, if
    given, opens the site's participation log: before it answers Unmask, the site checks
    (and records) that it helps unmask the instance's purpose for this survivor set only.
    A site with a participation log takes an instance only under an ``agreement``: the
    purpose it derived itself, and its own settings (:func:`check_agreed`).

    The reply holds the protocol's message only: no timing, no clipping count (the site
    keeps those in its own ``SITE_LOG``).
    """
    started = time.perf_counter()
    site = load_site(Path(str(context.node_config[SITE_DIR_KEY])))
    request = message.content.config_records[RECORD]
    if "config" in request:  # AdvertiseKeys is opened by the instance's configuration
        raw_config = _bytes(request, "config")
        config = decode_config(raw_config)
        roster_path = Path(str(context.node_config[ROSTER_KEY]))
        index = client_index(config, read_roster(roster_path), site, str(roster_path))
        purpose = ""
        if participation is not None:
            if agreement is None:
                raise InstanceRefused("a site with a participation log takes an instance only under its own agreement")
            check_opening(message, context, agreement)
            purpose = agreement.purpose
        guard = _guard(site, config, purpose, participation)
        bound = b"" if agreement is None else agreement.context
        data = _input(site, config, read_input)
        client = Client(config, index, site.identity, data, rounding_generator(None, index), guard, bound)
        reply = client.advertise_keys()
    else:  # a later stage: the configuration this site accepted at AdvertiseKeys, and its state since
        saved = context.state.config_records[RECORD]
        raw_config, index, purpose = _bytes(saved, "config"), int(_number(saved, "index")), str(saved["purpose"])
        bound = _bytes(saved, "context")
        config = decode_config(raw_config)
        data = _input(site, config, read_input)
        client = restore_client(
            _bytes(saved, "client"),
            config,
            index,
            site.identity,
            data,
            rounding_generator(None, index),
            _guard(site, config, purpose, participation),
            bound,
        )
        reply = client.handle(_bytes(request, "message"))
    context.state[RECORD] = ConfigRecord(
        {"config": raw_config, "index": index, "purpose": purpose, "context": bound, "client": snapshot_client(client)}
    )
    own_log = {"purpose": purpose, "stage": int(read_header(reply)[0].stage), "seconds": time.perf_counter() - started}
    if client.report is not None:  # it masked its input in this stage: how many coordinates it clipped
        own_log["clip_events"] = client.report.clip_events
    with (site.path / SITE_LOG).open("a") as log:
        log.write(json.dumps(own_log) + "\n")
    return Message(RecordDict({RECORD: ConfigRecord({"message": reply})}), reply_to=message)


def _guard(
    site: Site, config: SessionConfig, purpose: str, participation: Callable[[Site], ParticipationLog] | None
) -> UnmaskGuard | None:
    """The site's participation check for this instance; the roster's order is the client ids'."""
    if participation is None:
        return None
    return UnmaskGuard(participation(site), purpose, tuple(range(len(config.roster))))


def client_index(config: SessionConfig, roster: Roster, site: Site, where: str = "roster") -> int:
    """This site's client index in the instance ``config``, once it is sure the instance is its own.

    The session configuration comes from the server. A server that sent a roster other than
    the one the site checked (``fedskill-secure site check``) could swap in keys of its own
    for other sites and stand in for them, so the site refuses (:class:`RosterError`) a
    configuration whose roster is not exactly ``roster``'s keys in ``roster``'s order, or whose
    federation size, which the thresholds are resolved against, is not ``roster``'s length.
    ``where`` names the site's roster file in the message.
    """
    listed = tuple(entry.public_key for entry in roster.entries)
    if config.roster != listed:
        raise RosterError(
            f"{where}: the instance's roster of {len(config.roster)} keys is not this roster of"
            f" {len(listed)} sites (in client-id order); refusing to take part"
        )
    if config.federation_size != len(listed):
        raise RosterError(
            f"{where}: the instance's federation size is {config.federation_size}, this roster lists"
            f" {len(listed)} sites; refusing to take part"
        )
    return position_of(roster, site.entry, where)


def _input(site: Site, config: SessionConfig, read_input: Callable[[Site], np.ndarray]) -> np.ndarray:
    return check_vector(read_input(site), config.length)


def _number(record: ConfigRecord, key: str) -> float:
    value = record[key]
    if not isinstance(value, int | float):
        raise SecAggError(f"{key!r} in the {RECORD} record is {type(value).__name__}, not a number")
    return value


def _bytes(record: ConfigRecord, key: str) -> bytes:
    value = record[key]
    if not isinstance(value, bytes):
        raise SecAggError(f"{key!r} in the {RECORD} record is {type(value).__name__}, not bytes")
    return value
