"""`fedskill-secure train`, the simulation engine: the server and every site in this process.

It only carries the round's calls: each site's stage methods are called directly and the
sums come from a ``SumAggregator`` (secure aggregation by default, the plaintext reference
with ``--no-secagg``). The round itself, and every record it leaves, is the round core's
(``fedskill.rounds``), which the Flower engine (``fedskill.deploy``) runs too.

A run directory holds everything a run produced; ``audit.schema`` names its files and
ledger records, ``docs/audit.md`` describes them. ``--resume RUN_DIR`` reloads the run's
configuration and newest intact checkpoint (damaged newer ones are set aside) and carries
on; all training randomness is derived from (seed, round, client), so the result equals
that of an uninterrupted run.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np
from tqdm import tqdm

from audit.ledger import read_entries
from audit.schema import CLIENTS_DIR, LEDGER_FILE, METRICS_FILE, SECAGG_PARTICIPATION_FILE
from fedskill.config import Config
from fedskill.evaluation import reference_scores
from fedskill.federation_builder import Federation, build_federation
from fedskill.rounds.algorithm import NoUploads, RoundReport, run_round
from fedskill.rounds.checkpoints import restore_checkpoint, set_aside
from fedskill.rounds.messages import RoundBroadcast, RoundOutcome, UploadRequest
from fedskill.rounds.records import ServerRecords, write_run_metrics
from fedskill.rounds.server import FederationServer
from fedskill.rounds.site import FederationSite, SiteFiles
from fedskill.run_dir import RunDirError, write_data_names
from fedskill.simulated_dropouts import DropoutInjector
from privacy.aggregation import AggregateResult, PlaintextAggregator, SumAggregator
from privacy.secagg import ParticipationLog, ParticipationLogError, SecureAggregator


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`train`. ``rounds_done`` rounds are checkpointed and ``--resume``
    carries on after them; None if the run's checkpoints had not been read yet."""

    def __init__(self, rounds_done: int | None, rounds: int) -> None:
        super().__init__(rounds_done, rounds)
        self.rounds_done, self.rounds = rounds_done, rounds


@dataclass
class SimulatedSites:
    """``fedskill.rounds.algorithm.Sites`` in one process: each call is a call of every
    site's stage method, and each sum is one instance of ``aggregator``."""

    sites: Sequence[FederationSite]
    aggregator: SumAggregator
    on_step: Callable[[float], None] = lambda loss: None

    def train(self, broadcast: RoundBroadcast, first: UploadRequest) -> AggregateResult:
        trained = [site.id for site in self.sites if site.train(broadcast, self.on_step)]
        if not trained:
            raise NoUploads("no client had an update to upload")
        return self.aggregate(first, trained)

    def aggregate(self, request: UploadRequest, sites: Sequence[int]) -> AggregateResult:
        by_id = {site.id: site for site in self.sites}
        return self.aggregator.aggregate({i: by_id[i].upload(request) for i in sites}, purpose=request.purpose)

    def commit(self, broadcast: RoundBroadcast, outcome: RoundOutcome | None) -> None:
        for site in self.sites:
            site.commit(broadcast, outcome)


def site_dir(run_dir: Path, client: int) -> Path:
    """``clients/<id>/``: a simulated site's own directory in the run directory."""
    return run_dir / CLIENTS_DIR / str(client)


def build_aggregator(config: Config, run_dir: Path, records: ServerRecords, dropouts: DropoutInjector) -> SumAggregator:
    """Secure aggregation by default; the plaintext reference only when asked for.

    Each site's participation log lives in its own directory of the run, so a resumed
    run keeps it: a re-run round is never unmasked for a second survivor set."""
    if not config.secagg.enabled:
        return PlaintextAggregator(on_instance=records.plaintext_instance)
    roster = range(config.federation.clients)
    try:
        participation = {c: ParticipationLog(site_dir(run_dir, c) / SECAGG_PARTICIPATION_FILE) for c in roster}
    except ParticipationLogError as err:
        # Starting it afresh would let a server have a re-run round unmasked for a second survivor set.
        raise RunDirError(f"{err}; refusing to go on without it: restore the file from a backup") from None
    return SecureAggregator(
        roster=roster,
        params=config.secagg.params(),
        dropouts=dropouts,
        on_instance=records.secure_instance,
        participation=participation,
    )


def simulated_sites(federation: Federation, run_dir: Path, server: FederationServer) -> list[FederationSite]:
    """Every site of ``federation``, each with its directory in the run and the run's one ledger."""
    meta = federation.source.metadata
    ledger = server.records.ledger
    return [
        FederationSite(
            client, federation.config, meta, federation.model, SiteFiles(site_dir(run_dir, client.id), ledger, False)
        )
        for client in federation.clients
    ]


def train(
    config: Config,
    run_dir: Path,
    progress: bool = True,
    on_round: Callable[[RoundReport], None] = lambda report: None,
    federation: Federation | None = None,
) -> dict:
    """Train into ``run_dir``, continuing from its newest intact checkpoint if it has one.

    ``federation``, if given, is ``build_federation(config)`` made beforehand (the CLI
    builds it before the run directory, so that bad data writes nothing).

    Ctrl-C raises :class:`TrainingInterrupted` (a ``KeyboardInterrupt``) with the rounds
    checkpointed so far; the ledger then verifies up to its last complete entry."""
    rounds_done: list[int] = []  # what a resume would carry on after, kept current while training
    try:
        return _train(config, run_dir, progress, on_round, rounds_done, federation or build_federation(config))
    except KeyboardInterrupt:
        raise TrainingInterrupted(rounds_done[-1] if rounds_done else None, config.federation.rounds) from None


def _train(
    config: Config,
    run_dir: Path,
    progress: bool,
    on_round: Callable[[RoundReport], None],
    rounds_done: list[int],
    federation: Federation,
) -> dict:
    for note in federation.source.notes:
        tqdm.write(f"data: {note}")
    write_data_names(run_dir, federation.source.metadata)
    damaged = restore_checkpoint(run_dir, federation)
    resuming = any(read_entries(run_dir / LEDGER_FILE))
    server = FederationServer(config, federation.server, run_dir)
    # Each may refuse (a DP site's accountant state is missing, a participation log is
    # damaged) before anything is written: damaged checkpoints stay put until then.
    sites = simulated_sites(federation, run_dir, server)
    fed = config.federation
    dropouts = DropoutInjector(fed.dropout_rate, config.seed)
    channel = SimulatedSites(sites, build_aggregator(config, run_dir, server.records, dropouts))
    set_aside(damaged)
    rounds_done.append(server.state.rounds_done)
    if resuming:
        done = server.state.rounds_done
        where = f"after round {done} of {fed.rounds}" if done else f"at round 1 of {fed.rounds} (no round was complete)"
        tqdm.write(f"resuming {run_dir} {where}")
    server.start()
    for site in sites:
        site.rewind(server.state.rounds_done)  # a crash between the sites' commits and the server's
        site.start()
    steps = sum(_steps_per_round(site) for site in sites)
    for round_index in range(server.state.rounds_done, fed.rounds):
        dropouts.start_round(round_index, [site.id for site in sites])
        with _progress_bar(round_index, fed.rounds, steps, progress, channel):
            report = run_round(server, channel, round_index)
        rounds_done.append(server.state.rounds_done)
        if report.skipped is not None:
            tqdm.write(f"round {round_index + 1}/{fed.rounds}: skipped ({report.skipped})")
        else:
            on_round(report)
    rows = {str(site.id): site.finish(server.state.shared) for site in sites}
    source = federation.source
    references = [
        reference_scores(source.references, c.test_trajectories, config, source.metadata) for c in federation.clients
    ]
    metrics = write_run_metrics(run_dir / METRICS_FILE, rows, references)
    server.finish()
    return metrics


def _steps_per_round(site: FederationSite) -> int:
    """The site's local steps in one round, for the progress bar."""
    if site.private is not None:
        return site.private.engine.plan.steps_per_round
    fed = site.config.federation
    return fed.local_epochs * -(-site.client.train_segments.n_segments // fed.batch_size)


@contextmanager
def _progress_bar(round_index: int, rounds: int, steps: int, progress: bool, channel: SimulatedSites) -> Iterator[None]:
    """A bar over the round's local steps, with the running loss (a local display, never released)."""
    with tqdm(total=steps, desc=f"round {round_index + 1}/{rounds}", disable=not progress, dynamic_ncols=True) as bar:
        running: list[float] = []

        def on_step(loss: float) -> None:
            running.append(loss)
            bar.update()
            bar.set_postfix(loss=f"{np.mean(running[-20:]):.3f}")

        channel.on_step = on_step
        yield
