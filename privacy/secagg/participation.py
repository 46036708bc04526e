"""A client's persistent record of the survivor sets it answered Unmask for, per purpose.

Without DP noise a client's upload is a function of (seed, round, client), so a second
attempt at the same round (a crash, then ``--resume``) uploads the very same vector. If
the second attempt had a different survivor set, the server could subtract the two sums
and read off the uploads of the clients in only one of them. So each client answers
Unmask for a given purpose (``round3/weights``, ``round3/kmeans/iter2``, ...) for one
survivor set only: the same set again is harmless (the server gets the same sum), another
one is refused with :class:`ParticipationConflict`, as if the client had dropped.

The log is one small JSON file per client, in the client's own directory of the run;
it is written atomically (temporary file, then ``os.replace``) before the client
answers, so a crash can never leave it behind the client's actual answers.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import AbstractSet, Iterable

from .errors import ParticipationConflict, ParticipationLogError

_FORMAT = 1


class ParticipationLog:
    """Purpose -> the sorted client ids whose sum this client helped unmask; kept on disk."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._survivors = self._load()

    def purposes(self) -> dict[str, tuple[int, ...]]:
        """Every purpose this client helped unmask, with its survivor set."""
        return dict(self._survivors)

    def survivors(self, purpose: str) -> tuple[int, ...] | None:
        """The survivor set recorded for ``purpose``, if this client unmasked it before."""
        return self._survivors.get(purpose)

    def admit(self, purpose: str, survivors: Iterable[int]) -> None:
        """Record that this client unmasks ``purpose`` for ``survivors``; refuse another set.

        Raises :class:`ParticipationConflict` (a :class:`ThresholdError`: the caller skips
        the aggregation) if ``purpose`` was unmasked for a different survivor set.
        """
        chosen = tuple(sorted(set(survivors)))
        recorded = self._survivors.get(purpose)
        if recorded == chosen:
            return
        if recorded is not None:
            raise ParticipationConflict(
                f"{purpose}: this client already helped unmask the sum of clients {list(recorded)}; it refuses "
                f"the sum of {list(chosen)}, since the difference of the two would reveal individual uploads"
            )
        self._survivors[purpose] = chosen
        self._save()

    def _load(self) -> dict[str, tuple[int, ...]]:
        if not self.path.exists():
            return {}
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise ParticipationLogError(f"{self.path}: unreadable participation log ({error})") from None
        purposes = data.get("purposes") if isinstance(data, dict) and data.get("format") == _FORMAT else None
        if not isinstance(purposes, dict) or not all(
            isinstance(ids, list) and all(isinstance(i, int) and not isinstance(i, bool) for i in ids)
            for ids in purposes.values()
        ):
            raise ParticipationLogError(
                f'{self.path}: not a participation log (expected {{"format": {_FORMAT}, "purposes": '
                f"{{purpose: [client ids]}}}})"
            )
        return {purpose: tuple(ids) for purpose, ids in purposes.items()}

    def _save(self) -> None:
        text = json.dumps(
            {"format": _FORMAT, "purposes": {p: list(ids) for p, ids in self._survivors.items()}},
            indent=1,
            sort_keys=True,
        )
        temporary = self.path.with_name(self.path.name + ".tmp")
        with open(temporary, "w", encoding="utf-8") as file:
            file.write(text)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, self.path)


@dataclass(frozen=True)
class UnmaskGuard:
    """What one client checks against its log before it answers Unmask in one instance."""

    log: ParticipationLog
    purpose: str
    client_ids: tuple[int, ...]  # protocol index -> client id, in this instance

    def __call__(self, survivors: AbstractSet[int]) -> None:
        """Admit the survivor set (protocol indices), or raise :class:`ParticipationConflict`."""
        self.log.admit(self.purpose, (self.client_ids[i] for i in survivors))
