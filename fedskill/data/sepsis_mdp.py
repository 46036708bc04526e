"""The icu-sepsis MDP, from which the sepsis cohort is simulated, and the simulation.

The icu-sepsis MDP (Choudhary, Gupta and Thomas, RLC 2024; MIT licence) was built from the
MIMIC-III sepsis cohort (the AI Clinician extraction of Komorowski et al., 2018): k-means
states over 47 normalised patient features, 25 joint actions (5 IV-fluid x 5 vasopressor
dose levels per 4-hour step), transition probabilities and the clinicians' policy estimated
from the records. ``SepsisMDP`` holds those tables, checked for the semantics used here, and
what follows from them: each state's probability of survival and the survivors' policy.
``simulate_cohort`` samples the clinicians' stays: start from d_0, act by the clinician
policy, step by the transition table until death or survival.

The arrays are read from the wheel's ``envs/assets/dynamics.npz`` without importing the
``icu_sepsis`` package, whose ``__init__`` imports gym and gymnasium only to register
environments; ``requirements/sepsis.txt`` installs the wheel without its dependencies.
"""

from __future__ import annotations

import hashlib
import importlib.util
import io
from dataclasses import dataclass
from functools import cache, cached_property
from pathlib import Path
from typing import Literal

import numpy as np

from fedskill.data.types import DIED, SURVIVED, SourceUnavailable

PACKAGE = "icu_sepsis"
RELEASE = "2.0.1"  # the release requirements/sepsis.txt pins
DYNAMICS_FILE = ("envs", "assets", "dynamics.npz")  # inside the installed package directory
# The arrays of that release (also those of the upstream repository's main branch): the data
# and every number in docs/sepsis.md follow from them.
DYNAMICS_SHA256 = "36498f924c693c6be7ae18f3ce9e1a8e48d41f80f2cc553b3993b1373c8a9109"
INSTALL = "pip install --no-deps -r requirements/sepsis.txt"

N_STATES = 716
N_LIVE = 713  # states 0..712 are patients under treatment
DEATH, SURVIVAL, ABSORBING = 713, 714, 715  # the two outcomes, then the state both lead to
LEVELS = 5  # dose levels per drug; joint action = LEVELS * fluid_level + vasopressor_level
N_JOINT_ACTIONS = LEVELS * LEVELS

# The 47 state features in the column order of ``state_cluster_centers``: the column lists
# of icu-sepsis' create_rl_table.py. The centres live in the space that was clustered:
# "binary" columns minus 0.5 (max_dose_vaso is in fact a continuous dose, so only shifted),
# re_admission shifted by a further +0.6, z-scores, z-scores of log(x + 0.1), and
# input_4hourly's log z-score doubled. max_dose_vaso and input_4hourly are the doses of the
# same 4-hour step, i.e. of the action; here they are cluster averages, so an action is
# still drawn from the policy of the cluster, not read off its features.
BINARY_FEATURES = ("gender", "mechvent", "max_dose_vaso", "re_admission")
ZSCORED_FEATURES = (
    "age", "Weight_kg", "GCS", "HR", "SysBP", "MeanBP", "DiaBP", "RR", "Temp_C", "FiO2_1",
    "Potassium", "Sodium", "Chloride", "Glucose", "Magnesium", "Calcium", "Hb", "WBC_count",
    "Platelets_count", "PTT", "PT", "Arterial_pH", "paO2", "paCO2", "Arterial_BE", "HCO3",
    "Arterial_lactate", "SOFA", "SIRS", "Shock_Index", "PaO2_FiO2", "cumulated_balance",
)  # fmt: skip
LOG_ZSCORED_FEATURES = (
    "SpO2", "BUN", "Creatinine", "SGOT", "SGPT", "Total_bili", "INR",
    "input_total", "input_4hourly", "output_total", "output_4hourly",
)  # fmt: skip
FEATURE_NAMES = BINARY_FEATURES + ZSCORED_FEATURES + LOG_ZSCORED_FEATURES

# The AI Clinician extraction records a stay in at most 20 steps of 4 hours (80 hours
# around the presumed onset of sepsis); the FedSkill paper gives no length. In the MDP a
# stay can last longer (self-transitions), so a record stops after this many actions
# while the simulation runs on to the stay's outcome, as the 90-day mortality of a real
# stay is known after its record ends. This cuts 11% of the stays (docs/sepsis.md).
DEFAULT_MAX_STEPS = 20

SepsisActions = Literal["iv", "joint"]


@dataclass(frozen=True, eq=False)
class ActionSpace:
    """The action ids trajectories carry, as a function of the MDP's joint action."""

    names: tuple[str, ...]
    of_joint: np.ndarray  # (25,) the action id of each joint action
    ordinal: bool

    def marginal(self, joint_probs: np.ndarray) -> np.ndarray:
        """Probabilities (..., 25) over joint actions as probabilities (..., A) over these."""
        return joint_probs @ np.eye(len(self.names))[self.of_joint]


_JOINT = np.arange(N_JOINT_ACTIONS)
ACTION_SPACES: dict[SepsisActions, ActionSpace] = {
    # The paper's 5 actions: the IV-fluid level, marginal over the vasopressor level.
    "iv": ActionSpace(tuple(f"IV fluid level {f}" for f in range(LEVELS)), _JOINT // LEVELS, ordinal=True),
    # All 25: a grid of two doses, which no single order ranks.
    "joint": ActionSpace(
        tuple(f"IV fluid level {f}, vasopressor level {v}" for f in range(LEVELS) for v in range(LEVELS)),
        _JOINT,
        ordinal=False,
    ),
}


def dynamics_path() -> Path:
    """The MDP's arrays in the installed icu-sepsis wheel.

    ``find_spec`` of a top-level name locates the package without executing its
    ``__init__``; ``importlib.resources.files`` and ``find_spec`` of a submodule would run
    it, and with it ``import gym``.
    """
    spec = importlib.util.find_spec(PACKAGE)
    locations = [] if spec is None or spec.submodule_search_locations is None else spec.submodule_search_locations
    for location in locations:
        path = Path(location, *DYNAMICS_FILE)
        if path.is_file():
            return path
    raise SourceUnavailable(f"the icu-sepsis MDP is not installed: {INSTALL}")


@dataclass(frozen=True, eq=False)
class RowSampler:
    """Inverse-CDF draws from the rows of a table of distributions, reading only each row's
    nonzero entries (at most 213 of the transition table's 716 columns)."""

    support: np.ndarray  # (rows, W) each row's columns of positive probability, in order, then padding
    cdf: np.ndarray  # (rows, W) cumulative probabilities over the support, 1.0 from the last one on

    @classmethod
    def of(cls, probs: np.ndarray) -> RowSampler:
        """For probabilities (rows, K), every row a distribution."""
        rows, columns = np.nonzero(probs > 0)  # row-major: by row, then by column
        counts = np.bincount(rows, minlength=len(probs))
        place = np.arange(len(rows)) - np.repeat(np.cumsum(counts) - counts, counts)
        support = np.zeros((len(probs), counts.max()), dtype=np.int64)
        support[rows, place] = columns
        kept = np.zeros(support.shape)
        kept[rows, place] = probs[rows, columns]
        cdf = np.cumsum(kept, axis=1)
        # x / x is exactly 1, so the last positive entry's cdf (and the padding's) is 1.0 even
        # when a row sums to slightly below 1: a uniform u < 1 never passes it.
        cdf /= cdf[:, -1:]
        return cls(support, cdf)

    def draw(self, rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One column per entry of ``rows``, from its row's distribution."""
        position = (self.cdf[rows] <= rng.random(len(rows))[:, None]).sum(axis=1)
        return self.support[rows, position]


@dataclass(frozen=True, eq=False)
class SepsisMDP:
    """The icu-sepsis tables the cohort is sampled from, checked for the semantics used here."""

    transition: np.ndarray  # (716, 25, 716) P(s' | s, a)
    policy: np.ndarray  # (716, 25) the clinicians' pi(a | s); rows of the three end states are 0
    centres: np.ndarray  # (716, 47) float32 features of each state; the end states' rows are 0
    start: np.ndarray  # (716,) d_0

    def __post_init__(self) -> None:
        shapes = {
            "transition": (N_STATES, N_JOINT_ACTIONS, N_STATES),
            "policy": (N_STATES, N_JOINT_ACTIONS),
            "centres": (N_STATES, len(FEATURE_NAMES)),
            "start": (N_STATES,),
        }
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, expected {shape}")
        live = slice(0, N_LIVE)
        if not np.allclose(self.transition.sum(axis=-1), 1.0) or not np.allclose(self.policy[live].sum(axis=1), 1.0):
            raise ValueError("transition and live-state policy rows must be distributions")
        if not np.isclose(self.start.sum(), 1.0) or self.start[N_LIVE:].any():
            raise ValueError("d_0 must be a distribution over the live states")
        if self.transition[live, :, ABSORBING].any() or not (self.transition[N_LIVE:, :, ABSORBING] == 1.0).all():
            raise ValueError(f"only death and survival may lead to {ABSORBING}, and they always must")
        if len(self._state_of_centre) != N_LIVE:
            raise ValueError("two live states share a cluster centre: features would not identify the state")
        if not (self.survival[live] > 0).all():
            raise ValueError("a live state from which survival is impossible")

    @classmethod
    def load(cls) -> SepsisMDP:
        """The MDP as shipped in icu-sepsis 2.0.1 (``dynamics_path``), read-only."""
        path = dynamics_path()
        raw = path.read_bytes()
        if hashlib.sha256(raw).hexdigest() != DYNAMICS_SHA256:
            raise ValueError(f"{path} is not the icu-sepsis {RELEASE} MDP: {INSTALL}")
        with np.load(io.BytesIO(raw)) as arrays:  # r_mat is not needed
            tables = {
                "transition": arrays["tx_mat"],
                "policy": arrays["expert_policy"],
                "centres": arrays["state_cluster_centers"].astype(np.float32),
                "start": arrays["d_0"],
            }
        for table in tables.values():
            table.flags.writeable = False  # shared by every reference built on it (``shipped_mdp``)
        return cls(**tables)

    @cached_property
    def _state_of_centre(self) -> dict[bytes, int]:
        return {row.tobytes(): s for s, row in enumerate(self.centres[:N_LIVE])}

    def locate(self, features: np.ndarray) -> np.ndarray:
        """The live state (N,) of each feature row (N, 47); raises on a row that is no centre."""
        rows = np.ascontiguousarray(features, dtype=np.float32)
        if rows.ndim != 2 or rows.shape[1] != len(FEATURE_NAMES):
            raise ValueError(f"features must be (N, {len(FEATURE_NAMES)}), got {rows.shape}")
        try:
            return np.array([self._state_of_centre[row.tobytes()] for row in rows], dtype=np.int64)
        except KeyError:
            raise ValueError("a feature row is not the cluster centre of any live state") from None

    @cached_property
    def policy_sampler(self) -> RowSampler:
        """Draws a_t ~ pi(. | s_t), row s for live state s."""
        return RowSampler.of(self.policy[:N_LIVE])

    @cached_property
    def transition_sampler(self) -> RowSampler:
        """Draws s_t+1 ~ P(. | s_t, a_t), row 25 s + a for live state s."""
        return RowSampler.of(self.transition[:N_LIVE].reshape(N_LIVE * N_JOINT_ACTIONS, N_STATES))

    @cached_property
    def survival(self) -> np.ndarray:
        """V(s) = P(the stay ends in survival | s) under the clinicians' policy, (716,).

        For live s, V(s) = sum_s' P_pi(s' | s) V(s') with V(survival) = 1 and V(death) = 0:
        one linear solve over the 713 live states (every live state reaches an end state,
        so I - P_pi restricted to them is invertible)."""
        chain = np.einsum("sa,sat->st", self.policy[:N_LIVE], self.transition[:N_LIVE])
        value = np.zeros(N_STATES)
        value[SURVIVAL] = 1.0
        value[:N_LIVE] = np.linalg.solve(np.eye(N_LIVE) - chain[:, :N_LIVE], chain[:, SURVIVAL])
        return value

    @cached_property
    def action_survival(self) -> np.ndarray:
        """Q(s, a) = P(survival | s, a) = sum_s' P(s' | s, a) V(s'), (716, 25)."""
        return self.transition @ self.survival

    @cached_property
    def survivor_policy(self) -> np.ndarray:
        """P(a_t | s_t, the stay ends in survival) = pi(a | s) Q(s, a) / V(s), (713, 25)."""
        live = slice(0, N_LIVE)
        return self.policy[live] * self.action_survival[live] / self.survival[live, None]


@cache
def shipped_mdp() -> SepsisMDP:
    """``SepsisMDP.load()`` once per process: the tables never change and take seconds to read."""
    return SepsisMDP.load()


@dataclass(frozen=True, eq=False)
class Cohort:
    """Simulated stays as state and joint-action ids: stay i's record is
    ``states[i, :lengths[i]]`` and ``actions[i, :lengths[i]]`` (-1 after it)."""

    states: np.ndarray  # (n, max_steps) int64
    actions: np.ndarray  # (n, max_steps) int64, joint actions
    lengths: np.ndarray  # (n,) recorded actions: min(stay_lengths, max_steps)
    stay_lengths: np.ndarray  # (n,) actions until the stay ended, past the cap too
    outcomes: np.ndarray  # (n,) SURVIVED or DIED

    @property
    def truncated(self) -> np.ndarray:
        """(n,) bool: the stay outlasted its record."""
        return self.stay_lengths > self.lengths


def simulate_cohort(mdp: SepsisMDP, n: int, seed: int, max_steps: int = DEFAULT_MAX_STEPS) -> Cohort:
    """Sample n stays from d_0 under the clinicians' policy, all at once, one step at a time.

    Each stay runs until death or survival; only its first ``max_steps`` actions are recorded.
    """
    if n < 0 or max_steps < 1:
        raise ValueError(f"need n >= 0 and max_steps >= 1, got n={n}, max_steps={max_steps}")
    rng = np.random.default_rng(seed)
    current = rng.choice(N_STATES, size=n, p=mdp.start)
    states = np.full((n, max_steps), -1, dtype=np.int64)
    actions = np.full((n, max_steps), -1, dtype=np.int64)
    stay_lengths = np.zeros(n, dtype=np.int64)
    active = np.arange(n)
    t = 0
    while len(active):  # ends: every live state reaches death or survival (SepsisMDP checks)
        here = current[active]
        chosen = mdp.policy_sampler.draw(here, rng)
        if t < max_steps:
            states[active, t], actions[active, t] = here, chosen
        current[active] = mdp.transition_sampler.draw(here * N_JOINT_ACTIONS + chosen, rng)
        stay_lengths[active] = t + 1
        active = active[current[active] < N_LIVE]
        t += 1
    return Cohort(
        states=states,
        actions=actions,
        lengths=np.minimum(stay_lengths, max_steps),
        stay_lengths=stay_lengths,
        outcomes=np.where(current == SURVIVAL, SURVIVED, DIED),
    )
