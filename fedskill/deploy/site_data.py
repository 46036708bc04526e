"""A site's training data in its own directory, pickle-free: its trajectories and the data's public metadata.

``trajectories.npz`` (:data:`TRAJECTORIES_FILE`) holds the site's training, validation
and test trajectories, each part as flat arrays (``np.savez``; read back with
``allow_pickle=False``, so the file is data, never code): ``<part>_states`` (all steps,
float32), ``<part>_actions`` (int64), ``<part>_lengths``, ``<part>_ids``, and
``<part>_style``, ``<part>_outcome``, ``<part>_site`` (int64, -1 for none).
``metadata.json`` (:data:`METADATA_FILE`) is the source's :class:`SourceMetadata`, which
is public: the same for every site and every seed.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from fedskill.data.types import SourceMetadata, Trajectory

TRAJECTORIES_FILE = "trajectories.npz"
METADATA_FILE = "metadata.json"
PARTS = ("train", "validation", "test")
_NONE = -1  # an optional integer field (style, outcome, site) that is None

SiteParts = tuple[list[Trajectory], list[Trajectory], list[Trajectory]]  # training, validation, test


def _optional(value: int | None) -> int:
    return _NONE if value is None else value


def _arrays(part: str, trajectories: list[Trajectory], n_features: int) -> dict[str, np.ndarray]:
    def column(name: str) -> np.ndarray:
        return np.array([_optional(getattr(t, name)) for t in trajectories], dtype=np.int64)

    return {
        f"{part}_states": (
            np.concatenate([t.states for t in trajectories]).astype(np.float32, copy=False)
            if trajectories
            else np.zeros((0, n_features), np.float32)
        ),
        f"{part}_actions": np.concatenate([t.actions for t in trajectories]).astype(np.int64, copy=False)
        if trajectories
        else np.zeros(0, np.int64),
        f"{part}_lengths": np.array([len(t) for t in trajectories], dtype=np.int64),
        f"{part}_ids": np.array([t.id for t in trajectories], dtype=np.int64),
        **{f"{part}_{name}": column(name) for name in ("style", "outcome", "site")},
    }


def write_site_data(site_dir: Path, parts: SiteParts, metadata: SourceMetadata) -> Path:
    """Write the site's parts and the metadata into ``site_dir``; returns the trajectories file."""
    arrays: dict[str, np.ndarray] = {}
    for part, trajectories in zip(PARTS, parts):
        arrays |= _arrays(part, trajectories, metadata.n_features)
    path = site_dir / TRAJECTORIES_FILE
    np.savez(path, **arrays)  # type: ignore[arg-type]  # numpy's stub types the keyword arrays loosely
    (site_dir / METADATA_FILE).write_text(json.dumps(asdict(metadata), indent=2) + "\n")
    return path


def _trajectories(arrays: np.lib.npyio.NpzFile, part: str) -> list[Trajectory]:
    lengths = arrays[f"{part}_lengths"]
    states = np.split(arrays[f"{part}_states"], np.cumsum(lengths)[:-1]) if len(lengths) else []
    actions = np.split(arrays[f"{part}_actions"], np.cumsum(lengths)[:-1]) if len(lengths) else []

    def optional(name: str, i: int) -> int | None:
        value = int(arrays[f"{part}_{name}"][i])
        return None if value == _NONE else value

    return [
        Trajectory(
            id=int(arrays[f"{part}_ids"][i]),
            states=states[i],
            actions=actions[i],
            style=optional("style", i),
            outcome=optional("outcome", i),
            site=optional("site", i),
        )
        for i in range(len(lengths))
    ]


def read_site_data(site_dir: Path) -> tuple[SiteParts, SourceMetadata]:
    """The site's parts and the data's metadata, as :func:`write_site_data` wrote them."""
    with np.load(site_dir / TRAJECTORIES_FILE, allow_pickle=False) as arrays:
        train, validation, test = (_trajectories(arrays, part) for part in PARTS)
    stored = json.loads((site_dir / METADATA_FILE).read_text())
    metadata = SourceMetadata(
        **{**stored, "feature_names": tuple(stored["feature_names"]), "action_names": tuple(stored["action_names"])}
    )
    return (train, validation, test), metadata
