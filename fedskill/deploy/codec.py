"""The round core's messages as Flower records, and back: arrays as ``.npy`` bytes (never
pickle), the configuration as YAML. The only thing besides the secure aggregation
protocol's own bytes that crosses the network.

Every message of a training run carries, in its ``train`` ConfigRecord, the round's
``RoundBroadcast`` and the configuration; the train and finish messages also carry the
previous round's ``RoundOutcome`` to commit, and every message that opens an aggregation
instance its ``UploadRequest``.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import yaml
from flwr.app import ConfigRecord

from fedskill.config import Config, config_from_dict, config_to_dict
from fedskill.rounds.messages import RoundBroadcast, RoundOutcome, Upload, UploadRequest
from privacy.clustering import DiagonalGaussianMixture

TRAIN_RECORD = "train"  # the ConfigRecord of the round's messages
ROUND_FILES = "round-files"  # the ConfigRecord in a site's context.state naming its files of the round


class MessageError(ValueError):
    """A message whose content is not what the round core's messages encode to."""


def array_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array, dtype=np.float64), allow_pickle=False)
    return buffer.getvalue()


def bytes_array(raw: Any) -> np.ndarray:
    if not isinstance(raw, bytes):
        raise MessageError(f"expected an array as .npy bytes, got {type(raw).__name__}")
    return np.load(io.BytesIO(raw), allow_pickle=False)


def _integer(record: ConfigRecord, key: str) -> int:
    value = record.get(key)
    if not isinstance(value, int) or isinstance(value, bool):
        raise MessageError(f"{key!r} is {type(value).__name__}, not an integer")
    return value


def _optional_array(record: ConfigRecord, key: str) -> np.ndarray | None:
    return bytes_array(record[key]) if key in record else None


def _mixture(record: ConfigRecord, prefix: str) -> DiagonalGaussianMixture | None:
    if f"{prefix}-means" not in record:
        return None
    return DiagonalGaussianMixture(
        weights=bytes_array(record[f"{prefix}-weights"]),
        means=bytes_array(record[f"{prefix}-means"]),
        variances=bytes_array(record[f"{prefix}-variances"]),
    )


def _put_mixture(content: dict[str, Any], prefix: str, mixture: DiagonalGaussianMixture) -> None:
    for name in ("weights", "means", "variances"):
        content[f"{prefix}-{name}"] = array_bytes(getattr(mixture, name))


def encode_config(config: Config) -> str:
    return yaml.safe_dump(config_to_dict(config), sort_keys=False)


def decode_config(record: ConfigRecord) -> Config:
    return config_from_dict(yaml.safe_load(str(record["config"])), "the server's configuration")


def encode_broadcast(broadcast: RoundBroadcast, config: Config) -> dict[str, Any]:
    content: dict[str, Any] = {
        "config": encode_config(config),
        "round": broadcast.round_index,
        "shared": array_bytes(broadcast.shared),
    }
    if broadcast.centroids is not None:
        content["centroids"] = array_bytes(broadcast.centroids)
    return content


def decode_broadcast(record: ConfigRecord) -> RoundBroadcast:
    return RoundBroadcast(
        _integer(record, "round"), bytes_array(record["shared"]), _optional_array(record, "centroids")
    )


def encode_request(request: UploadRequest) -> dict[str, Any]:
    content: dict[str, Any] = {
        "request-round": request.round_index,
        "request-kind": request.kind.value,
        "request-iteration": request.iteration,
    }
    if request.centroids is not None:
        content["request-centroids"] = array_bytes(request.centroids)
    if request.mixture is not None:
        _put_mixture(content, "request-mixture", request.mixture)
    return content


def decode_request(record: ConfigRecord) -> UploadRequest:
    try:
        kind = Upload(str(record["request-kind"]))
    except ValueError:
        raise MessageError(f"unknown upload kind {record['request-kind']!r}") from None
    return UploadRequest(
        round_index=_integer(record, "request-round"),
        kind=kind,
        iteration=_integer(record, "request-iteration"),
        centroids=_optional_array(record, "request-centroids"),
        mixture=_mixture(record, "request-mixture"),
    )


def encode_commit(round_index: int, outcome: RoundOutcome | None) -> dict[str, Any]:
    """Round ``round_index``'s outcome to commit (None: it was skipped); the W^g after it
    is the message's own broadcast."""
    content: dict[str, Any] = {"commit-round": round_index, "committed": outcome is not None}
    if outcome is None:
        return content
    content |= {
        "included": list(outcome.included),
        "broadcast-prototypes": outcome.broadcast_prototypes,
        "clustering-iterations": outcome.clustering_iterations,
    }
    if isinstance(outcome.match_to, DiagonalGaussianMixture):
        _put_mixture(content, "match-mixture", outcome.match_to)
    elif outcome.match_to is not None:
        content["match-centroids"] = array_bytes(outcome.match_to)
    return content


def decode_commit(record: ConfigRecord) -> tuple[int, RoundOutcome | None] | None:
    """(the round to commit, its outcome or None if skipped); None: nothing to commit."""
    if "commit-round" not in record:
        return None
    round_index = _integer(record, "commit-round")
    if not record["committed"]:
        return round_index, None
    broadcast = decode_broadcast(record)
    match_to = _mixture(record, "match-mixture")
    outcome = RoundOutcome(
        shared=broadcast.shared,
        centroids=broadcast.centroids,
        included=tuple(int(i) for i in record["included"]),  # type: ignore[union-attr]
        match_to=match_to if match_to is not None else _optional_array(record, "match-centroids"),
        broadcast_prototypes=bool(record["broadcast-prototypes"]),
        clustering_iterations=_integer(record, "clustering-iterations"),
    )
    return round_index, outcome
