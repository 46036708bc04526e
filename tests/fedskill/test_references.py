"""The model's windows and the two reference predictors: the oracle and window-Bayes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from fedskill.data.gridworld import (
    DEFAULT_EXPLORATION,
    FEATURE_SCALE,
    MAX_STEPS,
    N_STYLES,
    Expert,
    generate_gridworld,
)
from fedskill.data.references import WindowBayesPredictor, oracle_action_probs
from fedskill.data.splits import split_trajectories
from fedskill.data.windows import step_windows

EPS = DEFAULT_EXPLORATION
NE_HORIZONTAL = 1


@pytest.fixture(scope="module")
def expert() -> Expert:
    return Expert()


@pytest.fixture(scope="module")
def many_trajectories() -> list:
    """Enough trajectories that common windows occur hundreds of times (about 2 s)."""
    return generate_gridworld(40_000, seed=123)


def state(expert: Expert, row: int, col: int, target: tuple[int, int] = (11, 11)) -> np.ndarray:
    w = expert.world
    return w.features(np.array([w.index[row, col]]), np.array([w.index[target]]))[0]


def padded(m: int, *states: np.ndarray) -> np.ndarray:
    """One window (1, m, 4): zero rows, then the given states."""
    window = np.zeros((1, m, 4), dtype=np.float32)
    window[0, m - len(states) :] = states
    return window


def windows_and_styles(trajectories: list, m: int) -> tuple[np.ndarray, np.ndarray]:
    windows = np.concatenate([step_windows(t.states, m) for t in trajectories])
    styles = np.concatenate([np.full(len(t), t.style) for t in trajectories])
    return windows, styles


def codes(features: np.ndarray) -> np.ndarray:
    """Grid-world features back to small integers (coordinates), one row per leading index."""
    return np.rint(features.reshape(len(features), -1) * FEATURE_SCALE).astype(np.uint8)


def count_distinct(rows: np.ndarray, labels: np.ndarray, n_labels: int) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows of small integers (K, D) and each one's count per label (K, n_labels)."""
    rows = np.ascontiguousarray(rows, dtype=np.uint8)
    # One opaque bytes value per row: much faster to sort than np.unique(..., axis=0).
    as_bytes = rows.view(np.dtype((np.void, rows.shape[1]))).ravel()
    keys, inverse = np.unique(as_bytes, return_inverse=True)
    counts = np.zeros((len(keys), n_labels))
    np.add.at(counts, (inverse.ravel(), labels), 1)
    return keys.view(np.uint8).reshape(len(keys), -1), counts


def assert_frequencies_match(counts: np.ndarray, probs: np.ndarray) -> None:
    """Pearson chi-square test of observed label counts (K, C) against probabilities (K, C).

    Per row, labels with expected count below 5 are pooled into one cell (kept if its expected
    count reaches 5). A cell of probability p contributes (O - E)^2 / E with mean 1 - p and
    variance about 2 (1 - p)^2, so correct probabilities stay within mean + 5 sd.
    """
    expected = probs * counts.sum(axis=1, keepdims=True)
    small = expected < 5
    pooled = [(x * small).sum(axis=1) for x in (counts, expected, probs)]
    kept = pooled[1] >= 5
    observed, expected, probs = (
        np.concatenate([x[~small], p[kept]]) for x, p in zip((counts, expected, probs), pooled)
    )
    assert len(observed) > 500, "too few well-populated cells for a meaningful check"
    chi2 = ((observed - expected) ** 2 / expected).sum()
    mean = (1 - probs).sum()
    assert chi2 < mean + 5 * np.sqrt(2 * mean), (chi2, mean)


# --- windows ---------------------------------------------------------------------------------


def test_step_windows_pads_the_start_with_zeros() -> None:
    states = np.arange(1, 7, dtype=np.float32).reshape(3, 2)
    windows = step_windows(states, 4)
    assert windows.shape == (3, 4, 2) and windows.dtype == np.float32
    assert windows[0].tolist() == [[0, 0], [0, 0], [0, 0], [1, 2]]
    assert windows[2].tolist() == [[0, 0], [1, 2], [3, 4], [5, 6]]
    with pytest.raises(ValueError):
        step_windows(states, 0)


@given(
    states=arrays(
        np.float32,
        st.tuples(st.integers(1, 12), st.integers(1, 4)),
        elements=st.floats(0, 1, width=32),
    ),
    m=st.integers(1, 10),
)
def test_step_window_rows_follow_the_index_rule(states: np.ndarray, m: int) -> None:
    windows = step_windows(states, m)
    for t in range(len(states)):
        for j in range(m):
            source = t - m + 1 + j
            expected = states[source] if source >= 0 else np.zeros(states.shape[1])
            assert np.array_equal(windows[t, j], expected)


# --- oracle ----------------------------------------------------------------------------------


def test_oracle_is_the_expert_distribution(expert: Expert) -> None:
    probs = oracle_action_probs(state(expert, 1, 4)[None], NE_HORIZONTAL, expert)
    assert np.allclose(probs, [[EPS / 4, EPS / 4, EPS / 4, 1 - EPS + EPS / 4]])


@pytest.mark.slow
def test_oracle_matches_sampled_action_frequencies(many_trajectories, expert: Expert) -> None:
    """Per (state, style), the generator's action frequencies follow the oracle."""
    states = np.concatenate([t.states for t in many_trajectories])
    actions = np.concatenate([t.actions for t in many_trajectories])
    styles = np.concatenate([np.full(len(t), t.style) for t in many_trajectories])
    with_style = np.concatenate([codes(states), styles[:, None]], axis=1)
    keys, counts = count_distinct(with_style, actions, 4)
    frequent = counts.sum(axis=1) >= 200
    key_states = (keys[frequent, :4] / FEATURE_SCALE).astype(np.float32)
    assert_frequencies_match(counts[frequent], oracle_action_probs(key_states, keys[frequent, 4].astype(int), expert))


# --- window-Bayes ----------------------------------------------------------------------------


def test_padded_window_posterior_by_hand(expert: Expert) -> None:
    """After a start at (1,4), a move right is the NE-horizontal move and exploration otherwise."""
    predictor = WindowBayesPredictor(expert, m=8)
    window = padded(8, state(expert, 1, 4), state(expert, 1, 5))
    likelihood = np.array([EPS / 4, 1 - EPS + EPS / 4, EPS / 4, EPS / 4])
    posterior = likelihood / likelihood.sum()
    assert np.allclose(predictor.style_posterior(window), posterior)
    # At (1,5) every style moves down except SW-horizontal, which moves left.
    down = posterior[:3].sum() * (1 - EPS + EPS / 4) + posterior[3] * EPS / 4
    left = posterior[3] * (1 - EPS + EPS / 4) + (1 - posterior[3]) * EPS / 4
    assert np.allclose(predictor.predict(window), [[EPS / 4, down, left, EPS / 4]])


def test_start_state_alone_says_nothing_about_the_style(expert: Expert) -> None:
    predictor = WindowBayesPredictor(expert, m=8)
    window = padded(8, state(expert, 1, 4))
    assert np.allclose(predictor.style_posterior(window), 1 / N_STYLES)
    slot, position = expert.target_slot[expert.world.index[11, 11]], expert.world.index[1, 4]
    assert np.allclose(predictor.predict(window), expert.policy[:, slot, position].mean(axis=0))


def test_style_is_hidden_in_the_state_but_shows_in_the_history(expert: Expert) -> None:
    """In the start room the current state leaves the style open; the last 8 states reveal it."""
    trajectories = generate_gridworld(2000, seed=5)
    in_start_room, late = [], []
    for t in trajectories:
        positions, _ = expert.locate(t.states)
        start_room = expert.world.room_of[positions[0]]
        in_start_room.append([expert.world.room_of[p] == start_room for p in positions])
        late.append(np.arange(len(t)) >= 4)
    in_start_room, late = np.concatenate(in_start_room), np.concatenate(late)
    true_style = {}
    for m in (1, 8):
        windows, styles = windows_and_styles(trajectories, m)
        posterior = WindowBayesPredictor(expert, m).style_posterior(windows)
        true_style[m] = posterior[np.arange(len(styles)), styles]
    assert true_style[1][in_start_room].max() < 0.9
    assert true_style[1][in_start_room & late].mean() < 0.6
    assert true_style[8][in_start_room & late].mean() > 0.85


def test_malformed_windows_are_rejected(expert: Expert) -> None:
    predictor = WindowBayesPredictor(expert, m=3)
    s, other_target = state(expert, 1, 4), state(expert, 1, 5, target=(10, 10))
    for bad in (
        padded(3, s, np.zeros(4), s),  # padding in the middle
        padded(3, s, other_target),  # two targets
        padded(3, s)[:, 1:],  # wrong length
        padded(3, s, state(expert, 1, 1)),  # a jump no move can make
    ):
        with pytest.raises(ValueError):
            predictor.predict(bad)


@pytest.mark.parametrize(("m", "min_count"), [(2, 100), (8, 50)])
@pytest.mark.slow
def test_posterior_matches_monte_carlo_style_frequencies(many_trajectories, expert, m, min_count) -> None:
    """Among all steps whose window equals w, styles occur with frequency P(style | w).

    This is the pooled every-step distribution the predictor must be Bayes-optimal for; leaving
    out the occupancy of a full window's first state fails this check by a factor of ~100.
    """
    windows, styles = windows_and_styles(many_trajectories, m)
    keys, counts = count_distinct(codes(windows), styles, N_STYLES)
    frequent = counts.sum(axis=1) >= min_count
    key_windows = (keys[frequent] / FEATURE_SCALE).astype(np.float32).reshape(-1, m, 4)
    posterior = WindowBayesPredictor(expert, m).style_posterior(key_windows)
    assert_frequencies_match(counts[frequent], posterior)


@pytest.mark.slow
def test_occupancy_counts_full_windows_under_the_step_cap() -> None:
    """With heavy exploration half the episodes hit MAX_STEPS. Summed over cells, the
    occupancy is the expected number of times at which a full window may start, that is
    tau = 0..MAX_STEPS - m while the episode runs: E[min(T, MAX_STEPS - m + 1)]."""
    eps, m = 0.9, 8
    expert = Expert(exploration=eps)
    trajectories = generate_gridworld(10_000, seed=7, exploration=eps)
    lengths = np.array([len(t) for t in trajectories])
    assert (lengths == MAX_STEPS).mean() > 0.3
    slots = np.array([expert.locate(t.states[0])[1] for t in trajectories])
    styles = np.array([t.style for t in trajectories])
    window_starts = np.exp(WindowBayesPredictor(expert, m).log_occupancy).sum(axis=-1)
    error = np.minimum(lengths, MAX_STEPS - m + 1) - window_starts[styles, slots]
    assert abs(error.mean()) < 4 * error.std() / np.sqrt(len(error))


def log_loss(probs: np.ndarray, actions: np.ndarray) -> float:
    return float(-np.log(probs[np.arange(len(actions)), actions]).mean())


@pytest.mark.slow
def test_window_bayes_sits_between_the_baselines_and_the_oracle(expert: Expert) -> None:
    train, _, test = split_trajectories(generate_gridworld(3000, seed=11), seed=0)
    actions = np.concatenate([t.actions for t in test])
    losses = {}
    for m in (1, 4, 8):
        windows, _ = windows_and_styles(test, m)
        losses[m] = log_loss(WindowBayesPredictor(expert, m).predict(windows), actions)
    states = np.concatenate([t.states for t in test])
    styles = np.concatenate([np.full(len(t), t.style) for t in test])
    oracle = log_loss(oracle_action_probs(states, styles, expert), actions)

    # Oracle-free baselines fitted on the training split: action frequencies overall and per state.
    train_states = np.concatenate([t.states for t in train])
    train_actions = np.concatenate([t.actions for t in train])
    marginal = np.bincount(train_actions, minlength=4) / len(train_actions)
    keys, counts = count_distinct(codes(train_states), train_actions, 4)
    table = {k.tobytes(): (c + 1) / (c.sum() + 4) for k, c in zip(keys, counts)}  # add-one
    per_state = np.array([table.get(k.tobytes(), np.full(4, 0.25)) for k in codes(states)])
    baselines = {
        "marginal": log_loss(np.tile(marginal, (len(actions), 1)), actions),
        "per-state table": log_loss(per_state, actions),
    }

    assert oracle < losses[8] < losses[4] < losses[1] < min(baselines.values()), (
        oracle,
        losses,
        baselines,
    )
