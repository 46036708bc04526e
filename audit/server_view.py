"""Reading ``server_view/``: everything the server received, one JSON file per aggregation.

A secure-aggregation instance file holds the raw protocol messages the server received
(base64), which :func:`privacy.secagg.messages.decode` parses:

    {"instance": n, "purpose": "round3/weights", "session": "<hex>",
     "messages": [{"stage": "masked_input", "sender": 2, "type": "MaskedInput",
                   "bytes": "<base64>"}, ...],
     "included": [0, 2], "decoded_sum": [floats] | null}

Bytes the server refused as malformed are kept too, as ``{"stage": null, "sender": null,
"type": "refused", "bytes": ...}``: they are part of what it held.

A plaintext run (``--no-secagg``) writes the uploads themselves instead:

    {"instance": n, "purpose": ..., "plaintext": true,
     "uploads": [{"sender": 0, "vector": [floats]}, ...], "decoded_sum": [floats]}

Loading only checks that the files have this shape; judging them is the checks' job.
A file that cannot be read becomes a :class:`Finding`, so one bad file does not hide the
others.
"""

from __future__ import annotations

import base64
import binascii
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .findings import AuditDataError, Finding
from .schema import SERVER_VIEW_DIR, SERVER_VIEW_GLOB, server_view_file


@dataclass(frozen=True)
class ViewMessage:
    """One message as the server received it, with the labels the run wrote beside it."""

    index: int  # position in the file's "messages" list
    stage: str | None  # None when the server refused the bytes as malformed ("type": "refused")
    sender: int | None
    type_name: str
    raw: bytes


@dataclass(frozen=True, eq=False)
class PlaintextUpload:
    index: int  # position in the file's "uploads" list
    sender: int
    vector: np.ndarray  # float64


@dataclass(frozen=True, eq=False)
class InstanceView:
    file: str  # relative to the run directory, e.g. "server_view/000003.json" (load_server_view's prefix first)
    instance: int
    purpose: str
    session: str | None  # hex; None in a plaintext file
    plaintext: bool
    messages: tuple[ViewMessage, ...]
    uploads: tuple[PlaintextUpload, ...]
    included: tuple[int, ...]
    decoded_sum: np.ndarray | None  # float64

    def item(self, name: str, index: int) -> str:
        """A location inside this file, e.g. ``server_view/000003.json: messages[4]``."""
        return f"{self.file}: {name}[{index}]"


@dataclass(frozen=True)
class ServerViewFiles:
    instances: tuple[InstanceView, ...]  # in file-name order
    problems: tuple[Finding, ...]  # files that could not be read

    def by_file(self) -> dict[str, InstanceView]:
        return {view.file: view for view in self.instances}


def load_server_view(run_dir: Path, prefix: str = "") -> ServerViewFiles:
    """Every file of ``run_dir/server_view``; ``prefix`` starts each file's name as findings
    give it (``InstanceView.file``): the directory, when an audit reads two."""
    instances, problems = [], []
    for path in sorted((run_dir / SERVER_VIEW_DIR).glob(SERVER_VIEW_GLOB)):
        relative = prefix + server_view_file(path.name)
        try:
            instances.append(_parse_instance(relative, json.loads(path.read_bytes())))
        except json.JSONDecodeError as err:
            problems.append(Finding(relative, f"not valid JSON ({err.msg}, line {err.lineno})"))
        except UnicodeDecodeError:  # json.loads reads bytes as UTF-8 text; these are not
            problems.append(Finding(relative, "not valid JSON (not UTF-8 text)"))
        except AuditDataError as err:
            problems.append(err.finding)
    return ServerViewFiles(tuple(instances), tuple(problems))


def _parse_instance(file: str, data: Any) -> InstanceView:
    if not isinstance(data, dict):
        raise AuditDataError(Finding(file, "not a JSON object"))
    plaintext = data.get("plaintext") is True
    return InstanceView(
        file=file,
        instance=_require(data, "instance", int, file),
        purpose=_require(data, "purpose", str, file),
        session=None if plaintext else _require(data, "session", str, file),
        plaintext=plaintext,
        messages=()
        if plaintext
        else tuple(
            _parse_message(f"{file}: messages[{i}]", i, item)
            for i, item in enumerate(_require(data, "messages", list, file))
        ),
        uploads=tuple(
            _parse_upload(f"{file}: uploads[{i}]", i, item)
            for i, item in enumerate(_require(data, "uploads", list, file) if plaintext else [])
        ),
        included=tuple(data.get("included") or ()),
        decoded_sum=_optional_vector(data.get("decoded_sum"), f"{file}: decoded_sum"),
    )


def _parse_message(where: str, index: int, item: Any) -> ViewMessage:
    if not isinstance(item, dict):
        raise AuditDataError(Finding(where, "not a JSON object"))
    try:
        raw = base64.b64decode(_require(item, "bytes", str, where), validate=True)
    except binascii.Error:
        raise AuditDataError(Finding(where, "bytes is not valid base64")) from None
    return ViewMessage(
        index=index,
        stage=_require(item, "stage", str, where, nullable=True),
        sender=_require(item, "sender", int, where, nullable=True),
        type_name=_require(item, "type", str, where),
        raw=raw,
    )


def _parse_upload(where: str, index: int, item: Any) -> PlaintextUpload:
    if not isinstance(item, dict):
        raise AuditDataError(Finding(where, "not a JSON object"))
    sender = _require(item, "sender", int, where)
    return PlaintextUpload(index, sender, _vector(_require(item, "vector", list, where), where))


def _optional_vector(values: Any, where: str) -> np.ndarray | None:
    return None if values is None else _vector(values, where)


def _vector(values: Any, where: str) -> np.ndarray:
    try:
        return np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise AuditDataError(Finding(where, "not a list of numbers")) from None


def _require(data: dict, name: str, kind: type, where: str, nullable: bool = False) -> Any:
    value = data.get(name)
    if value is None and nullable:
        return None
    # bool is an int subclass in Python; a sender of `true` is a malformed file, not client 1.
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise AuditDataError(Finding(where, f"field {name!r} is missing or not a {kind.__name__}"))
    return value
