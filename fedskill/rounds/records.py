"""What the server writes for the audit, and the record that opens every party's ledger.

The ledger gets one typed record per event (``audit.schema``); ``server_view/`` gets one
file per aggregation instance, holding every message the server received (raw protocol
bytes, base64) and the decoded sum. A site's own records are written by the site
(``fedskill.rounds.site``). The layout: ``docs/audit.md``.

The server view is the *entire* view: the audit checks from it alone that no individual
upload was ever held unmasked and that no projected prototype ever reached the server.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any, Iterable, Mapping, Protocol, Sequence

import numpy as np

from audit.ledger import PrivacyLedger, read_entries
from audit.schema import (
    LEDGER_FILE,
    SERVER_VIEW_DIR,
    SERVER_VIEW_GLOB,
    ExplanationRecord,
    PlaintextInstanceRecord,
    RunStartRecord,
    SecAggInstanceRecord,
    server_view_name,
)
from fedskill.config import Config, config_to_dict
from fedskill.config.dp_plan import public_units, run_delta
from fedskill.evaluation import summarize_metrics
from fedskill.provenance import git_commit, software_version
from privacy.aggregation import AggregateResult
from privacy.dp.record import adjacency
from privacy.secagg import SecAggError
from privacy.secagg.encoding import FixedPoint
from privacy.secagg.graph import Graph
from privacy.secagg.messages import decode


class SecureInstance(Protocol):
    """What the server's record of a completed secure aggregation instance reads: a
    ``SimulationResult`` in the simulation, the server's own account in a deployment
    (``fedskill.deploy.training``)."""

    @property
    def sum(self) -> np.ndarray: ...
    @property
    def included(self) -> tuple[int, ...]: ...  # protocol indices
    @property
    def clip_events(self) -> tuple[int, ...] | None: ...  # None: counted at the sites only
    @property
    def server_view(self) -> Iterable[bytes]: ...
    @property
    def session_id(self) -> bytes: ...
    @property
    def encoding(self) -> FixedPoint: ...
    @property
    def threshold(self) -> int: ...
    @property
    def graph(self) -> Graph: ...
    @property
    def responded(self) -> Mapping[str, tuple[int, ...]]: ...


def privacy_declaration(config: Config) -> dict:
    """run_start's privacy block: what a DP run claims and what it takes as public, or
    explicit nulls for a non-private one. Every value comes from the configuration."""
    dp = config.dp
    if dp.epsilon is None:
        return dict.fromkeys(("unit", "adjacency", "target_epsilon", "delta", "accountant", "public_units"))
    return {
        "unit": dp.privacy_unit,
        "adjacency": adjacency(dp.privacy_unit),
        "target_epsilon": dp.epsilon,
        "delta": run_delta(config),
        "accountant": f"opacus.{dp.accountant}",
        "public_units": public_units(config),  # each site's declared size: FedAvg weight, Poisson rate, step plan
    }


def open_ledger(ledger: PrivacyLedger, config: Config) -> None:
    """The run_start record that opens a party's ledger, once (a resumed party's ledger is open)."""
    if any(read_entries(ledger.path)):
        return
    ledger.append_record(
        RunStartRecord(
            config=config_to_dict(config),
            secagg=config.secagg.enabled,
            privacy=privacy_declaration(config),
            software_version=software_version(),
            git_commit=git_commit(),
        )
    )


class ServerRecords:
    """The server's ledger entries for its aggregation instances, and its view."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self.ledger = PrivacyLedger(run_dir / LEDGER_FILE)
        self.view_dir = run_dir / SERVER_VIEW_DIR
        self.view_dir.mkdir(exist_ok=True)
        self.round = -1  # the index of the round in progress, from 0
        self._instance = len(list(self.view_dir.glob(SERVER_VIEW_GLOB)))

    @property
    def round_number(self) -> int:
        """The round in progress as records number it, from 1."""
        return self.round + 1

    def _write_view(self, view: dict[str, Any]) -> str:
        name = server_view_name(self._instance)
        (self.view_dir / name).write_text(json.dumps({"instance": self._instance, **view}))
        self._instance += 1
        return name

    def secure_instance(self, purpose: str, ids: tuple[int, ...], result: SecureInstance) -> None:
        """``SecureAggregator``'s on_instance hook (or a deployed server's record of its own
        instance): protocol indices are mapped back to ids."""
        messages = []
        for raw in result.server_view:
            entry: dict[str, Any] = {
                "stage": None,
                "sender": None,
                "type": "refused",
                "bytes": base64.b64encode(raw).decode(),
            }
            try:
                message = decode(raw)
            except SecAggError:  # the server refused it as malformed; it is still in its view
                messages.append(entry)
                continue
            sender = ids[message.sender] if 0 <= message.sender < len(ids) else message.sender
            messages.append(
                {**entry, "stage": message.STAGE.name.lower(), "sender": sender, "type": type(message).__name__}
            )
        included = [ids[i] for i in result.included]
        name = self._write_view(
            {
                "purpose": purpose,
                "session": result.session_id.hex(),
                "messages": messages,
                "included": included,
                "decoded_sum": result.sum.tolist(),
            }
        )
        responded = {stage: [ids[i] for i in members] for stage, members in result.responded.items()}
        self.ledger.append_record(
            SecAggInstanceRecord(
                round=self.round_number,
                purpose=purpose,
                session=result.session_id.hex(),
                participants=responded,
                dropouts={stage: sorted(set(ids) - set(members)) for stage, members in responded.items()},
                threshold=result.threshold,
                graph="complete" if result.graph.complete else "sparse",
                bits=result.encoding.bits,
                clip=result.encoding.clip,
                frac_bits=result.encoding.frac_bits,
                clip_events=None if result.clip_events is None else int(sum(result.clip_events)),
                included=included,
                completed=True,
                error=None,
                server_view=name,
            )
        )

    def plaintext_instance(self, purpose: str, inputs: Mapping[int, np.ndarray], result: AggregateResult) -> None:
        name = self._write_view(
            {
                "purpose": purpose,
                "plaintext": True,
                "uploads": [{"sender": c, "vector": np.asarray(inputs[c]).tolist()} for c in sorted(inputs)],
                "decoded_sum": result.sum.tolist(),
            }
        )
        self.ledger.append_record(
            PlaintextInstanceRecord(
                round=self.round_number, purpose=purpose, included=list(result.included), server_view=name
            )
        )


def write_run_metrics(path: Path, rows: Mapping[str, dict], references: Sequence[Mapping[str, dict]]) -> dict:
    """The run's ``metrics.json`` from every site's row (``FederationSite.finish``, by
    client id) and each site's reference scores: their average Global and Local, the
    references, and each DP site's epsilon and delta; the same in every engine."""
    privacy = {client: row["privacy"] for client, row in rows.items() if "privacy" in row}
    models = {client: {key: value for key, value in row.items() if key != "privacy"} for client, row in rows.items()}
    metrics = summarize_metrics(models, references)
    if privacy:
        metrics["privacy"] = privacy
    path.write_text(json.dumps(metrics, indent=2))
    return metrics


def record_explanation(
    ledger: PrivacyLedger, *, client: int, trajectory: int | None, parts: list[str], fmt: str, file: str, output: str
) -> None:
    """The ledger entry of a site's explanation (``fedskill-secure explain``), read from its finished run.
    ``trajectory``: the id the user gave, None when the default rule chose one from the data."""
    ledger.append_record(
        ExplanationRecord(client=client, trajectory=trajectory, parts=parts, format=fmt, file=file, output=output)
    )
