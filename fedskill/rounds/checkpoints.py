"""Checkpoints: the server's (W^g, P^g) in ``checkpoints/`` of its directory, and each
site's (its prototypes) in its own; ``weights_only`` torch files, never pickle.

A DP site's accountant has its own file, written as soon as its steps are taken
(``fedskill.rounds.site``). A checkpoint is written whole or not at all (a temporary file
renamed into place), and a resume reads the newest one that is intact and fits the run.
"""

from __future__ import annotations

import os
import pickle
import sys
import zipfile
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np
import torch
from tqdm import tqdm

from audit.ledger import read_entries
from audit.schema import (
    CHECKPOINT_GLOB,
    CHECKPOINTS_DIR,
    DAMAGED_SUFFIX,
    LEDGER_FILE,
    LedgerKind,
    checkpoint_name,
    site_checkpoint_file,
)
from fedskill.local_update import SiteData
from fedskill.rounds.server_state import ServerState


class CheckpointError(ValueError):
    """Checkpoints a run cannot resume from; the CLI reports it and exits with code 2."""


# The server's checkpoint holds the server's state only; each site's, in its own directory,
# its prototypes (a model kind without prototypes gives a site nothing to checkpoint). A
# DP site's accountant has its own file, written as soon as its steps are taken.
SITE_PROTOTYPES = "prototypes"
# Run directories from before the split held every site's prototypes in the server's file.
LEGACY_CLIENT_PROTOTYPES = "client_prototypes"


def _server_state(server: ServerState) -> dict[str, np.ndarray]:
    """The server's part of a checkpoint: W^g, and its centroids for a model with prototypes."""
    return {"shared": server.shared, **({} if server.centroids is None else {"centroids": server.centroids})}


def _save_tensors(final: Path, state: dict[str, torch.Tensor]) -> None:
    final.parent.mkdir(parents=True, exist_ok=True)
    partial = final.with_suffix(".tmp")
    torch.save(state, partial)
    os.replace(partial, final)  # a crash mid-write never leaves a truncated checkpoint


def save_site_checkpoint(path: Path, rounds_done: int, prototypes: np.ndarray) -> None:
    """A site's own checkpoint: its prototypes after ``rounds_done`` rounds."""
    _save_tensors(path, {"rounds_done": torch.tensor(rounds_done), SITE_PROTOTYPES: torch.from_numpy(prototypes)})


def save_server_checkpoint(run_dir: Path, server: ServerState) -> None:
    """The server's checkpoint, ``checkpoints/round_NNNN.pt``: its rounds, W^g and P^g."""
    rounds = server.rounds_done
    tensors = {name: torch.from_numpy(array) for name, array in _server_state(server).items()}
    _save_tensors(run_dir / CHECKPOINTS_DIR / checkpoint_name(rounds), {"rounds_done": torch.tensor(rounds), **tensors})


# What torch.load raises on a truncated, overwritten or foreign file (weights_only=True).
_CHECKPOINT_READ_ERRORS = (
    OSError,
    EOFError,
    RuntimeError,
    KeyError,
    ValueError,
    pickle.UnpicklingError,
    zipfile.BadZipFile,
)


class DamagedCheckpoint(Exception):
    """A checkpoint that cannot be read, or whose tensors do not fit the run's federation."""


Layout = dict[str, tuple[tuple[int, ...], torch.dtype]]  # tensor name -> (shape, dtype)


def _server_layout(server: ServerState) -> Layout:
    """Every tensor ``save_server_checkpoint`` writes into the server's checkpoint."""
    arrays = _server_state(server)
    return {"rounds_done": ((), torch.int64), **{name: (a.shape, torch.float64) for name, a in arrays.items()}}


def _site_layout(prototype_shape: tuple[int, ...]) -> Layout:
    return {"rounds_done": ((), torch.int64), SITE_PROTOTYPES: (prototype_shape, torch.float64)}


def _prototype_shape(clients: Sequence[SiteData]) -> tuple[int, ...] | None:
    """(k, h), every site's; None for a model kind without prototypes."""
    prototypes = clients[0].prototypes
    return None if prototypes is None else prototypes.shape


def read_checkpoint(path: Path, layout: Layout) -> dict[str, torch.Tensor]:
    """The checkpoint's tensors, or :class:`DamagedCheckpoint` saying what is wrong with it."""
    try:
        state = torch.load(path, weights_only=True)
    except _CHECKPOINT_READ_ERRORS as err:
        # torch's messages run to paragraphs; their first sentence says what failed.
        detail = str(err).strip().split("\n")[0].split(". ")[0]
        raise DamagedCheckpoint(f"unreadable: {type(err).__name__}" + (f": {detail}" if detail else "")) from None
    if not isinstance(state, dict):
        raise DamagedCheckpoint(f"holds a {type(state).__name__}, not the named tensors of a checkpoint")
    for name, (shape, dtype) in layout.items():
        tensor = state.get(name)
        if not isinstance(tensor, torch.Tensor):
            raise DamagedCheckpoint(f"has no {name} tensor")
        if (tuple(tensor.shape), tensor.dtype) != (shape, dtype):
            raise DamagedCheckpoint(
                f"its {name} is {tensor.dtype} of shape {tuple(tensor.shape)}; this run needs {dtype} of shape {shape}"
            )
    if path.name != checkpoint_name(int(state["rounds_done"])):
        raise DamagedCheckpoint(f"holds the state after {int(state['rounds_done'])} rounds, not what its name says")
    return state


def restore_server(run_dir: Path, server: ServerState) -> None:
    """Load the server's newest checkpoint in ``run_dir`` into ``server`` (none: it stays at
    round 0); :class:`DamagedCheckpoint` if it cannot be used. The server's own state only:
    a deployment's sites restore theirs from their own checkpoints."""
    newest = sorted((run_dir / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB))
    if not newest:
        return
    state = read_checkpoint(newest[-1], _server_layout(server))
    server.rounds_done, server.shared = int(state["rounds_done"]), state["shared"].numpy()
    if server.centroids is not None:
        server.centroids = state["centroids"].numpy()


def read_site_checkpoint(path: Path, prototype_shape: tuple[int, ...]) -> np.ndarray:
    """A site's prototypes from its checkpoint ``path`` (:class:`DamagedCheckpoint` if it cannot be used)."""
    return read_checkpoint(path, _site_layout(prototype_shape))[SITE_PROTOTYPES].numpy()


def _sites_prototypes(
    run_dir: Path,
    clients: Sequence[SiteData],
    shape: tuple[int, ...],
    server_path: Path,
    server_state: dict[str, torch.Tensor],
) -> list[np.ndarray] | tuple[Path, str]:
    """Every site's prototypes from its checkpoint of the server checkpoint's round, or the
    first problem: (the file to set aside, what is wrong). A missing site checkpoint makes
    the server's incomplete, so the server's is the one set aside. A run directory from
    before the per-site checkpoints has them all in the server's file."""
    if LEGACY_CLIENT_PROTOTYPES in server_state:
        legacy = server_state[LEGACY_CLIENT_PROTOTYPES]
        expected = (len(clients), *shape)
        if (tuple(legacy.shape), legacy.dtype) != (expected, torch.float64):
            return server_path, f"its {LEGACY_CLIENT_PROTOTYPES} is {legacy.dtype} of shape {tuple(legacy.shape)}"
        return list(legacy.numpy())
    prototypes = []
    for client in clients:
        relative = site_checkpoint_file(client.id, int(server_state["rounds_done"]))
        path = run_dir / relative
        if not path.is_file():
            return server_path, f"client {client.id}'s checkpoint {relative} is missing"
        try:
            prototypes.append(read_checkpoint(path, _site_layout(shape))[SITE_PROTOTYPES].numpy())
        except DamagedCheckpoint as err:
            return path, str(err)
    return prototypes


class Checkpointed(Protocol):
    """A simulated run's parties: the server's state and every site's client."""

    server: ServerState
    clients: list[SiteData]


def load_latest_checkpoint(run_dir: Path, federation: Checkpointed) -> list[tuple[Path, str]]:
    """Load the newest intact checkpoint of a simulated run (the server's and every site's
    of its round) into ``federation`` (none: it stays at round 0).

    Returns the newer checkpoint files that are damaged, newest first, each with what is
    wrong with it; they are left in place (:func:`set_aside` moves them)."""
    damaged = []
    server, clients = federation.server, federation.clients
    shape = _prototype_shape(clients)
    for path in sorted((run_dir / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB), reverse=True):
        try:
            state = read_checkpoint(path, _server_layout(server))
        except DamagedCheckpoint as err:
            damaged.append((path, str(err)))
            continue
        prototypes = [] if shape is None else _sites_prototypes(run_dir, clients, shape, path, state)
        if isinstance(prototypes, tuple):
            damaged.append(prototypes)
            continue
        server.rounds_done = int(state["rounds_done"])
        server.shared = state["shared"].numpy()
        if shape is not None:
            server.centroids = state["centroids"].numpy()
            for client, own in zip(clients, prototypes):
                client.prototypes = own
        break
    return damaged


def set_aside(damaged: list[tuple[Path, str]]) -> None:
    """Rename each damaged checkpoint to ``<name>.damaged``, so that the next resume does not
    trip on it again and the bytes stay there to inspect, and say so, one line each."""
    for path, problem in damaged:
        aside = path.with_name(path.name + DAMAGED_SUFFIX)
        os.replace(path, aside)
        tqdm.write(f"warning: {path} is damaged ({problem}); moved it aside to {aside.name}", file=sys.stderr)


def _rounds_checkpointed_per_ledger(run_dir: Path) -> int:
    """How many rounds the ledger proves were checkpointed. A round starts only from the
    checkpoint of the one before it, so every round with a round entry but the newest had
    its checkpoint written (the newest may have been interrupted before its own)."""
    rounds = {e["round"] for e in read_entries(run_dir / LEDGER_FILE) if e["kind"] == LedgerKind.ROUND}
    return max(len(rounds) - 1, 0)


def restore_checkpoint(run_dir: Path, federation: Checkpointed) -> list[tuple[Path, str]]:
    """The newest intact checkpoint into ``federation``; the damaged newer ones, to set aside.
    Refuses to start again from round 1 when rounds were checkpointed but none is intact."""
    damaged = load_latest_checkpoint(run_dir, federation)
    if federation.server.rounds_done == 0 and (damaged or _rounds_checkpointed_per_ledger(run_dir)):
        found = "; ".join(f"{path.name}: {problem}" for path, problem in damaged) or "none found"
        raise CheckpointError(
            f"{run_dir / CHECKPOINTS_DIR} has no intact checkpoint ({found}) but the ledger records completed "
            "rounds; refusing to start the run again from round 1"
        )
    return damaged
