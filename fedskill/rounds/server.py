"""The server's party: W^g, the centroids P^g, its ledger entries, its view and its checkpoint.

It is built from sums only. Its stage methods are the server's side of a round
(``fedskill.rounds.algorithm.run_round``): open the run, broadcast, commit or skip the
round, close the run. Every engine calls these and nothing else writes the server's
records.
"""

from __future__ import annotations

from pathlib import Path

from audit.schema import RoundRecord, RunEndRecord
from fedskill.config import Config
from fedskill.rounds.checkpoints import save_server_checkpoint
from fedskill.rounds.messages import RoundBroadcast, RoundOutcome
from fedskill.rounds.records import ServerRecords, open_ledger
from fedskill.rounds.server_state import ServerState


class FederationServer:
    def __init__(self, config: Config, state: ServerState, run_dir: Path) -> None:
        self.config, self.state, self.run_dir = config, state, run_dir
        self.records = ServerRecords(run_dir)

    def start(self) -> None:
        """Open the server's ledger (once: a resumed run's is open)."""
        open_ledger(self.records.ledger, self.config)

    def broadcast(self, round_index: int) -> RoundBroadcast:
        self.records.round = round_index
        return RoundBroadcast(round_index, self.state.shared, self.state.centroids)

    def commit(self, round_index: int, outcome: RoundOutcome) -> None:
        self.state.shared, self.state.centroids = outcome.shared, outcome.centroids
        self._end_round(round_index, RoundRecord(round_index + 1, list(outcome.included), skipped=False, reason=None))

    def skip(self, round_index: int, reason: str) -> None:
        """The round released nothing; the next starts from the last good state."""
        self._end_round(round_index, RoundRecord(round_index + 1, [], skipped=True, reason=reason))

    def _end_round(self, round_index: int, record: RoundRecord) -> None:
        self.state.rounds_done = round_index + 1
        self.records.ledger.append_record(record)
        save_server_checkpoint(self.run_dir, self.state)

    def finish(self) -> None:
        self.records.ledger.append_record(RunEndRecord(rounds_done=self.state.rounds_done))
