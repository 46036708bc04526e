"""Part 3, one trajectory step by step (the paper's Figure 5 c-d).

For one of the site's trajectories: the features that change most over it, the expert's and
the model's action at each step, its segments (length m, as training cut them), and for each
segment the skill weights, the similarity shares over the prototypes that make its skill
embedding (``ModelOutput.similarity`` at the segment's last step; they sum to 1). Each
segment's background is coloured by the action summary of its top prototype, the one with
the largest weight, and a line per segment names its top ``TOP_WEIGHTS`` prototypes:
"segment 2 (steps 9-16): 41% prototype 7 (right), ...".

Which trajectory, when ``--trajectory`` does not say: among the site's test trajectories the
metrics are computed on, the one whose segments have the most distinct top prototypes (the
most changes of skill to read), then the shortest, then the lowest id.

The features drawn are the ``MAX_FEATURES`` whose min-max scaled values span the widest range
over the trajectory (ties: column order), scaled as in the heat maps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from fedskill.data.types import Trajectory
from fedskill.data.windows import step_windows
from fedskill.explain.actions import action_label, action_statistic, colour_of
from fedskill.explain.site import Site

MAX_FEATURES = 4
LINE_STYLES = ("-", "--", "-.", ":")  # one per feature drawn
TOP_WEIGHTS = 3
DEFAULT_RULE = (
    "the site's test trajectory whose segments have the most distinct top prototypes, then the shortest, "
    "then the lowest id"
)


@dataclass(frozen=True, eq=False)
class TrajectoryExplanation:
    trajectory: Trajectory
    part: str  # the site's data it belongs to: "test", "training" or "validation"
    chosen_by: str  # how it was chosen: the flag, or DEFAULT_RULE
    windows: np.ndarray  # (T, m, d): each step's window, the model's input
    predicted: np.ndarray  # (T,): the model's most probable action at each step
    bounds: np.ndarray  # (S, 2): each segment's [start, stop) steps
    weights: np.ndarray  # (S, k): the skill weights at each segment's last step, rows sum to 1
    representations: np.ndarray  # (S, h): each segment's representation
    features: np.ndarray  # the feature columns drawn

    @property
    def top(self) -> np.ndarray:
        """(S,): each segment's top prototype (ties: the lower index)."""
        return self.weights.argmax(1)

    @property
    def segment_windows(self) -> np.ndarray:
        """(S, m, d): each segment's last-step window."""
        return self.windows[self.bounds[:, 1] - 1]


def segment_bounds(length: int, m: int) -> np.ndarray:
    """(S, 2): the [start, stop) steps of a trajectory's non-overlapping segments."""
    starts = np.arange(0, length, m)
    return np.stack([starts, np.minimum(starts + m, length)], axis=1)


def _run_model(site: Site, windows: np.ndarray):
    with torch.no_grad():
        return site.model(torch.from_numpy(windows))


def segment_top_prototypes(site: Site, trajectories: list[Trajectory]) -> list[np.ndarray]:
    """Each trajectory's top prototype per segment (at its last step), in one pass of the model."""
    ends = [step_windows(t.states, site.m)[segment_bounds(len(t), site.m)[:, 1] - 1] for t in trajectories]
    top = _run_model(site, np.concatenate(ends)).similarity.argmax(-1).numpy()
    return np.split(top, np.cumsum([len(e) for e in ends])[:-1])


def default_trajectory(site: Site) -> Trajectory:
    """``DEFAULT_RULE``."""
    candidates = site.evaluated_test_trajectories or site.client.test_trajectories
    tops = segment_top_prototypes(site, candidates)
    keys = [(-len(set(top.tolist())), len(t), t.id) for t, top in zip(candidates, tops)]
    return candidates[keys.index(min(keys))]


def shown_features(site: Site, states: np.ndarray) -> np.ndarray:
    spans = np.ptp(site.scaled(states), axis=0)
    return np.argsort(-spans, kind="stable")[:MAX_FEATURES]


def explain_trajectory(site: Site, trajectory_id: int | None) -> TrajectoryExplanation:
    if trajectory_id is None:
        trajectory, part, chosen_by = default_trajectory(site), "test", DEFAULT_RULE
    else:
        (trajectory, part), chosen_by = site.trajectory(trajectory_id), "--trajectory"
    windows = step_windows(trajectory.states, site.m)
    output = _run_model(site, windows)
    bounds = segment_bounds(len(trajectory), site.m)
    last = bounds[:, 1] - 1
    return TrajectoryExplanation(
        trajectory=trajectory,
        part=part,
        chosen_by=chosen_by,
        windows=windows,
        predicted=output.logits.argmax(-1).numpy(),
        bounds=bounds,
        weights=output.similarity[last].double().numpy(),
        representations=output.representation[last].double().numpy(),
        features=shown_features(site, trajectory.states),
    )


def prototype_labels(site: Site) -> list[str]:
    """Each prototype's action summary (of its own segment), as the lines and figures name it."""
    statistics = action_statistic(site.train_window_actions[site.prototype_segments], site.metadata.ordinal_actions)
    return [action_label(value, site.metadata) for value in statistics]


def segment_lines(explanation: TrajectoryExplanation, labels: list[str]) -> list[str]:
    """One line per segment: its steps (from 1) and its top prototypes with their weights."""
    lines = []
    for s, ((start, stop), weights) in enumerate(zip(explanation.bounds.tolist(), explanation.weights)):
        top = np.argsort(-weights, kind="stable")[:TOP_WEIGHTS]
        shares = ", ".join(f"{weights[i]:.0%} prototype {i} ({labels[i]})" for i in top)
        steps = f"steps {start + 1}-{stop}" if stop > start + 1 else f"step {stop}"
        lines.append(f"segment {s + 1} ({steps}): {shares}")
    return lines


def _prototype_colour(i: int):
    palette = colormaps["tab20"]
    return palette(i % palette.N)


def trajectory_figure(site: Site, explanation: TrajectoryExplanation, labels: list[str]) -> Figure:
    metadata = site.metadata
    trajectory = explanation.trajectory
    steps = np.arange(1, len(trajectory) + 1)
    lines = segment_lines(explanation, labels)
    fig = Figure(figsize=(11, 7.6 + 0.16 * len(lines)), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(4, 1, height_ratios=[2.4, 1.8, 2.4, 0.1 + 0.16 * len(lines)])
    features_ax = fig.add_subplot(grid[0])
    actions_ax = fig.add_subplot(grid[1], sharex=features_ax)
    weights_ax = fig.add_subplot(grid[2], sharex=features_ax)
    text_ax = fig.add_subplot(grid[3])
    text_ax.set_axis_off()

    top_statistic = action_statistic(site.train_window_actions[site.prototype_segments], metadata.ordinal_actions)
    for (start, stop), top in zip(explanation.bounds.tolist(), explanation.top.tolist()):
        for ax in (features_ax, actions_ax):
            ax.axvspan(start + 0.5, stop + 0.5, color=colour_of(top_statistic[top], metadata), alpha=0.18, lw=0)
            ax.axvline(start + 0.5, color="0.3", lw=0.8, ls="--")

    scaled = site.scaled(trajectory.states)
    for f, style in zip(explanation.features.tolist(), LINE_STYLES):  # styles: lines that coincide stay visible
        features_ax.plot(steps, scaled[:, f], ls=style, marker=".", lw=1.6, label=metadata.feature_names[f])
    features_ax.set_ylabel("scaled value")
    features_ax.set_ylim(-0.05, 1.05)
    features_ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    features_ax.set_title(
        f"Trajectory {trajectory.id} ({explanation.part}, {len(trajectory)} steps, {len(lines)} segments of "
        f"{site.m}); background: the action summary of each segment's top prototype",
        fontsize=9,
        loc="left",
    )

    actions_ax.plot(steps, trajectory.actions, "o", color="black", ms=6, label="expert")
    actions_ax.plot(steps, explanation.predicted, "x", color="tab:red", ms=7, mew=2, label="model")
    actions_ax.set_yticks(range(metadata.n_actions), metadata.action_names, fontsize=6 if metadata.n_actions > 8 else 8)
    actions_ax.set_ylim(-0.5, metadata.n_actions - 0.5)
    agreement = float(np.mean(explanation.predicted == trajectory.actions))
    actions_ax.set_title(
        f"actions per step: the model agrees with the expert at {agreement:.0%} of the steps", fontsize=9, loc="left"
    )
    actions_ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))

    for (start, stop), weights in zip(explanation.bounds.tolist(), explanation.weights):
        bottom = 0.0
        for i in np.argsort(-weights, kind="stable").tolist():
            width = stop - start
            weights_ax.bar(
                start + 0.5 + width / 2,
                weights[i],
                width=width * 0.9,
                bottom=bottom,
                color=_prototype_colour(i),
                edgecolor="white",
                lw=0.3,
            )
            if weights[i] >= 0.06:
                weights_ax.text(
                    start + 0.5 + width / 2,
                    bottom + weights[i] / 2,
                    f"p{i} {weights[i]:.0%}",
                    ha="center",
                    va="center",
                    fontsize=6,
                )
            bottom += weights[i]
    weights_ax.set_ylim(0, 1)
    weights_ax.set_ylabel("skill weight")
    weights_ax.set_xlabel("step")
    weights_ax.set_title(
        "skill weights of each segment: similarity shares over the prototypes (sum to 1)", fontsize=9, loc="left"
    )
    weights_ax.set_xlim(0.5, len(trajectory) + 0.5)
    weights_ax.xaxis.set_major_locator(MaxNLocator(integer=True))

    text_ax.text(0, 1, "\n".join(lines), va="top", ha="left", fontsize=7.5, family="monospace")
    return fig
