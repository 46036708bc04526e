"""The run directory of a simulated run (and the server's of a deployed one): made once,
refused when used, resumed only when unfinished."""

from __future__ import annotations

import json
from pathlib import Path

from audit.ledger import read_entries
from audit.schema import CONFIG_FILE, DATA_FILE, LEDGER_FILE, LedgerKind
from fedskill.config import Config, load_config, save_config
from fedskill.data.types import SourceMetadata


class RunDirError(ValueError):
    """A run directory that cannot be resumed; the CLI reports it and exits with code 2."""


class ResumableRunDir(RunDirError):
    """``--out`` names an unfinished run; the CLI completes the message with the command that resumes it."""

    def __init__(self, run_dir: Path) -> None:
        super().__init__(f"{run_dir} already exists and is an unfinished run directory")
        self.run_dir = run_dir


def write_data_names(run_dir: Path, metadata: SourceMetadata) -> None:
    """``data.json``: what the run's action ids and feature columns stand for, so that every
    output can name them (a files source's text labels are sorted into ids)."""
    names = {
        "features": list(metadata.feature_names),
        "actions": dict(enumerate(metadata.action_names)),
        "ordinal_actions": metadata.ordinal_actions,
        "evaluated_on": metadata.evaluation_subset,
    }
    (run_dir / DATA_FILE).write_text(json.dumps(names, indent=2))


def prepare_run_dir(config: Config, out: Path) -> Path:
    """Create ``out``, or take it if it is an empty directory (as ``git init`` does), and write
    the run's configuration into it. Anything already in ``out`` is refused, never touched."""
    if (out / CONFIG_FILE).is_file():
        finished = finished_rounds(out)
        if finished is not None:
            raise RunDirError(
                f"{out} already exists and holds a run that finished at round {finished}; choose a new --out"
            )
        raise ResumableRunDir(out)
    try:
        if out.exists() and not out.is_dir():
            raise RunDirError(f"{out} already exists and is not a directory; choose a new --out")
        if out.is_dir() and any(out.iterdir()):
            raise RunDirError(
                f"{out} already exists, is not empty and is not a run directory (no {CONFIG_FILE}); "
                "choose a new or empty --out"
            )
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise RunDirError(f"cannot make {out} the run directory: {err.strerror or err}") from None
    save_config(config, out / CONFIG_FILE)
    return out


def finished_rounds(run_dir: Path) -> int | None:
    """The rounds a finished run did (its ledger's run_end record), or None if it has not finished."""
    try:
        ends = [e["rounds_done"] for e in read_entries(run_dir / LEDGER_FILE) if e["kind"] == LedgerKind.RUN_END]
    except ValueError as err:  # an unreadable line: resuming onto it would hide the damage
        raise RunDirError(f"the run's ledger is damaged ({err}); refusing to touch {run_dir}") from None
    return ends[-1] if ends else None


def resume_run_dir(run_dir: Path) -> Config:
    """The configuration of the unfinished run in ``run_dir``; reads, never writes."""
    if not (run_dir / CONFIG_FILE).is_file():
        raise RunDirError(f"{run_dir} is not a run directory (no {CONFIG_FILE})")
    finished = finished_rounds(run_dir)
    if finished is not None:
        raise RunDirError(f"run already finished at round {finished}; nothing to do")
    return load_config(run_dir / CONFIG_FILE)
