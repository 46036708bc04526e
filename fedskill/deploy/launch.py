"""``fedskill-secure train --engine flower``: a whole training federation on one machine, each
party a separate process on Flower's deployment runtime.

The launcher stands in for the operator of every party. It loads the source and splits it
exactly as the simulation does (``fedskill.train.client_trajectories``), then lays out

    OUT/server/           the server's run directory: config.yaml, data.json, roster.json;
                          during the run its ledger.jsonl, checkpoints/, server_view/ and
                          flower/ (the runtime's progress and per-round seconds)
    OUT/sites/site-<i>/   site i's directory (``site init``): its identity, its data in
                          data/ (``fedskill.deploy.site_data``), and, during the run, its
                          own ledger, checkpoints, accountant, projection and metrics.json
    OUT/flower/           the local runtime: FLWR_HOME and every process's log

starts a :class:`~fedskill.deploy.local.LocalFederation` over the site directories, runs
the training app (``train_app_dir``, :mod:`fedskill.deploy.train_app`) and ends every
process it started, on success, error or Ctrl-C. ``--resume OUT`` (:func:`resume_flower_run`)
starts the federation again over the same directories: the server carries on after its
last checkpoint, and each site from its own. ``OUT/metrics.json`` is then assembled
from the sites' own metrics files, in the simulation's shape; the data's reference rows
(``oracle``, ``window_bayes``: exact predictors of the generating process, no party's
model) are computed here, where the source was drawn.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from audit.schema import CONFIG_FILE, METRICS_FILE
from fedskill.config import Config, ConfigError, load_config, save_config
from fedskill.data.types import SourceData
from fedskill.deploy.local import LocalFederation, site_roster
from fedskill.deploy.roster import build_roster, write_roster
from fedskill.deploy.site_data import write_site_data
from fedskill.deploy.site_identity import init_site, public_entry_file
from fedskill.deploy.training import ROUNDS_LOG, RUNTIME_DIR
from fedskill.evaluation import reference_scores
from fedskill.federation_builder import Parts, check_evaluated, client_trajectories, load_source
from fedskill.rounds.records import write_run_metrics
from fedskill.run_dir import RunDirError, finished_rounds, prepare_run_dir, write_data_names

TRAIN_APP_DIR = Path(__file__).with_name("train_app_dir")
SERVER_DIR = "server"
SITES_DIR = "sites"
SITE_DATA_DIR = "data"  # in a site directory: its trajectories and the data's metadata
WORK_DIR = "flower"  # under OUT: the local runtime's FLWR_HOME and logs
ROSTER_FILE = "roster.json"  # in the server's directory


@dataclass(frozen=True)
class FlowerRun:
    """A laid-out run: where each party's directory is, and what the launcher drew."""

    out: Path
    config: Config
    source: SourceData
    parts: list[Parts]

    @property
    def server_dir(self) -> Path:
        return self.out / SERVER_DIR

    @property
    def roster(self) -> Path:
        return self.server_dir / ROSTER_FILE

    @property
    def site_dirs(self) -> list[Path]:
        return [self.out / SITES_DIR / f"site-{i}" for i in range(len(self.parts))]


# The settings only the simulation has: flag, configuration key, why the Flower engine refuses it.
SIMULATION_ONLY = {
    "--no-secagg": ("secagg.enabled", "aggregates with secure aggregation only"),
    "--dropout-rate": (
        "federation.dropout_rate",
        "has real dropouts (a site that does not answer in time); drop the simulated ones",
    ),
}


def check_deployable(config: Config) -> None:
    """Refuse, in one line, a configuration that only the simulation runs."""
    simulated = {"--no-secagg": not config.secagg.enabled, "--dropout-rate": bool(config.federation.dropout_rate)}
    for flag, (key, why) in SIMULATION_ONLY.items():
        if simulated[flag]:
            raise ConfigError(f"{key} {yaml.safe_dump(config_value(config, key)).split()[0]}: --engine flower {why}")


def config_value(config: Config, key: str) -> object:
    section, name = key.split(".")
    return getattr(getattr(config, section), name)


def prepare_flower_run(config: Config, out: Path) -> FlowerRun:
    """Draw and split the data, then create every party's directory and the roster.

    The configuration and the data are checked first, and ``out`` must be new or an empty
    directory: a bad configuration, bad data or a used ``out`` writes nothing."""
    check_deployable(config)
    source = load_source(config)
    parts = client_trajectories(source, config)
    check_evaluated(parts, source.metadata)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise RunDirError(f"{out} already exists and is not an empty directory; choose a new --out")
    run = FlowerRun(out, config, source, parts)
    prepare_run_dir(config, run.server_dir)
    write_data_names(run.server_dir, source.metadata)
    for i, (site_dir, part) in enumerate(zip(run.site_dirs, parts)):
        data_dir = site_dir / SITE_DATA_DIR
        data_dir.mkdir(parents=True)
        write_site_data(data_dir, part, source.metadata)
        init_site(site_dir, data_dir.absolute(), name=f"site-{i}")
        save_config(config, site_dir / CONFIG_FILE)  # the configuration this site agrees to train under
    write_roster(build_roster(public_entry_file(site) for site in run.site_dirs), run.roster)
    for site_dir in run.site_dirs:  # each site receives the roster once and trusts only its copy
        site_roster(site_dir, run.roster)
    return run


def resume_flower_run(out: Path) -> FlowerRun:
    """The unfinished run laid out in ``out``, to carry on: its configuration from the
    server's directory, the data drawn and split again exactly as before (the launcher's
    reference rows need each site's test split); reads, never writes."""
    server_dir = out / SERVER_DIR
    if not (server_dir / CONFIG_FILE).is_file():
        raise RunDirError(f"{out} is not a run directory of --engine flower (no {SERVER_DIR}/{CONFIG_FILE})")
    finished = finished_rounds(server_dir)
    if finished is not None:
        raise RunDirError(f"run already finished at round {finished}; nothing to do")
    config = load_config(server_dir / CONFIG_FILE)
    source = load_source(config)
    run = FlowerRun(out, config, source, client_trajectories(source, config))
    missing = [str(site) for site in run.site_dirs if not site.is_dir()]
    if missing or not run.roster.is_file():
        raise RunDirError(f"{out}: missing {', '.join(missing) or run.roster}; it is not a complete flower run")
    return run


def run_flower(
    run: FlowerRun,
    on_round: Callable[[dict[str, Any]], None] = lambda line: None,
    *,
    train_timeout: float = 600.0,
    stage_timeout: float = 60.0,
) -> dict:
    """Run the training app over a local federation of ``run``'s sites; the assembled metrics.

    ``on_round`` gets each line of the server's per-round log as it is written."""
    rounds = run.config.federation.rounds
    # Every stage of every round may take its whole timeout; the finish stage once more.
    timeout = (rounds + 1) * (train_timeout + 5 * stage_timeout) + 300.0
    done = threading.Event()
    log = run.server_dir / RUNTIME_DIR / ROUNDS_LOG
    earlier = _complete_lines(log)  # a resumed run's rounds before the restart
    follower = threading.Thread(target=_follow, args=(log, len(earlier), on_round, done), daemon=True)
    with LocalFederation(run.site_dirs, run.roster, run.out / WORK_DIR) as federation:
        follower.start()
        try:
            federation.run(
                {
                    "out-dir": str(run.server_dir.absolute()),
                    "roster": str(run.roster.absolute()),
                    "train-timeout": train_timeout,
                    "stage-timeout": stage_timeout,
                },
                app_dir=TRAIN_APP_DIR,
                timeout=timeout,
            )
        finally:
            done.set()
            follower.join()
    return assemble_metrics(run)


def _complete_lines(log: Path) -> list[str]:
    lines = log.read_text().splitlines(keepends=True) if log.exists() else []
    return [line for line in lines if line.endswith("\n")]


def _follow(log: Path, seen: int, on_round: Callable[[dict[str, Any]], None], done: threading.Event) -> None:
    """Pass on each complete line of ``log`` after the first ``seen`` as it appears, until
    ``done`` (then the rest)."""
    while True:
        finished = done.wait(0.5)
        complete = _complete_lines(log)
        for line in complete[seen:]:
            on_round(json.loads(line))
        seen = len(complete)
        if finished:
            return


def assemble_metrics(run: FlowerRun) -> dict:
    """``OUT/metrics.json`` from every site's own ``metrics.json``, as the simulation writes its run's."""
    config, meta = run.config, run.source.metadata
    rows: dict[str, dict] = {}
    for i, site_dir in enumerate(run.site_dirs):
        path = site_dir / METRICS_FILE
        if not path.is_file():
            raise RunDirError(f"site {i} wrote no {path}; its SuperNode's log is under {run.out / WORK_DIR}")
        rows[str(i)] = {key: value for key, value in json.loads(path.read_text()).items() if key != "client"}
    references = [reference_scores(run.source.references, test, config, meta) for _train, _val, test in run.parts]
    return write_run_metrics(run.out / METRICS_FILE, rows, references)
