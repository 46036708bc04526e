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
  in an instance whose roster is exactly that one. The site's side, its checks included,
  is :mod:`fedskill.deploy.secagg_site`.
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
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from flwr.app import ConfigRecord, Context, Message, RecordDict
from flwr.clientapp import ClientApp
from flwr.serverapp import Grid, ServerApp

from privacy.secagg import SecAggError, SecAggParams, ServerView, ThresholdError
from privacy.secagg.config import SessionConfig
from privacy.secagg.constants import Stage
from privacy.secagg.errors import ConfigurationError
from privacy.secagg.server import Server
from privacy.secagg.simulation import new_session
from privacy.secagg.snapshot import encode_config
from privacy.secagg.wire import read_header

from .inputs import load_input
from .roster import read_roster
from .secagg_site import RECORD, answer_stage, record_bytes

ACTION = "query.secagg"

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
            length=int(run_config_positive(run_config, "length")),
            **shared_run_config(run_config),
            params=SecAggParams(
                threshold=_threshold(run_config["threshold"]),
                graph=str(run_config["graph"]),
                clip=float(run_config["clip"]),
                bits=int(run_config["bits"]),
            ),
        )


def shared_run_config(run_config: dict[str, Any]) -> dict[str, Any]:
    """The settings every ServerApp of this package reads alike: the roster and two timeouts."""
    return {
        "roster": run_config_path(run_config, "roster"),
        "stage_timeout": run_config_positive(run_config, "stage-timeout"),
        "nodes_timeout": run_config_positive(run_config, "nodes-timeout"),
    }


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
            raw = record_bytes(answer, "message")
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
