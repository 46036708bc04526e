"""The sepsis cohort (paper section 4.1.1), simulated from the icu-sepsis MDP.

The FedSkill paper uses sepsis stays extracted from MIMIC-III, which needs credentialed
access. The icu-sepsis MDP was built from that same cohort; we sample the clinicians'
demonstrations from it (``fedskill.data.sepsis_mdp``). The features of a step are its
state's cluster centre.

Because features identify the state (the 713 centres are distinct) and the clinicians'
policy is Markov, the best possible prediction of a survivor's action is known exactly:
see ``SurvivorPolicyReference``. Everything here is plain numpy, determined by the seed:
this is simulated benchmark data, not a secret.

This module is the source (``SepsisSource``): the stays as trajectories, their exact
references, and the MDP as ``Dynamics``. The MDP, its constants and the sampler of the stays
are in ``fedskill.data.sepsis_mdp``; the public names used elsewhere are importable from
here too, but the code reads them there, so patch them there.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar, get_args

import numpy as np

from fedskill.data.sepsis_mdp import (
    ABSORBING,
    ACTION_SPACES,
    BINARY_FEATURES,
    DEATH,
    DEFAULT_MAX_STEPS,
    FEATURE_NAMES,
    LEVELS,
    LOG_ZSCORED_FEATURES,
    N_JOINT_ACTIONS,
    N_LIVE,
    N_STATES,
    RELEASE,
    SURVIVAL,
    ZSCORED_FEATURES,
    ActionSpace,
    Cohort,
    RowSampler,
    SepsisActions,
    SepsisMDP,
    dynamics_path,
    shipped_mdp,
    simulate_cohort,
)
from fedskill.data.types import SURVIVED, Dynamics, SourceData, SourceMetadata, SourceOffer, Trajectory

__all__ = [
    "ABSORBING",
    "ACTION_SPACES",
    "BINARY_FEATURES",
    "DEATH",
    "DEFAULT_MAX_STEPS",
    "DEFAULT_N_TRAJECTORIES",
    "FEATURE_NAMES",
    "LEVELS",
    "LOG_ZSCORED_FEATURES",
    "N_JOINT_ACTIONS",
    "N_LIVE",
    "N_STATES",
    "RELEASE",
    "SEGMENT_LENGTH",
    "SURVIVAL",
    "ZSCORED_FEATURES",
    "ActionSpace",
    "Cohort",
    "RowSampler",
    "SepsisActions",
    "SepsisDynamics",
    "SepsisMDP",
    "SepsisSource",
    "SurvivorPolicyReference",
    "cohort_trajectories",
    "dynamics_path",
    "shipped_mdp",
    "simulate_cohort",
]

DEFAULT_N_TRAJECTORIES = 11419  # the paper's Table 1
SEGMENT_LENGTH = 4  # the paper's m for sepsis (section 4.1.1)


def cohort_trajectories(mdp: SepsisMDP, cohort: Cohort, actions: ActionSpace) -> list[Trajectory]:
    """The stays as trajectories: cluster-centre features, action ids of ``actions``, outcome."""
    return [
        Trajectory(
            id=i,
            states=mdp.centres[cohort.states[i, :length]],
            actions=actions.of_joint[cohort.actions[i, :length]].astype(np.int64),
            outcome=int(cohort.outcomes[i]),
        )
        for i, length in enumerate(cohort.lengths)
    ]


@dataclass(frozen=True, eq=False)
class SurvivorPolicyReference:
    """The exact action distribution of a survivor's step: the oracle and window-Bayes at once.

    Oracle: given the state and that the stay ends in survival, the clinician's action has
    P(a | s_t, survival) = pi(a | s_t) Q(s_t, a) / V(s_t) (``SepsisMDP.survivor_policy``):
    the policy is Markov, so the history before s_t says nothing more about a_t, and by the
    Markov property survival depends on the past only through (s_t, a_t). The record cap
    changes nothing: whether step t is recorded depends on the past only, and the outcome is
    that of the whole stay. For the ``iv`` actions the joint distribution is conditioned
    first, then summed over the vasopressor levels.

    Window-Bayes: the model sees the window of the last m states. Its last row is s_t, and
    the centres are distinct, so the window identifies s_t; the earlier rows add nothing, for
    the same Markov reason. Pooling the steps of all survivors weights a window by how often
    it occurs, but every occurrence has the same action distribution, so the Bayes-optimal
    prediction is the oracle's, exactly. The two rows of the metrics table coincide here
    (unlike the grid-world, where the oracle knows a latent style the window only hints at).

    Defined on survivors only, the paper's evaluation subset; refuses other trajectories.
    """

    name: str
    mdp: SepsisMDP
    actions: ActionSpace

    @cached_property
    def table(self) -> np.ndarray:
        """(713, A): the prediction at each live state."""
        return self.actions.marginal(self.mdp.survivor_policy)

    def predict(self, trajectories: Sequence[Trajectory], window_length: int) -> np.ndarray:
        if window_length < 1:
            raise ValueError(f"window length must be at least 1, got {window_length}")
        others = [t.id for t in trajectories if t.outcome != SURVIVED]
        if others:
            raise ValueError(f"{self.name} is exact for survivors only; not survivors: {others[:5]}")
        return self.table[self.mdp.locate(np.concatenate([t.states for t in trajectories]))]


@dataclass(frozen=True, eq=False)
class SepsisDynamics:
    """The MDP as ``fedskill.data.types.Dynamics``, from its public d_0: a world state is the
    MDP's state id, an episode ends at death or survival, or after ``horizon`` actions (the
    cohort's record cap). An action of the ``iv`` space fixes the IV-fluid level only; the
    vasopressor level is drawn as the clinicians chose it at that state and fluid level
    (uniform where they never chose that fluid level there)."""

    mdp: SepsisMDP
    actions: ActionSpace
    horizon: int

    @cached_property
    def joint_sampler(self) -> RowSampler:
        """Draws the joint action, row A s + a for live state s and action id a."""
        chosen = self.actions.of_joint[None, :] == np.arange(len(self.actions.names))[:, None]  # (A, 25)
        clinicians = self.mdp.policy[:N_LIVE, None, :] * chosen  # (713, A, 25)
        mass = clinicians.sum(-1, keepdims=True)
        uniform = np.broadcast_to(chosen / chosen.sum(-1, keepdims=True), clinicians.shape)
        table = np.where(mass > 0, clinicians / np.where(mass > 0, mass, 1.0), uniform)
        return RowSampler.of(table.reshape(-1, N_JOINT_ACTIONS))

    def reset(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.choice(N_STATES, size=n, p=self.mdp.start)

    def step(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        joint = self.joint_sampler.draw(states * len(self.actions.names) + actions, rng)
        following = self.mdp.transition_sampler.draw(states * N_JOINT_ACTIONS + joint, rng)
        return following, following >= N_LIVE

    def features(self, states: np.ndarray) -> np.ndarray:
        return self.mdp.centres[states]


@dataclass(frozen=True)
class SepsisSource:
    """Clinician demonstrations from the icu-sepsis MDP; trains on every stay, evaluates on survivors."""

    # The MDP, and the stays that ended in death: ACIL's negatives, for training only.
    offers: ClassVar[frozenset[SourceOffer]] = frozenset({"dynamics", "negatives"})
    n_trajectories: int = DEFAULT_N_TRAJECTORIES
    actions: SepsisActions = "iv"
    max_steps: int = DEFAULT_MAX_STEPS  # actions recorded per stay (see DEFAULT_MAX_STEPS)

    def __post_init__(self) -> None:
        if self.n_trajectories < 1 or self.max_steps < 1:
            raise ValueError("n_trajectories and max_steps must be at least 1")
        if self.actions not in get_args(SepsisActions):
            raise ValueError(f"actions must be one of {get_args(SepsisActions)}, got {self.actions!r}")

    def check_available(self) -> None:
        dynamics_path()

    @property
    def metadata(self) -> SourceMetadata:
        space = ACTION_SPACES[self.actions]
        return SourceMetadata(
            feature_names=FEATURE_NAMES,
            action_names=space.names,
            ordinal_actions=space.ordinal,
            segment_length=SEGMENT_LENGTH,
            evaluation_subset="survivors",
        )

    def dynamics(self) -> Dynamics:
        return SepsisDynamics(shipped_mdp(), ACTION_SPACES[self.actions], self.max_steps)

    def load(self, seed: int) -> SourceData:
        mdp = shipped_mdp()
        cohort = simulate_cohort(mdp, self.n_trajectories, seed, self.max_steps)
        space = ACTION_SPACES[self.actions]
        return SourceData(
            trajectories=tuple(cohort_trajectories(mdp, cohort, space)),
            metadata=self.metadata,
            references=tuple(SurvivorPolicyReference(name, mdp, space) for name in ("oracle", "window_bayes")),
            notes=(
                f"{int(cohort.truncated.sum())} of {self.n_trajectories} stays outlasted their record of "
                f"{self.max_steps} actions; their outcome is the stay's",
            ),
            dynamics=self.dynamics(),
        )
