"""Reference predictors for the grid-world: the limits every learned policy is compared to.

* The oracle knows the trajectory's latent style: it returns the expert's own action
  distribution pi(a | s_t, style). Nothing that does not see the style can match it.
* The window-Bayes predictor sees exactly what the model sees, the m-step window of states,
  and returns the exact posterior-predictive action distribution, marginalising the style:

      P(a_t | window) = sum_style P(style | window) * pi(a_t | s_t, style).

  It is Bayes-optimal for the evaluation distribution, which pools *every step of every
  trajectory*. Under that pooling a window's weight is its expected number of occurrences
  per trajectory, not the probability that it occurs once, so

      P(style | window) ∝ P(style) * E[#steps t whose window equals `window` | style].

  - A window with padding belongs to a known step t < m - 1; its first real state is the
    start state, whose distribution does not depend on the style, so only the transitions
    count: E[# | style] ∝ prod_j P(s_{j+1} | s_j, style).
  - A full window may start at any time tau = t - m + 1 in 0..MAX_STEPS - m (the last step
    of a trajectory is at most MAX_STEPS - 1), so its first state enters through its
    expected number of visits at those times, before reaching the target:
      E[# | style] = occupancy_style(s_tau) * prod_j P(s_{j+1} | s_j, style).
    The occupancy is computed exactly by propagating the start distribution through the
    expert's transition matrix, per (target, style), over the capped horizon.

  The target is part of every state and its distribution does not depend on the style, so it
  only selects which tables apply. Transition probabilities include exploration and wall
  bumps (several actions can leave the agent in the same cell).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fedskill.data.gridworld import MAX_STEPS, N_STYLES, STATE_DIM, Expert
from fedskill.data.types import Trajectory
from fedskill.data.windows import stacked_windows


def oracle_action_probs(states: np.ndarray, styles: np.ndarray | int, expert: Expert | None = None) -> np.ndarray:
    """The expert's true action distribution (N, 4) at states (N, 4) under known styles.

    ``styles`` is one style per state, or a single int, as in
    ``oracle_action_probs(trajectory.states, trajectory.style)``.
    """
    expert = expert if expert is not None else Expert()
    styles = np.asarray(styles)
    if styles.min(initial=0) < 0 or styles.max(initial=0) >= N_STYLES:
        raise ValueError(f"styles must be in 0..{N_STYLES - 1}")
    positions, slots = expert.locate(states)
    return expert.policy[styles, slots, positions]


class WindowBayesPredictor:
    """Exact posterior-predictive action distribution given the m-step window of states.

    Construction precomputes, indexed [style, target slot, cell(s)], ``log_transition``
    (log P(s' | s)) and ``log_occupancy`` (log expected visits at the times tau a full window
    can start), in well under a second; ``predict`` is vectorised over windows.
    """

    def __init__(self, expert: Expert | None = None, m: int = 8):
        if not 1 <= m <= MAX_STEPS:
            raise ValueError(f"window length m must be in 1..{MAX_STEPS}, got {m}")
        self.expert = expert if expert is not None else Expert()
        self.m = m
        with np.errstate(divide="ignore"):  # impossible events get log-probability -inf
            self.log_transition = np.log(self.expert.transition)  # (g, t, n, n)
            self.log_occupancy = np.log(self._window_start_occupancy())  # (g, t, n)
        self.log_prior = np.full(N_STYLES, -np.log(N_STYLES))  # styles are drawn uniformly

    def _window_start_occupancy(self) -> np.ndarray:
        """Expected visits to each cell at times 0..MAX_STEPS - m before reaching the target."""
        e = self.expert
        alive = e.transition.copy()
        alive[:, np.arange(len(e.targets)), :, e.targets] = 0.0  # reaching the target ends it
        p = np.broadcast_to(e.start_probs, alive.shape[:3]).copy()  # P(s_tau = s, not done)
        occupancy = np.zeros_like(p)
        for _ in range(MAX_STEPS - self.m + 1):
            occupancy += p
            p = np.matmul(p[..., None, :], alive)[..., 0, :]
        return occupancy

    def _locate(self, windows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cell per window row (0 on padding), target slot per window, and the real-row mask."""
        windows = np.asarray(windows)
        if windows.ndim != 3 or windows.shape[1:] != (self.m, STATE_DIM):
            raise ValueError(f"windows must be (N, {self.m}, {STATE_DIM}), got {windows.shape}")
        real = np.asarray(windows.any(axis=-1))  # an all-zero row is padding: (0, 0) is a wall
        if not real[:, -1].all() or (real[:, :-1] & ~real[:, 1:]).any():
            raise ValueError("padding must be a prefix and the last row of a window real")
        positions = np.zeros(real.shape, dtype=int)
        row_slots = np.full(real.shape, -1)
        positions[real], row_slots[real] = self.expert.locate(windows[real])
        slots = row_slots[:, -1]
        if ((row_slots != slots[:, None]) & real).any():
            raise ValueError("all states of a window must share the target")
        return positions, slots, real

    def _log_joint(self, positions: np.ndarray, slots: np.ndarray, real: np.ndarray) -> np.ndarray:
        """log P(style) + log E[#occurrences of the window | style], shape (g, N)."""
        steps = self.log_transition[:, slots[:, None], positions[:, :-1], positions[:, 1:]]
        log_joint = self.log_prior[:, None] + np.where(real[:, :-1], steps, 0.0).sum(axis=-1)
        full = real[:, 0]
        return log_joint + np.where(full, self.log_occupancy[:, slots, positions[:, 0]], 0.0)

    def _posterior(self, positions: np.ndarray, slots: np.ndarray, real: np.ndarray) -> np.ndarray:
        log_joint = self._log_joint(positions, slots, real)
        best = log_joint.max(axis=0)
        if np.isneginf(best).any():
            raise ValueError("a window is impossible under every style of this expert")
        weights = np.exp(log_joint - best)
        return (weights / weights.sum(axis=0)).T  # (N, g)

    def style_posterior(self, windows: np.ndarray) -> np.ndarray:
        """P(style | window), shape (N, 4), for zero-padded windows (N, m, 4)."""
        return self._posterior(*self._locate(windows))

    def predict(self, windows: np.ndarray) -> np.ndarray:
        """P(a_t | window), shape (N, 4), for zero-padded windows (N, m, 4)."""
        positions, slots, real = self._locate(windows)
        posterior = self._posterior(positions, slots, real)
        policy = self.expert.policy[:, slots, positions[:, -1]]  # (g, N, 4)
        return np.einsum("ng,gna->na", posterior, policy)


# --- the two predictors as a source's references (fedskill.data.types.ReferencePredictor) ---


class OracleReference:
    """``oracle_action_probs`` over the steps of whole trajectories, from their styles."""

    name = "oracle"

    def __init__(self, expert: Expert) -> None:
        self.expert = expert

    def predict(self, trajectories: Sequence[Trajectory], window_length: int) -> np.ndarray:
        probs = []
        for t in trajectories:
            if t.style is None:
                raise ValueError(f"the oracle needs every trajectory's latent style; trajectory {t.id} has none")
            probs.append(oracle_action_probs(t.states, t.style, self.expert))
        return np.concatenate(probs)


class WindowBayesReference:
    """``WindowBayesPredictor`` over the model's windows of whole trajectories."""

    name = "window_bayes"

    def __init__(self, expert: Expert) -> None:
        self.expert = expert
        # One predictor per window length: building one propagates the occupancy over the
        # whole horizon, and every client's test set asks for the same m.
        self._by_length: dict[int, WindowBayesPredictor] = {}

    def predict(self, trajectories: Sequence[Trajectory], window_length: int) -> np.ndarray:
        if window_length not in self._by_length:
            self._by_length[window_length] = WindowBayesPredictor(self.expert, window_length)
        return self._by_length[window_length].predict(stacked_windows(trajectories, window_length))
