"""The sepsis source: the icu-sepsis arrays and their semantics, the simulated cohort, and
its exact references checked against Monte Carlo on sampled stays."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import importlib.util
import sys
from pathlib import Path
from typing import get_args

import numpy as np
import pytest
import yaml

from fedskill.data import sepsis_mdp
from fedskill.data.sepsis import (
    ABSORBING,
    ACTION_SPACES,
    BINARY_FEATURES,
    DEATH,
    FEATURE_NAMES,
    LEVELS,
    LOG_ZSCORED_FEATURES,
    N_LIVE,
    RELEASE,
    SURVIVAL,
    ZSCORED_FEATURES,
    SepsisActions,
    SepsisMDP,
    SepsisSource,
    SurvivorPolicyReference,
    cohort_trajectories,
    dynamics_path,
    shipped_mdp,
    simulate_cohort,
)
from fedskill.data.source import SOURCES
from fedskill.data.types import DIED, SURVIVED, SourceUnavailable

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "configs" / "sepsis.yaml"
REQUIREMENTS = ROOT / "requirements" / "sepsis.txt"
# Every test that reads the MDP; without the wheel they say how to install it.
needs_mdp = pytest.mark.needs_mdp  # skipped without the MDP (conftest.py)
IV = ACTION_SPACES["iv"]
# The live state where conditioning on survival moves the clinicians' IV-level distribution
# most (level 1: 0.290 -> 0.259), so that rollouts from it can tell the two apart.
CONDITIONED_STATE = 644
N_ROLLOUTS = 30_000


@pytest.fixture(scope="module")
def mdp() -> SepsisMDP:
    return shipped_mdp()


@pytest.fixture(scope="module")
def rollouts(mdp: SepsisMDP):
    """Stays that all start in CONDITIONED_STATE, recorded for 2 actions only: most outlast
    their record, so the cap is exercised (about 1.5 s)."""
    start = np.zeros_like(mdp.start)
    start[CONDITIONED_STATE] = 1.0
    return simulate_cohort(dataclasses.replace(mdp, start=start), N_ROLLOUTS, seed=2024, max_steps=2)


def within_binomial(counts: np.ndarray, probs: np.ndarray, z: float) -> bool:
    """Every empirical frequency within z binomial standard errors of its probability."""
    n = counts.sum()
    return bool((np.abs(counts / n - probs) <= z * np.sqrt(probs * (1 - probs) / n) + 1e-12).all())


# --- the arrays ---------------------------------------------------------------------------


def test_the_requirement_pins_the_release_whose_arrays_are_checked():
    """requirements/sepsis.txt and fedskill.data.sepsis name the same release; where it is
    installed, it is that release (its arrays' hash is checked on every load)."""
    pins = [line.split()[0] for line in REQUIREMENTS.read_text().splitlines() if line and not line.startswith("#")]
    assert pins == [f"icu-sepsis=={RELEASE}"]
    if importlib.util.find_spec("icu_sepsis") is not None:
        assert importlib.metadata.version("icu-sepsis") == RELEASE


@needs_mdp
def test_the_arrays_are_found_without_importing_the_package():
    path = dynamics_path()
    assert path.name == "dynamics.npz" and path.parent.name == "assets"
    assert "icu_sepsis" not in sys.modules and "gym" not in sys.modules


def test_a_missing_package_says_how_to_install_it(monkeypatch):
    monkeypatch.setattr(sepsis_mdp, "PACKAGE", "no_such_package_here")
    with pytest.raises(SourceUnavailable, match="--no-deps -r requirements/sepsis.txt"):
        dynamics_path()
    with pytest.raises(SourceUnavailable, match="--no-deps -r requirements/sepsis.txt"):
        SepsisSource().check_available()


@needs_mdp
def test_other_arrays_than_the_pinned_releases_are_refused(monkeypatch):
    monkeypatch.setattr(sepsis_mdp, "DYNAMICS_SHA256", "0" * 64)
    with pytest.raises(ValueError, match=f"not the icu-sepsis {RELEASE} MDP"):
        SepsisMDP.load()


@needs_mdp
def test_the_shipped_tables_have_the_documented_semantics(mdp: SepsisMDP):
    """Shapes, end states and distributions are checked on load (SepsisMDP.__post_init__);
    here: what loading must refuse, and the facts docs/sepsis.md states."""
    assert mdp.transition.shape == (716, 25, 716) and mdp.centres.shape == (716, 47)
    assert not mdp.transition.flags.writeable
    assert (mdp.transition[DEATH, :, ABSORBING] == 1).all() and (mdp.transition[SURVIVAL, :, ABSORBING] == 1).all()
    assert not mdp.policy[N_LIVE:].any() and not mdp.centres[N_LIVE:].any()
    assert mdp.start[N_LIVE:].sum() == 0 and (mdp.start[:N_LIVE] == 0).sum() == 1
    assert np.isclose(mdp.start @ mdp.survival, 0.78184, atol=1e-5)
    shared = mdp.centres.copy()
    shared[1] = shared[0]
    with pytest.raises(ValueError, match="share a cluster centre"):
        dataclasses.replace(mdp, centres=shared)
    leaking = mdp.transition.copy()
    leaking[0, 0] = np.eye(716)[ABSORBING]
    with pytest.raises(ValueError, match="only death and survival"):
        dataclasses.replace(mdp, transition=leaking)


@needs_mdp
def test_the_feature_names_are_the_centre_columns(mdp: SepsisMDP):
    """create_rl_table.py's order: 4 "binary", 32 z-scored, 11 log z-scored. The first four
    columns show their shifts; the SOFA column is (almost) affine in the per-state mean SOFA
    score the npz ships separately, and GCS falls as SOFA rises."""
    assert (len(BINARY_FEATURES), len(ZSCORED_FEATURES), len(LOG_ZSCORED_FEATURES)) == (4, 32, 11)
    assert len(set(FEATURE_NAMES)) == 47
    centres = mdp.centres[:N_LIVE].astype(np.float64)
    column = {name: centres[:, FEATURE_NAMES.index(name)] for name in FEATURE_NAMES}
    assert column["gender"].min() >= -0.5 and column["gender"].max() <= 0.5
    assert column["mechvent"].min() == -0.5 and column["mechvent"].max() == 0.5
    assert column["max_dose_vaso"].min() >= -0.5 and column["max_dose_vaso"].max() > 1  # a dose, not binary
    assert np.isclose(column["re_admission"].min(), 0.1) and np.isclose(column["re_admission"].max(), 1.1)
    with np.load(dynamics_path()) as arrays:
        sofa = arrays["sofa_scores"][:N_LIVE]
    assert np.corrcoef(column["SOFA"], sofa)[0, 1] > 0.99
    assert np.corrcoef(column["GCS"], sofa)[0, 1] < -0.5


@needs_mdp
def test_survival_values_solve_the_bellman_equation(mdp: SepsisMDP):
    v, q = mdp.survival, mdp.action_survival
    assert (v[DEATH], v[SURVIVAL]) == (0.0, 1.0)
    assert np.allclose((mdp.policy * q).sum(axis=1)[:N_LIVE], v[:N_LIVE], atol=1e-12)
    assert np.allclose(q, np.einsum("sat,t->sa", mdp.transition, v))
    assert np.allclose(mdp.survivor_policy.sum(axis=1), 1.0)


# --- the cohort ---------------------------------------------------------------------------


@needs_mdp
def test_the_cohort_is_deterministic_in_the_seed_and_follows_the_tables(mdp: SepsisMDP):
    cohort = simulate_cohort(mdp, 400, seed=7, max_steps=5)
    again = simulate_cohort(mdp, 400, seed=7, max_steps=5)
    other = simulate_cohort(mdp, 400, seed=8, max_steps=5)
    assert all(np.array_equal(getattr(cohort, f.name), getattr(again, f.name)) for f in dataclasses.fields(cohort))
    assert not np.array_equal(cohort.states, other.states)

    assert np.array_equal(cohort.lengths, np.minimum(cohort.stay_lengths, 5))
    assert 0 < cohort.truncated.sum() < 400 and set(np.unique(cohort.outcomes)) == {SURVIVED, DIED}
    recorded = np.arange(5)[None, :] < cohort.lengths[:, None]
    assert (cohort.states[recorded] >= 0).all() and (cohort.states[~recorded] == -1).all()
    assert (cohort.actions[~recorded] == -1).all()
    assert (mdp.start[cohort.states[:, 0]] > 0).all()
    assert (mdp.policy[cohort.states[recorded], cohort.actions[recorded]] > 0).all()
    steps = recorded[:, 1:]
    moves = mdp.transition[cohort.states[:, :-1][steps], cohort.actions[:, :-1][steps], cohort.states[:, 1:][steps]]
    assert (moves > 0).all()
    # A stay that ended within its record ended by its last recorded action.
    ended = ~cohort.truncated
    last = cohort.lengths[ended] - 1
    end_state = np.where(cohort.outcomes[ended] == SURVIVED, SURVIVAL, DEATH)
    rows = np.flatnonzero(ended)
    assert (mdp.transition[cohort.states[rows, last], cohort.actions[rows, last], end_state] > 0).all()


@needs_mdp
@pytest.mark.parametrize("actions", ["iv", "joint"])
def test_the_source_gives_the_cohort_as_trajectories(mdp: SepsisMDP, actions: SepsisActions):
    data = SepsisSource(n_trajectories=300, actions=actions, max_steps=20).load(5)
    cohort = simulate_cohort(mdp, 300, seed=5, max_steps=20)
    assert [t.id for t in data.trajectories] == list(range(300))
    for t, states, joint, length, outcome in zip(
        data.trajectories, cohort.states, cohort.actions, cohort.lengths, cohort.outcomes
    ):
        assert t.states.dtype == np.float32 and np.array_equal(t.states, mdp.centres[states[:length]])
        assert np.array_equal(t.actions, joint[:length] // LEVELS if actions == "iv" else joint[:length])
        assert t.outcome == outcome and t.style is None
    note = f"{cohort.truncated.sum()} of 300 stays outlasted their record of 20 actions; their outcome is the stay's"
    assert data.notes == (note,)
    meta = data.metadata
    assert meta.n_features == 47 and meta.segment_length == 4 and meta.evaluation_subset == "survivors"
    assert (meta.n_actions, meta.ordinal_actions) == ((5, True) if actions == "iv" else (25, False))
    survivors = [t.id for t in data.trajectories if t.outcome == SURVIVED]
    assert [t.id for t in meta.evaluated(data.trajectories)] == survivors
    assert [r.name for r in data.references] == ["oracle", "window_bayes"]


def test_the_source_refuses_bad_settings():
    assert set(ACTION_SPACES) == set(get_args(SepsisActions))
    with pytest.raises(ValueError, match="actions"):
        SepsisSource(actions="vaso")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at least 1"):
        SepsisSource(max_steps=0)


# --- the exact references, against Monte Carlo -----------------------------------------------


@needs_mdp
def test_a_survivors_action_follows_the_survivor_policy_even_past_the_record(mdp: SepsisMDP, rollouts):
    """Among the stays from CONDITIONED_STATE that survive, the first action's frequencies are
    pi(a | s) Q(s, a) / V(s), although most of them outlast their 2-action record; and these
    rollouts are enough to reject the unconditioned policy and survival within the record."""
    survived = rollouts.outcomes == SURVIVED
    assert rollouts.truncated[survived].mean() > 0.5
    first = rollouts.actions[survived, 0]
    oracle = SurvivorPolicyReference("oracle", mdp, IV).table[CONDITIONED_STATE]
    iv_counts = np.bincount(first // LEVELS, minlength=LEVELS)
    assert within_binomial(iv_counts, oracle, z=4.0)
    assert within_binomial(np.bincount(first, minlength=25), mdp.survivor_policy[CONDITIONED_STATE], z=4.5)

    unconditioned = IV.marginal(mdp.policy[CONDITIONED_STATE])
    assert not within_binomial(iv_counts, unconditioned, z=4.0)
    within_record = mdp.policy[CONDITIONED_STATE] * mdp.transition[CONDITIONED_STATE, :, SURVIVAL]
    assert not within_binomial(iv_counts, IV.marginal(within_record / within_record.sum()), z=4.0)


@needs_mdp
def test_window_bayes_is_the_survivor_policy_at_the_windows_last_state(mdp: SepsisMDP, rollouts):
    """Second steps of survivors, grouped by their window of m = 2 states (CONDITIONED_STATE,
    s_1): at every frequent window the action frequencies are the window-Bayes prediction,
    which is the survivor policy at s_1 and the oracle's prediction."""
    survivors = [t for t in cohort_trajectories(mdp, rollouts, IV) if t.outcome == SURVIVED and len(t) == 2]
    oracle, window_bayes = (SurvivorPolicyReference(name, mdp, IV) for name in ("oracle", "window_bayes"))
    predicted = window_bayes.predict(survivors, 2).reshape(len(survivors), 2, LEVELS)[:, 1]
    assert np.array_equal(predicted, oracle.predict(survivors, 2).reshape(len(survivors), 2, LEVELS)[:, 1])
    second_state = mdp.locate(np.stack([t.states[1] for t in survivors]))
    second_action = np.array([t.actions[1] for t in survivors])
    windows, counts = np.unique(second_state, return_counts=True)
    frequent = windows[counts >= 400]
    assert len(frequent) >= 5
    for state in frequent:
        at = second_state == state
        assert np.allclose(predicted[at], mdp.survivor_policy[state] @ np.eye(LEVELS)[IV.of_joint])
        assert within_binomial(np.bincount(second_action[at], minlength=LEVELS), predicted[at][0], z=4.5)


def calibration_z(survivors: list, predicted: np.ndarray, n_actions: int) -> np.ndarray:
    """Per action: (times taken - sum of predicted probabilities) / its standard error."""
    taken = np.eye(n_actions)[np.concatenate([t.actions for t in survivors])]
    return (taken - predicted).sum(axis=0) / np.sqrt((predicted * (1 - predicted)).sum(axis=0))


@needs_mdp
def test_the_references_are_calibrated_over_a_whole_survivor_cohort(mdp: SepsisMDP):
    """Over every survivor step of a cohort (default start, the 20-action record), the actions
    taken minus the predicted probabilities sum to zero within their standard error, per
    action: the reference is each step's exact conditional distribution, so every term has
    mean zero given the stay so far. Predicting the vasopressor level's distribution as the
    IV level's is far outside."""
    data = SepsisSource(n_trajectories=2000).load(11)
    survivors = data.metadata.evaluated(data.trajectories)
    for reference in data.references:
        predicted = reference.predict(survivors, 4)
        assert predicted.shape == (sum(map(len, survivors)), LEVELS) and np.allclose(predicted.sum(axis=1), 1.0)
        assert np.abs(calibration_z(survivors, predicted, LEVELS)).max() < 4.0
    vaso = dataclasses.replace(IV, of_joint=ACTION_SPACES["joint"].of_joint % LEVELS)
    misplaced = SurvivorPolicyReference("oracle", mdp, vaso).predict(survivors, 4)
    assert np.abs(calibration_z(survivors, misplaced, LEVELS)).max() > 10.0


@needs_mdp
def test_the_references_refuse_what_they_are_not_exact_for(mdp: SepsisMDP):
    data = SepsisSource(n_trajectories=50).load(3)
    died = next(t for t in data.trajectories if t.outcome == DIED)
    survived = next(t for t in data.trajectories if t.outcome == SURVIVED)
    for reference in data.references:
        with pytest.raises(ValueError, match="survivors only"):
            reference.predict([survived, died], 4)
        with pytest.raises(ValueError, match="window length"):
            reference.predict([survived], 0)
    padding = np.zeros((1, 47), dtype=np.float32)
    nudged = mdp.centres[:1] + np.float32(1e-3)
    for features in (padding, nudged):
        with pytest.raises(ValueError, match="not the cluster centre"):
            mdp.locate(features)


# --- the configuration --------------------------------------------------------------------


def test_the_config_names_this_source_and_the_papers_sepsis_row():
    raw = yaml.safe_load(CONFIG.read_text())
    data = raw["data"]
    assert SOURCES[data["source"]] is SepsisSource
    assert SepsisSource(**data["sepsis"]) == SepsisSource()  # the defaults are the paper's
    assert data["segment_length"] == SepsisSource().metadata.segment_length
    assert (raw["model"]["prototypes"], raw["model"]["dim"]) == (30, 64)
    loss = raw["loss"]
    assert (loss["l1"], loss["l2"], loss["l3"], loss["d_min"]) == (0.20, 0.15, 0.05, 1.0)
    assert (raw["federation"]["batch_size"], raw["federation"]["clients"], raw["federation"]["clusters"]) == (64, 3, 30)
