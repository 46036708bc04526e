"""What a run writes for its audit: the privacy ledger and everything the server received.

The ledger gets one typed record per event (``audit.schema``); ``server_view/`` gets one
file per aggregation instance, holding every message the server received (raw protocol
bytes, base64) and the decoded sum; each client's directory gets its private projection
outputs, never read by the server. The layout: ``docs/audit.md``.

The server view is the *entire* view: the audit checks from it alone that no individual
upload was ever held unmasked and that no projected prototype ever reached the server.
"""

from __future__ import annotations

import base64
import importlib.metadata
import json
import subprocess
from pathlib import Path
from typing import Any, Iterable, Mapping, Protocol

import numpy as np

from audit.ledger import PrivacyLedger
from audit.schema import (
    CLIENTS_DIR,
    LEDGER_FILE,
    PROJECTION_FILE,
    SERVER_VIEW_DIR,
    SERVER_VIEW_GLOB,
    PlaintextInstanceRecord,
    ProjectionRecord,
    SecAggInstanceRecord,
    client_file,
    server_view_name,
)
from fedskill.projection import Projection
from privacy.aggregation import AggregateResult
from privacy.secagg import SecAggError
from privacy.secagg.encoding import FixedPoint
from privacy.secagg.graph import Graph
from privacy.secagg.messages import decode

DISTRIBUTION = "fedskill-secure"


def software_version() -> str | None:
    """The installed distribution's version, or None when the code runs uninstalled."""
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        return None


def git_commit() -> str | None:
    """HEAD of the git checkout this package was imported from, or None when it was not
    imported from one (an installed copy, or no git)."""
    source_root = Path(__file__).resolve().parent.parent
    try:
        # An installed copy may sit inside some other repository (a venv in a checkout):
        # only a checkout whose top level holds this package describes the code that ran.
        top, head = subprocess.run(
            ["git", "rev-parse", "--show-toplevel", "HEAD"],
            cwd=source_root,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.split()
    except (OSError, subprocess.SubprocessError, ValueError):
        return None
    return head if Path(top).resolve() == source_root else None


class SecureInstance(Protocol):
    """What the server's record of a completed secure aggregation instance reads: a
    ``SimulationResult`` in the simulation, the server's own account in a deployment
    (``fedskill.deploy.train_app``)."""

    @property
    def sum(self) -> np.ndarray: ...
    @property
    def included(self) -> tuple[int, ...]: ...  # protocol indices
    @property
    def clip_events(self) -> tuple[int, ...]: ...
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


class RunRecorder:
    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self.ledger = PrivacyLedger(run_dir / LEDGER_FILE)
        self.view_dir = run_dir / SERVER_VIEW_DIR
        self.view_dir.mkdir(exist_ok=True)
        self.round = -1  # the index of the round in progress, from 0 as train.py counts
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
                clip_events=int(sum(result.clip_events)),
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

    def client_dir(self, client: int) -> Path:
        directory = self.run_dir / CLIENTS_DIR / str(client)
        directory.mkdir(parents=True, exist_ok=True)
        return directory

    def projection(self, client: int, projection: Projection, after_round: int) -> None:
        """The ledger entry of a projection written to the client's own directory
        (``write_projection``); only its size goes into the ledger. ``after_round``: the
        last round's number (from 1)."""
        self.ledger.append_record(
            ProjectionRecord(
                client=client,
                n_prototypes=len(projection.prototypes),
                after_round=after_round,
                file=client_file(client, PROJECTION_FILE),
            )
        )


def write_projection(directory: Path, projection: Projection, windows: np.ndarray) -> None:
    """``PROJECTION_FILE`` in a client's own directory: its projected prototypes and the
    training segments they were projected onto."""
    np.savez(
        directory / PROJECTION_FILE,
        prototypes=projection.prototypes,
        segment_index=projection.segment_index,
        segment_windows=windows,
        representations=projection.prototypes,
    )
