"""``SecureAggregator``: the secure implementation of ``privacy.aggregation.SumAggregator``.

Each ``aggregate`` call is one protocol instance (fresh session id, fresh keys) over the
given clients, a subset of the roster: the whole federation's client ids, fixed for the
run. Client ids are arbitrary ints; they are mapped to protocol indices in sorted order,
and each id keeps one long-term Ed25519 identity across instances: the caller's (a site's
own key, see ``docs/deployment.md``) or, by default, a fresh one. The instance runs
in-process through :mod:`privacy.secagg.simulation`; a network runtime would carry the
same messages.
"""

from __future__ import annotations

from typing import Callable, Iterable, Mapping, Sequence

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from privacy.aggregation import AggregateResult

from . import crypto
from .config import check_threshold, resolve_threshold
from .errors import ConfigurationError, InputError
from .params import SecAggParams
from .participation import ParticipationLog, UnmaskGuard
from .simulation import Router, SimulationResult, setup

DropoutHook = Callable[[str, tuple[int, ...]], Mapping[str, Iterable[int]]]
"""(purpose, client ids) -> stage label -> client ids that vanish at that stage."""

InstanceHook = Callable[[str, tuple[int, ...], SimulationResult], None]
"""(purpose, client ids in protocol-index order, result): log the server view and stats."""


class SecureAggregator:
    """Sums client vectors so that the server learns only the sum.

    - ``roster``: the client ids of the whole federation, fixed for the run. Every
      instance is over a subset of it, and its thresholds are resolved against it once,
      so a round with few participants, or a clustering run that loses clients, can never
      lower them.
    - ``params``: threshold, graph and encoding of every instance (:class:`SecAggParams`;
      default: a threshold of 2/3, the complete graph). The threshold is resolved against
      the roster: shares needed per secret, of the roster (complete graph) or of each
      client's ``degree + 1`` holders (sparse). No sum covers fewer than max(2, the
      threshold of the roster) inputs.
    - ``dropouts``: called before every instance to inject dropouts (tests, experiments);
      :meth:`schedule_dropouts` does the same for the next instance only.
    - ``on_instance``: called after every completed instance with its full result.
    - ``participation``: client id -> that client's :class:`ParticipationLog`, for every
      roster id. A client then answers Unmask for each purpose for one survivor set only,
      across instances and restarts (a re-run round cannot yield a second, different sum);
      another set raises :class:`ParticipationConflict`, a :class:`ThresholdError`.
    - ``seed``: fixes the stochastic rounding of every instance, for reproducible
      experiments; secrets never depend on it, nor does the sparse graph (derived from
      the advertised keys).
    - ``identities``: client id -> that client's long-term Ed25519 private key, for every
      roster id (default: fresh keys, made here). Only the in-process clients use them:
      this class runs the clients as well as the server.
    - ``public_keys``: client id -> the raw Ed25519 public key the server and the other
      clients check that client's signatures against, for every roster id: the roster the
      sites exchanged (default: the identities' own). A client whose key is not the one
      listed fails the protocol's signature checks (:class:`BadSignature`).

    An instance that falls below the threshold or the floor raises :class:`ThresholdError`.
    """

    def __init__(
        self,
        *,
        roster: Sequence[int],
        params: SecAggParams = SecAggParams(),
        dropouts: DropoutHook | None = None,
        on_instance: InstanceHook | None = None,
        participation: Mapping[int, ParticipationLog] | None = None,
        seed: int | None = None,
        identities: Mapping[int, Ed25519PrivateKey] | None = None,
        public_keys: Mapping[int, bytes] | None = None,
    ) -> None:
        self.roster = tuple(sorted(set(roster)))
        if len(self.roster) != len(roster):
            raise ConfigurationError(f"roster client ids must be unique, got {list(roster)}")
        if not self.roster:
            raise ConfigurationError("the roster is empty")
        if params.graph == "complete":  # every instance's neighbourhood is at most the roster
            check_threshold(resolve_threshold(params.threshold, len(self.roster)), len(self.roster))
        self.params = params
        self._dropouts = dropouts
        self._on_instance = on_instance
        if participation is not None and not set(self.roster) <= participation.keys():
            missing = sorted(set(self.roster) - participation.keys())
            raise ConfigurationError(f"no participation log for roster clients {missing}")
        self._participation = participation
        self._seed = seed
        if identities is None:
            identities = {client: crypto.new_identity_key() for client in self.roster}
        if public_keys is None:
            public_keys = {client: crypto.public_bytes(key) for client, key in identities.items()}
        for what, given in (("identities", identities), ("public keys", public_keys)):
            if given.keys() != set(self.roster):
                raise ConfigurationError(
                    f"{what} are for client ids {sorted(given)}, not the roster's {list(self.roster)}"
                )
        self._identities = dict(identities)
        self._public_keys = dict(public_keys)
        self._scheduled: Mapping[str, Iterable[int]] | None = None
        self.instances = 0

    def schedule_dropouts(self, drop: Mapping[str, Iterable[int]]) -> None:
        """Make these client ids vanish at these stages in the next instance only."""
        self._scheduled = drop

    def aggregate(self, inputs: Mapping[int, np.ndarray], *, purpose: str) -> AggregateResult:
        """Securely sum equal-length 1-D float vectors, one per client id."""
        if not inputs:
            raise InputError(f"{purpose}: nothing to aggregate")
        ids = tuple(sorted(inputs))
        strangers = sorted(set(ids) - set(self.roster))
        if strangers:
            raise ConfigurationError(f"{purpose}: client ids {strangers} are not in the roster")
        deployment = setup(
            [inputs[client] for client in ids],
            self.params,
            federation_size=len(self.roster),
            seed=self._instance_seed(),
            identities=[self._identities[client] for client in ids],
            roster=[self._public_keys[client] for client in ids],
            guards=None
            if self._participation is None
            else [UnmaskGuard(self._participation[client], purpose, ids) for client in ids],
        )
        result = Router(deployment, self._drop_schedule(purpose, ids)).run()
        self.instances += 1
        if self._on_instance is not None:
            self._on_instance(purpose, ids, result)
        return AggregateResult(sum=result.sum, included=tuple(ids[i] for i in result.included))

    def quantization_bound(self, num_clients: int) -> float:
        """Max per-coordinate error of a sum over ``num_clients`` clients (of clipped inputs)."""
        return self.params.encoding(num_clients).quantization_bound(num_clients)

    def _drop_schedule(self, purpose: str, ids: tuple[int, ...]) -> dict[str, list[int]]:
        """Merge the hook's and the scheduled dropouts, translated from ids to indices."""
        index = {client: i for i, client in enumerate(ids)}
        sources = [self._dropouts(purpose, ids) if self._dropouts else {}, self._scheduled or {}]
        self._scheduled = None
        schedule: dict[str, list[int]] = {}
        for source in sources:
            for stage, members in source.items():
                clients = list(members)
                unknown = [c for c in clients if c not in index]
                if unknown:
                    raise ConfigurationError(f"{purpose}: dropout ids {unknown} are not in this instance")
                schedule.setdefault(stage, []).extend(index[c] for c in clients)
        return schedule

    def _instance_seed(self) -> int | None:
        if self._seed is None:
            return None
        return int(np.random.SeedSequence([self._seed, self.instances]).generate_state(1)[0])
