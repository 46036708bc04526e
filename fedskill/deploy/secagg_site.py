"""A site's side of one secure aggregation instance on Flower's deployment runtime.

Each site's ClientApp answers every stage with its own :class:`privacy.secagg.Client`,
restored from and saved to the node's ``context.state``, which stays at the site. Before
it takes part in an instance a site checks, by itself, that the instance is its own: the
roster is its own copy (:func:`client_index`), and, in a training run, the purpose and the
public parameters are what it agreed to (:class:`Agreement`, :func:`check_opening`). Its
replies hold the protocol's messages only; its timings and clipping counts stay in its own
log (``SITE_LOG``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from flwr.app import ConfigRecord, Context, Message, RecordDict

from privacy.secagg import ParticipationLog, SecAggError, SecAggParams
from privacy.secagg.client import Client
from privacy.secagg.config import SessionConfig
from privacy.secagg.encoding import check_vector
from privacy.secagg.participation import UnmaskGuard
from privacy.secagg.simulation import new_session, rounding_generator
from privacy.secagg.snapshot import decode_config, restore_client, snapshot_client
from privacy.secagg.wire import read_header

from .roster import Roster, RosterError, position_of, read_roster
from .site_identity import Site, load_site

RECORD = "secagg"  # the ConfigRecord carrying the protocol's bytes, in messages and in context.state
SITE_DIR_KEY = "site-dir"  # the SuperNode's --node-config key naming its site directory
ROSTER_KEY = "roster"  # and the one naming the site's own copy of the roster (checked with `site check`)
SITE_LOG = "secagg_stages.jsonl"  # in a site's directory: its seconds and clipping counts per stage, never sent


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
    config = decode_config(record_bytes(request, "config"))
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
        raw_config = record_bytes(request, "config")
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
        raw_config, index, purpose = (
            record_bytes(saved, "config"),
            int(record_number(saved, "index")),
            str(saved["purpose"]),
        )
        bound = record_bytes(saved, "context")
        config = decode_config(raw_config)
        data = _input(site, config, read_input)
        client = restore_client(
            record_bytes(saved, "client"),
            config,
            index,
            site.identity,
            data,
            rounding_generator(None, index),
            _guard(site, config, purpose, participation),
            bound,
        )
        reply = client.handle(record_bytes(request, "message"))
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


def record_number(record: ConfigRecord, key: str) -> float:
    value = record[key]
    if not isinstance(value, int | float):
        raise SecAggError(f"{key!r} in the {RECORD} record is {type(value).__name__}, not a number")
    return value


def record_bytes(record: ConfigRecord, key: str) -> bytes:
    value = record[key]
    if not isinstance(value, bytes):
        raise SecAggError(f"{key!r} in the {RECORD} record is {type(value).__name__}, not bytes")
    return value
