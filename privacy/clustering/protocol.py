"""The iterate-aggregate-update loop shared by secure K-means and secure GMM.

Three roles, exactly as in a deployment:

- a *client* (``ClusteringClient``) holds its prototypes and its memberships; each
  iteration it turns the server's broadcast into one flat vector of statistics;
- the *aggregator* (``privacy.aggregation.SumAggregator``) sums those vectors; under
  secure aggregation nobody sees an individual vector;
- the *server* sees only the resulting ``AggregateResult`` and turns it into the next
  broadcast (a "server step": ``(state, AggregateResult) -> state``).

``run_iterations`` is the server's loop over any ``Collect`` (how the sum of an
iteration's uploads is obtained); ``in_process_collect`` is the in-process one. Nothing here knows
what the statistics mean; ``kmeans`` and ``gmm`` supply the client uploads and the server
steps.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable, Generic, Literal, Protocol, Sequence, TypeVar, get_args

import numpy as np
from scipy.optimize import linear_sum_assignment

from privacy.aggregation import AggregateResult, SumAggregator

ModelT = TypeVar("ModelT")  # what the server broadcasts (centroids, a mixture)
ModelT_co = TypeVar("ModelT_co", covariant=True)  # the same, in the read-only ServerState
ClientT = TypeVar("ClientT", bound="ClusteringClient")


class ServerState(Protocol[ModelT_co]):
    """Server-side state between iterations, built only from aggregates."""

    @property
    def broadcast(self) -> ModelT_co:
        """What the server sends to every client for the next iteration."""
        ...

    @property
    def converged(self) -> bool: ...


StateT = TypeVar("StateT", bound=ServerState)

MatchRule = Literal["nearest", "one_to_one"]
MATCH_RULES: tuple[MatchRule, ...] = get_args(MatchRule)


def assign(cost: np.ndarray, rule: MatchRule) -> np.ndarray:
    """Each of a client's k prototypes (rows) to one of K clusters (columns) of ``cost``.

    ``nearest`` (the paper's rule): each prototype to its cheapest cluster, ties to the
    lowest index. Two prototypes of one client can land in one cluster; the match then
    makes them identical, and identical prototypes get identical gradients and never
    separate again. ``one_to_one``: the assignment of minimal total cost in which no two
    of the client's prototypes share a cluster (Hungarian algorithm; needs k <= K), so a
    client's prototypes stay as distinct as the centres are.
    """
    if rule == "nearest":
        return cost.argmin(axis=1)
    if rule == "one_to_one":
        if cost.shape[0] > cost.shape[1]:
            raise ValueError(
                f"a one-to-one match of {cost.shape[0]} prototypes needs as many clusters, got {cost.shape[1]}"
            )
        rows, columns = linear_sum_assignment(cost)
        return columns[np.argsort(rows)]
    raise ValueError(f"unknown match rule {rule!r}; expected one of {MATCH_RULES}")


def split_along_widest_coordinate(centres: np.ndarray, variances: np.ndarray, donor: int, target: int) -> None:
    """Put ``target``'s centre (in place) one standard deviation above ``donor``'s along
    the donor's coordinate of largest variance, and move the donor's one below: the
    aggregate-only re-placement of an empty cluster or a dead mixture component."""
    axis = int(np.argmax(variances[donor]))
    step = np.sqrt(variances[donor, axis])
    centres[target] = centres[donor]
    centres[target, axis] += step
    centres[donor, axis] -= step


@dataclass(eq=False)
class ClusteringClient(ABC, Generic[ModelT]):
    """Client-side state of one clustering run. None of it is ever uploaded.

    ``prototypes`` (k x h) are the client's own; ``assignment`` is its current
    membership per prototype (None until known), made by ``match_rule``. ``active`` turns
    False for good once the client's vector is missing from an iteration's sum (it
    dropped out).
    """

    client_id: int
    prototypes: np.ndarray
    match_rule: MatchRule = "nearest"
    active: bool = field(default=True, init=False)
    assignment: np.ndarray | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        # Own copy: the caller's array may keep changing (it is a model parameter).
        self.prototypes = np.array(self.prototypes, dtype=np.float64)
        if self.prototypes.ndim != 2 or len(self.prototypes) == 0:
            raise ValueError(
                f"client {self.client_id}: prototypes must be a non-empty k x h array, "
                f"got shape {self.prototypes.shape}"
            )

    def begin_run(self) -> None:
        """Join a new clustering run: no previous assignment, not dropped."""
        self.active = True
        self.assignment = None

    def drop_out(self) -> None:
        """Leave the run: this client's statistics were not in an iteration's sum."""
        self.active = False
        self.assignment = None

    @abstractmethod
    def upload(self, model: ModelT) -> np.ndarray:
        """This iteration's statistics vector, computed locally from the broadcast."""

    @abstractmethod
    def _cost(self, model: ModelT) -> np.ndarray:
        """k x K cost of putting each prototype in each cluster of ``model``."""

    @abstractmethod
    def _centers(self, model: ModelT) -> np.ndarray:
        """The K x h cluster centres of the final model."""

    def match(self, model: ModelT) -> np.ndarray:
        """Local match: each prototype replaced by the centre of its own cluster.

        The assignment is recomputed against the final model (scikit-learn does the same
        final E-step for ``labels_``) with ``match_rule`` and kept here; it never leaves
        the client. A client that dropped out of the run keeps its prototypes unchanged.
        """
        if not self.active:
            return self.prototypes.copy()
        self.assignment = assign(self._cost(model), self.match_rule)
        return self._centers(model)[self.assignment].copy()


@dataclass(frozen=True)
class Iterations(Generic[StateT]):
    state: StateT  # the server's state after the last iteration
    n_iter: int  # iterations run (aggregations in the loop)
    included: tuple[int, ...]  # clients whose vectors were in the last iteration's sum


def pack(*blocks: np.ndarray | float) -> np.ndarray:
    """Concatenate statistics into the one flat float vector a client uploads."""
    return np.concatenate([np.ravel(np.asarray(b, dtype=np.float64)) for b in blocks])


def unpack(vector: np.ndarray, *shapes: tuple[int, ...]) -> list[np.ndarray]:
    """Inverse of ``pack`` for blocks of the given shapes; ``()`` is a scalar block."""
    sizes = [int(np.prod(shape)) for shape in shapes]
    if vector.shape != (sum(sizes),):
        raise ValueError(f"expected a flat vector of {sum(sizes)} statistics, got {vector.shape}")
    pieces = np.split(vector, np.cumsum(sizes)[:-1])
    return [piece.reshape(shape) for piece, shape in zip(pieces, shapes)]


def start_run(clients: Sequence[ClusteringClient], dim: int) -> None:
    """Check the participants of a run and let each of them join it afresh.

    Starting afresh matters: a change count compared against a previous run's
    assignment could be 0 on the first iteration and stop the run before any update.
    """
    if not clients:
        raise ValueError("clustering needs at least one client")
    ids = [client.client_id for client in clients]
    if len(set(ids)) != len(ids):
        raise ValueError(f"client ids must be unique, got {ids}")
    for client in clients:
        if client.prototypes.shape[1] != dim:
            raise ValueError(
                f"client {client.client_id}: prototypes have dimension "
                f"{client.prototypes.shape[1]}, centroids have {dim}"
            )
        client.begin_run()


def aggregate_round(
    clients: Sequence[ClientT],
    aggregator: SumAggregator,
    compute_upload: Callable[[ClientT], np.ndarray],
    *,
    purpose: str,
) -> AggregateResult:
    """One protocol round: every active client computes its vector locally, one
    aggregation sums them. A client whose vector is missing from the sum is out for
    the rest of the run. An aggregator failure (too few survivors) propagates."""
    participants = [client for client in clients if client.active]
    uploads = {client.client_id: compute_upload(client) for client in participants}
    aggregate = aggregator.aggregate(uploads, purpose=purpose)
    included = set(aggregate.included)
    for client in participants:
        if client.client_id not in included:
            client.drop_out()
    return aggregate


Collect = Callable[[ModelT, int], AggregateResult]
"""(broadcast, iteration from 1) -> the sum of the participating clients' uploads for it.
In one process, ``in_process_collect``; across a network, the engine's transport (each
client computes its upload where it is)."""


def in_process_collect(
    clients: Sequence[ClientT],
    aggregator: SumAggregator,
    compute_upload: Callable[[ClientT, ModelT], np.ndarray],
    purpose: str,
) -> Collect[ModelT]:
    """The clients' uploads of each iteration summed by ``aggregator``, under the purpose
    ``f"{purpose}/iter{i}"``; a client missing from a sum is out for the rest of the run."""

    def collect(model: ModelT, iteration: int) -> AggregateResult:
        return aggregate_round(
            clients, aggregator, lambda client: compute_upload(client, model), purpose=f"{purpose}/iter{iteration}"
        )

    return collect


def run_iterations(
    collect: Collect[ModelT],
    state: StateT,
    server_step: Callable[[StateT, AggregateResult], StateT],
    *,
    max_iter: int,
) -> Iterations[StateT]:
    """Broadcast, upload, aggregate, update; until the server step reports
    convergence or ``max_iter`` iterations ran. The server step sees only sums."""
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")
    for iteration in range(1, max_iter + 1):
        aggregate = collect(state.broadcast, iteration)
        state = server_step(state, aggregate)
        if state.converged:
            break
    return Iterations(state=state, n_iter=iteration, included=aggregate.included)
