"""What a caller chooses for secure aggregation, in one frozen object.

``fedskill`` builds a :class:`SecAggParams` from its YAML section
(``SecAggConfig.params()``), :class:`SecureAggregator` keeps one for every instance it
runs, and :func:`simulate` / :func:`setup` take one. Each instance turns it into a checked
:class:`config.SessionConfig` for its own number of clients (:func:`simulation.setup`);
the checks that depend on that number (threshold against the neighbourhood, degree,
wrap-around) are made there, not here.
"""

from __future__ import annotations

from dataclasses import dataclass

from .config import ThresholdSpec
from .encoding import FixedPoint
from .errors import ConfigurationError
from .graph import default_degree

DEFAULT_CLIP = 2.0**16
"""Default clipping bound: a guard against overflow, not a privacy clip. Large enough for
model weights multiplied by per-client sample counts; callers who know their range should
pass it, since a smaller clip buys fractional bits (precision)."""


@dataclass(frozen=True)
class SecAggParams:
    """The protocol parameters of secure aggregation.

    - ``threshold``: shares needed to reconstruct a secret, out of the federation's clients
      (complete graph) or out of a client's ``degree + 1`` holders (sparse graph); an int,
      or a fraction in (0, 1] rounded up, never below a strict majority. No sum covers
      fewer than max(2, the threshold resolved against the federation) inputs.
    - ``graph``: ``"complete"`` or ``"sparse"`` (SecAgg+); ``degree``: the sparse graph's
      degree, None for about 3 log2 n (see :func:`graph.default_degree`).
    - ``clip``, ``bits``, ``frac_bits``: the fixed-point encoding (see :class:`FixedPoint`);
      ``frac_bits=None`` is the finest scale that cannot wrap for an instance's clients.
    """

    threshold: ThresholdSpec = 2 / 3
    graph: str = "complete"
    degree: int | None = None
    clip: float = DEFAULT_CLIP
    bits: int = 64
    frac_bits: int | None = None

    def degree_for(self, num_clients: int) -> int:
        """Every client's number of neighbours in an instance of ``num_clients`` clients."""
        if self.graph == "complete" and self.degree is not None:
            raise ConfigurationError("degree applies only to graph='sparse'")
        if self.graph == "complete":
            return num_clients - 1
        chosen = default_degree(num_clients) if self.degree is None else self.degree
        return min(chosen, num_clients - 1)

    def encoding(self, num_clients: int) -> FixedPoint:
        """The fixed-point encoding of an instance of ``num_clients`` clients; refuses one that could wrap."""
        return FixedPoint.for_clients(num_clients, clip=self.clip, bits=self.bits, frac_bits=self.frac_bits)
