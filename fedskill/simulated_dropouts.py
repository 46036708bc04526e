"""Simulated unreliable clients: ``--dropout-rate p``.

At the start of every round each client, with probability p, is chosen to vanish at a
random protocol stage of one of the round's first secure-aggregation instances (the
weights upload or the first clustering iterations). Once vanished it takes no part in the
rest of the round: every later instance sees it drop before AdvertiseKeys. The choice
is non-secret experiment randomness, replayable from (seed, round).
"""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np

STAGES = ("advertise", "share", "masked_input", "unmask")
INSTANCES_AT_RISK = 3  # the weights instance and the first two clustering iterations


class DropoutInjector:
    """The dropout hook of ``SecureAggregator``; ``start_round`` draws the round's plan."""

    def __init__(self, rate: float, seed: int) -> None:
        self.rate, self.seed = rate, seed
        self.plan: dict[int, tuple[int, str]] = {}
        self.vanished: set[int] = set()
        self._instance = 0

    def start_round(self, round_index: int, clients: Iterable[int]) -> None:
        rng = np.random.default_rng([self.seed, round_index, 0xD20])
        self.plan = {}
        for client in sorted(clients):
            if rng.random() < self.rate:
                self.plan[client] = (int(rng.integers(INSTANCES_AT_RISK)), STAGES[rng.integers(len(STAGES))])
        self.vanished = set()
        self._instance = 0

    def __call__(self, purpose: str, ids: tuple[int, ...]) -> Mapping[str, list[int]]:
        schedule: dict[str, list[int]] = {}
        for client in ids:
            if client in self.vanished:
                schedule.setdefault("advertise", []).append(client)
            elif self.plan.get(client, (None,))[0] == self._instance:
                schedule.setdefault(self.plan[client][1], []).append(client)
                self.vanished.add(client)
        self._instance += 1
        return schedule
