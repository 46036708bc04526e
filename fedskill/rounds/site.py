"""A site's party: its data, model, prototypes, DP accountant, its ledger entries, its
checkpoints, training curves, projection and metrics.

Its stage methods are the site's side of a round (``fedskill.rounds.algorithm``):

    start()                      open its ledger; a DP site's self-test; steps a crash left unrecorded
    train(broadcast)             LocalUpdate from W^g and its own prototypes (plain or DP-SGD)
    upload(request)              its vector for one aggregation instance (``fedskill.rounds.pending``)
    commit(broadcast, outcome)   match its prototypes, checkpoint them, its training-curve point
    finish(shared)               Algorithm 2 on its own training data, evaluation, its metrics

Every engine calls these and nothing else writes a site's records. Where they go is the
engine's choice (``SiteFiles``): a simulation's sites share the run's one ledger, which
the server opens and closes, and its one metrics.json; a deployed site keeps its own.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from audit.ledger import PrivacyLedger, read_entries
from audit.schema import (
    ACCOUNTANT_FILE,
    CHECKPOINT_GLOB,
    CHECKPOINTS_DIR,
    METRICS_FILE,
    PROJECTION_FILE,
    PROTOTYPES_PLOT_FILE,
    TRAINING_CURVES_FILE,
    DecomposabilitySelftestRecord,
    LedgerKind,
    ProjectionRecord,
    RunEndRecord,
    checkpoint_name,
)
from fedskill.config import Config
from fedskill.data.types import SourceMetadata
from fedskill.dp_client import PrivateTrainer
from fedskill.dp_selftest import TOLERANCE, SelftestError, SelftestResult, decomposability_selftest
from fedskill.evaluation import evaluate_client
from fedskill.explain.prototypes import plot_prototype_segments
from fedskill.local_update import SiteData, local_update
from fedskill.model import FedSkillModel, ImitationModel
from fedskill.projection import Projection, project_prototypes
from fedskill.rounds.checkpoints import read_site_checkpoint, save_site_checkpoint
from fedskill.rounds.messages import RoundBroadcast, RoundOutcome, UploadRequest
from fedskill.rounds.pending import (
    LocalUpdate,
    PendingRound,
    clear_pending,
    load_pending,
    prototypes_after,
    save_pending,
    upload_for,
)
from fedskill.rounds.records import open_ledger
from fedskill.training_curves import append_curve_point, read_training_curves
from fedskill.weights import set_shared_vector


class SiteRefusal(ValueError):
    """A site refuses to go on (its DP self-test failed, its accountant state is missing or
    behind its ledger); the CLI reports it and exits with code 2."""


class RoundOutOfOrder(SiteRefusal):
    """A round the site is asked to commit or train is not the next one by its own records."""


@dataclass(frozen=True)
class SiteFiles:
    directory: Path  # the site's own: checkpoints, accountant, participation log, curves, projection
    ledger: PrivacyLedger  # where its ledger entries go
    # True: the site keeps its own run records, its ledger (which it opens and closes) and its
    # metrics.json (a deployed site); False: the simulation's run directory holds them for every site.
    own_run: bool


class FederationSite:
    def __init__(
        self, client: SiteData, config: Config, metadata: SourceMetadata, model: ImitationModel, files: SiteFiles
    ) -> None:
        self.client, self.config, self.metadata, self.model, self.files = client, config, metadata, model, files
        files.directory.mkdir(parents=True, exist_ok=True)
        self.private = None if config.dp.epsilon is None else PrivateTrainer(client, config)
        if self.private is not None:
            self._restore_accountant(self.private)

    @property
    def id(self) -> int:
        return self.client.id

    @property
    def accountant_file(self) -> Path:
        return self.files.directory / ACCOUNTANT_FILE

    # -- start ------------------------------------------------------------------------------

    def start(self) -> None:
        """Open the site's own ledger; a DP site's decomposability self-test, once per
        ledger; and the steps of an attempt a crash interrupted, which its accountant holds
        and no ledger entry does."""
        if self.files.own_run:
            open_ledger(self.files.ledger, self.config)
        if self.private is None:
            return
        if not self._entries(LedgerKind.DECOMPOSABILITY_SELFTEST):
            self._selftest()
        missing = self.private.engine.accountant.total_steps - self._recorded_steps()
        if missing > 0:
            next_round = max((e["round"] for e in self._entries(LedgerKind.DP_ROUND)), default=0)
            record = self.private.engine.record(
                self.id, next_round, missing, False, "interrupted attempt before resume"
            )
            self.files.ledger.append_record(record)

    def _selftest(self) -> None:
        try:
            result = decomposability_selftest(self.model, self.client.train_segments, self.config)
        except SelftestError as err:
            raise SiteRefusal(str(err)) from None
        self.files.ledger.append_record(selftest_record(result))
        if not result.passed:
            raise SiteRefusal(f"DP self-test failed, refusing to train: {result.summary()}")

    def _entries(self, kind: LedgerKind) -> list[dict]:
        return [
            e for e in read_entries(self.files.ledger.path) if e["kind"] == kind and e.get("client", self.id) == self.id
        ]

    def _recorded_steps(self) -> int:
        return max((e["total_steps"] for e in self._entries(LedgerKind.DP_ROUND)), default=0)

    def _restore_accountant(self, trainer: PrivateTrainer) -> None:
        """The accountant continues; it never restarts, and never from fewer steps than the
        ledger says were spent (a missing or older state file would hide earlier steps)."""
        recorded, state_file = self._recorded_steps(), self.accountant_file
        if not state_file.exists():
            if recorded:
                raise SiteRefusal(
                    f"client {self.id} has spent {recorded} DP-SGD steps (ledger) but its accountant state "
                    f"{state_file} is missing; refusing to resume, its epsilon would restart from zero"
                )
            return
        try:
            trainer.load_state_dict(json.loads(state_file.read_text()))
        except (ValueError, KeyError, TypeError) as err:
            raise SiteRefusal(f"client {self.id}'s accountant state {state_file} cannot be read: {err}") from None
        if trainer.engine.accountant.total_steps < recorded:
            raise SiteRefusal(
                f"client {self.id}'s accountant state {state_file} holds {trainer.engine.accountant.total_steps} "
                f"DP-SGD steps, fewer than the {recorded} in the ledger; refusing to resume"
            )

    def restore_newest_prototypes(self) -> None:
        """The prototypes of the site's newest checkpoint (none yet: the initial ones)."""
        if self.client.prototypes is None:
            return
        newest = sorted((self.files.directory / CHECKPOINTS_DIR).glob(CHECKPOINT_GLOB))
        if newest:
            self.client.prototypes = read_site_checkpoint(newest[-1], self.client.prototypes.shape)

    # -- the round --------------------------------------------------------------------------

    @property
    def rounds_committed(self) -> int:
        """The rounds this site has committed, by its own training curves (a point per commit)."""
        points = read_training_curves(self.files.directory / TRAINING_CURVES_FILE)
        return points[-1].round if points else 0

    def rewind(self, rounds_done: int) -> None:
        """Forget commits after ``rounds_done``: a simulated run whose server's record of a
        round was lost to a crash re-runs that round, and its sites with it."""
        path = self.files.directory / TRAINING_CURVES_FILE
        if self.rounds_committed <= rounds_done:
            return
        kept = [line for line in path.read_text().splitlines(keepends=True) if json.loads(line)["round"] <= rounds_done]
        _write_atomically(path, "".join(kept))

    def check_order(self, round_index: int, commit_round: int | None = None) -> None:
        """Refuse, before anything changes, a round that is not the next one by the site's
        own records: after committing ``commit_round`` (given: the message that opens the
        round reports that round's outcome), the site trains the round after the last one it
        committed (again, after a crash of its server mid-round: it never committed it);
        never an older round, never one ahead."""
        committed = self.rounds_committed
        if commit_round is not None:
            if commit_round > committed:
                raise RoundOutOfOrder(
                    f"site {self.id} is asked to commit round {commit_round + 1}, but has committed "
                    f"{committed} rounds; refusing a skipped round"
                )
            if commit_round + 1 != round_index:
                raise RoundOutOfOrder(
                    f"site {self.id} is sent round {commit_round + 1}'s outcome with round {round_index + 1}; refusing"
                )
            committed = max(committed, commit_round + 1)
        if round_index != committed:
            raise RoundOutOfOrder(
                f"site {self.id} has committed {committed} rounds; refusing to train round {round_index + 1}"
            )

    def train(self, broadcast: RoundBroadcast, on_step: Callable[[float], None] = lambda loss: None) -> bool:
        """LocalUpdate from W^g and this site's own prototypes; False: nothing to upload (a
        DP site whose budget would be exceeded). A DP site's steps are in its accountant's
        file and its ledger before any upload can be made from them."""
        r = broadcast.round_index
        self.check_order(r)
        update = self.local_update(broadcast, on_step)
        if self.private is not None:
            _write_atomically(self.accountant_file, json.dumps(self.private.state_dict()))
            self.files.ledger.append(LedgerKind.DP_ROUND, **self.private.ledger_fields(r))
        pending = PendingRound(r, self.id, self.client.fedavg_weight, self.config.federation.match, update)
        save_pending(self.files.directory, pending)
        return update is not None

    def local_update(self, broadcast: RoundBroadcast, on_step: Callable[[float], None]) -> LocalUpdate | None:
        """E local epochs from W^g: Adam, or DP-SGD with the site's accountant."""
        r = broadcast.round_index
        if self.private is None:
            return local_update(self.client, self.model, broadcast.shared, self.config, r, on_step)
        return self.private.local_update(self.model, broadcast.shared, r, on_step)

    def upload(self, request: UploadRequest) -> np.ndarray:
        return upload_for(self.files.directory, request, f"site {self.id}")

    def commit(self, broadcast: RoundBroadcast, outcome: RoundOutcome | None) -> None:
        """Commit the round (None: it was skipped): the prototypes after it, their
        checkpoint, and the site's training-curve point under the W^g after it."""
        pending = load_pending(self.files.directory)
        in_progress = pending is not None and pending.round_index == broadcast.round_index
        if broadcast.round_index < self.rounds_committed and not in_progress:
            return  # committed already: the message that reports it came again (a resumed server)
        self.client.prototypes = prototypes_after(outcome, pending if in_progress else None, self.client.prototypes)
        rounds = broadcast.round_index + 1
        if self.client.prototypes is not None:
            checkpoint = self.files.directory / CHECKPOINTS_DIR / checkpoint_name(rounds)
            save_site_checkpoint(checkpoint, rounds, self.client.prototypes)
        shared = broadcast.shared if outcome is None else outcome.shared
        curves = self.files.directory / TRAINING_CURVES_FILE
        append_curve_point(self.model, shared, self.client, self.config, broadcast.round_index, curves)
        clear_pending(self.files.directory)

    # -- after the last round ---------------------------------------------------------------

    def project(self, shared: np.ndarray) -> Projection | None:
        """Algorithm 2: this site's prototypes onto its own training segments, under W^g
        (None for a model kind without prototypes)."""
        if not isinstance(self.model, FedSkillModel) or self.client.prototypes is None:
            return None
        set_shared_vector(self.model, shared)
        self.model.load_prototypes(self.client.prototypes)
        return project_prototypes(self.model, self.client.train_segments)

    def finish(self, shared: np.ndarray) -> dict:
        """Project (once: a projection the ledger records is not recorded again; it is a
        function of the final checkpoint), evaluate on the site's own test split and write
        its ``metrics.json``; its row of the run's metrics. Nothing of it goes to the server."""
        projection = self.project(shared)
        if projection is not None and not self._entries(LedgerKind.PROJECTION):
            self._write_projection(projection)
        row = evaluate_client(self.model, shared, self.client, projection, self.config, self.metadata)
        if self.private is not None:
            row["privacy"] = {"epsilon": self.private.epsilon, "delta": self.private.delta}
        if self.files.own_run:
            (self.files.directory / METRICS_FILE).write_text(json.dumps({"client": self.id, **row}, indent=2))
            if not self._entries(LedgerKind.RUN_END):
                self.files.ledger.append_record(RunEndRecord(rounds_done=self.config.federation.rounds))
        return row

    def _write_projection(self, projection: Projection) -> None:
        """The projection's arrays and picture in the site's own directory, then (last: a
        recorded projection has all its files) its ledger entry, which names the file
        relative to the ledger's directory."""
        directory, segments = self.files.directory, self.client.train_segments
        last_steps = segments.step_mask.sum(1) - 1
        windows = segments.windows[projection.segment_index, last_steps[projection.segment_index]]
        title = f"client {self.id}: projected prototypes (share of its training segments)"
        plot_prototype_segments(windows, projection, self.metadata, directory / PROTOTYPES_PLOT_FILE, title)
        np.savez(
            directory / PROJECTION_FILE,
            prototypes=projection.prototypes,
            segment_index=projection.segment_index,
            segment_windows=windows,
            representations=projection.prototypes,
        )
        relative = (directory / PROJECTION_FILE).relative_to(self.files.ledger.path.parent)
        self.files.ledger.append_record(
            ProjectionRecord(
                client=self.id,
                n_prototypes=len(projection.prototypes),
                after_round=self.config.federation.rounds,
                file=relative.as_posix(),
            )
        )


def selftest_record(result: SelftestResult) -> DecomposabilitySelftestRecord:
    """The self-test's ledger entry: pass or fail and the test's own settings, no data statistic."""
    return DecomposabilitySelftestRecord(
        passed=result.passed,
        relative_change=result.relative_change,
        tolerance=TOLERANCE,
        companion_sizes=list(result.companion_sizes),
        units_compared=result.units_compared,
        controls_detected=result.controls_detected,
    )


def _write_atomically(path: Path, text: str) -> None:
    partial_file = path.with_suffix(".tmp")
    partial_file.write_text(text)
    os.replace(partial_file, path)
