"""The one operation the server is allowed to perform on client uploads: a sum.

Everything that leaves a client (weights, prototype statistics) goes through a
``SumAggregator``. The plaintext aggregator is the reference (the server sees every
upload, as in the paper); the secure one (``privacy.secagg``) reveals only the sum.
Both report which clients' inputs ended up in the sum, because under secure
aggregation a client may drop out mid-protocol.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Protocol

import numpy as np


@dataclass(frozen=True)
class AggregateResult:
    sum: np.ndarray  # float64, the decoded sum of the included clients' vectors
    included: tuple[int, ...]  # sorted client ids whose vectors are in ``sum``


class SumAggregator(Protocol):
    def aggregate(self, inputs: Mapping[int, np.ndarray], *, purpose: str) -> AggregateResult:
        """Sum equal-length 1-D float vectors, one per client id."""
        ...


PlaintextHook = Callable[[str, Mapping[int, np.ndarray], AggregateResult], None]
"""(purpose, what the server received, result): e.g. write the server's view."""


class PlaintextAggregator:
    """Reference aggregator: the server receives every vector in the clear and adds them."""

    def __init__(self, on_instance: PlaintextHook | None = None) -> None:
        self._on_instance = on_instance

    def aggregate(self, inputs: Mapping[int, np.ndarray], *, purpose: str) -> AggregateResult:
        if not inputs:
            raise ValueError(f"{purpose}: nothing to aggregate")
        ids = tuple(sorted(inputs))
        total = np.sum([np.asarray(inputs[i], dtype=np.float64) for i in ids], axis=0)
        result = AggregateResult(sum=total, included=ids)
        if self._on_instance is not None:
            self._on_instance(purpose, inputs, result)
        return result
