"""Explanations a clinician would look at: each projected prototype drawn as its segment.

After projection every prototype *is* a real training segment (paper section 3.3.2), so a
client can show what each skill means by drawing that segment, in the way the data source
names (``SourceMetadata.segment_drawing``): on the grid-world, the agent's path over the
window (start marked by a dot, end by an arrow head) and the target, on the four-rooms
map; for any other features, a heatmap of the segment's feature values, step by step,
under the source's feature names. The figure shows real training data: it is written to
the client's private directory only.

Not every prototype is a skill the client uses: a prototype no training segment is nearest
to (usage 0) explains nothing, and several prototypes may have become the same segment.
The figure marks both, and :func:`prototype_counts` says how many distinct and used
prototypes a client has (``metrics.json``, the table at the end of ``train``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from fedskill.data.gridworld import FEATURE_SCALE, LAYOUT
from fedskill.data.types import SegmentDrawing, SourceMetadata
from fedskill.projection import Projection

# Prototypes closer than this, coordinate by coordinate, are one prototype: aligned
# prototypes that share a centroid are equal up to float noise, not bit for bit.
DISTINCT_DECIMALS = 9

PATH_COLOUR, TARGET_COLOUR, UNUSED_COLOUR = "tab:blue", "tab:red", "0.6"


@dataclass(frozen=True)
class PrototypeCounts:
    k: int  # prototypes per client
    distinct: int  # distinct rows of the client's prototypes before projection (rounded to 1e-9)
    used: int  # projected prototypes that are nearest to at least one training segment

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def prototype_counts(prototypes: np.ndarray, projection: Projection) -> PrototypeCounts:
    """``prototypes``: (k, h) the client's prototypes before projection; ``projection``: theirs."""
    distinct = np.unique(np.round(prototypes, DISTINCT_DECIMALS), axis=0)
    return PrototypeCounts(len(prototypes), len(distinct), int(np.count_nonzero(projection.usage)))


def _first_with_same_segment(segment_index: np.ndarray) -> dict[int, int]:
    """Prototype -> the first earlier prototype projected onto the same training segment."""
    first: dict[int, int] = {}
    duplicates = {}
    for i, segment in enumerate(segment_index.tolist()):
        if segment in first:
            duplicates[i] = first[segment]
        else:
            first[segment] = i
    return duplicates


def _share(usage: float) -> str:
    """A share in whole percent, where a used prototype never reads 0%."""
    return "<1%" if 0 < usage < 0.005 else f"{usage:.0%}"


def _notes(i: int, used: bool, duplicates: dict[int, int]) -> list[str]:
    """What a prototype's label says besides its share: unused, or the segment of an earlier one."""
    return ([] if used else ["UNUSED"]) + ([f"same segment as p{duplicates[i]}"] if i in duplicates else [])


def _suptitle(title: str, projection: Projection) -> str:
    used_count = int(np.count_nonzero(projection.usage))
    segments = len(set(projection.segment_index.tolist()))
    k = len(projection.usage)
    return f"{title}\n{used_count} of {k} prototypes used; they became {segments} different training segments"


def _real_steps(window: np.ndarray) -> np.ndarray:
    """The steps of a window that are states, not the zero padding before a trajectory's start."""
    return np.abs(window).sum(1) > 0


def plot_prototype_segments(
    windows: np.ndarray, projection: Projection, metadata: SourceMetadata, path: Path, title: str
) -> None:
    """Draw :func:`prototype_figure` to the PNG ``path``."""
    prototype_figure(windows, projection, metadata, title).savefig(path, dpi=90)


def prototype_figure(windows: np.ndarray, projection: Projection, metadata: SourceMetadata, title: str) -> Figure:
    """``windows``: (k, m, d) the prototypes' segments, drawn as ``metadata.segment_drawing``
    says, without pyplot's global state. Each prototype's label gives the share of the
    client's training segments nearest to that projected prototype (``Projection.usage``);
    unused prototypes are greyed, and a prototype projected onto the same segment as an
    earlier one names it."""
    return SEGMENT_DRAWINGS[metadata.segment_drawing](windows, projection, metadata, title)


def _four_rooms_legend() -> list[Line2D]:
    return [
        Line2D([], [], color=PATH_COLOUR, lw=2, label="path over the segment"),
        Line2D([], [], color=PATH_COLOUR, marker="o", ls="", ms=4, label="start"),
        Line2D([], [], color=PATH_COLOUR, marker=r"$\rightarrow$", ls="", ms=9, label="end (arrow head)"),
        Line2D([], [], color=TARGET_COLOUR, marker="*", ls="", ms=9, label="target"),
        Line2D([], [], color=UNUSED_COLOUR, lw=2, label="UNUSED: no training segment is nearest to it"),
        Line2D([], [], ls="", label="pN  x%: prototype N, share of training segments nearest to it"),
    ]


def four_rooms_figure(windows: np.ndarray, projection: Projection, metadata: SourceMetadata, title: str) -> Figure:
    """Grid-world segments (k, m, 4): one panel per prototype, its path on the map."""
    k = len(windows)
    usage = projection.usage
    duplicates = _first_with_same_segment(projection.segment_index)
    columns = min(k, 5)
    rows = -(-k // columns)
    walls = np.array([[cell == "w" for cell in row] for row in LAYOUT])
    fig = Figure(figsize=(2.2 * columns, 2.5 * rows + 1.4), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, columns, squeeze=False)
    for i, ax in enumerate(axes.flat):
        ax.set_axis_off()
        if i >= k:
            continue
        used = usage[i] > 0
        path_colour, target_colour = (PATH_COLOUR, TARGET_COLOUR) if used else (UNUSED_COLOUR, UNUSED_COLOUR)
        ax.imshow(walls, cmap="Greys", vmin=0, vmax=1.4, alpha=1.0 if used else 0.3)
        real = windows[i][_real_steps(windows[i])] * FEATURE_SCALE
        rows_, cols_ = real[:, 0], real[:, 1]
        ax.plot(cols_, rows_, "-", color=path_colour, lw=2)
        ax.plot(cols_[0], rows_[0], "o", color=path_colour, ms=4)
        if len(real) > 1:
            ax.annotate(
                "",
                xy=(cols_[-1], rows_[-1]),
                xytext=(cols_[-2], rows_[-2]),
                arrowprops={"arrowstyle": "->", "color": path_colour, "lw": 2},
            )
        ax.plot(real[-1, 3], real[-1, 2], "*", color=target_colour, ms=9)
        # Always two lines, so that every row of panels lines up.
        notes = _notes(i, used, duplicates)
        ax.set_title(f"p{i}  {_share(usage[i])}\n{', '.join(notes)}", fontsize=8, color="black" if used else "0.4")
    fig.suptitle(_suptitle(title, projection), fontsize=10)
    fig.legend(handles=_four_rooms_legend(), loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    return fig


HEATMAP_COLOURS = "RdBu_r"  # diverging: the features are centred (z-scores and the like)


def heatmap_figure(windows: np.ndarray, projection: Projection, metadata: SourceMetadata, title: str) -> Figure:
    """Any segments (k, m, d): one heatmap, a row per feature (``metadata.feature_names``),
    a block of m columns per prototype, its steps left to right (the last is the step the
    prototype stands for); padding before a trajectory's start is left blank."""
    k, m, d = windows.shape
    usage = projection.usage
    duplicates = _first_with_same_segment(projection.segment_index)
    values = np.where(np.stack([_real_steps(w) for w in windows])[..., None], windows, np.nan)  # (k, m, d)
    image = values.transpose(2, 0, 1).reshape(d, k * m)  # row f: prototype 0's m steps, then prototype 1's, ...
    # The colour range covers all but the most extreme 2% of the values, so that a few
    # outliers (a z-score of 12) do not wash out everything else; those are drawn saturated.
    magnitudes = np.abs(image[np.isfinite(image)])
    scale = float(np.percentile(magnitudes, 98)) if magnitudes.size else 0.0
    scale = scale if scale > 0 else 1.0
    fig = Figure(figsize=(3.5 + 0.09 * k * m, 2.6 + 0.14 * d), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    shown = ax.imshow(image, cmap=HEATMAP_COLOURS, vmin=-scale, vmax=scale, aspect="auto", interpolation="nearest")
    ax.set_yticks(range(d), metadata.feature_names, fontsize=6)
    labels = []
    for i in range(k):
        used = usage[i] > 0
        labels.append("\n".join([f"p{i}", _share(usage[i]), *_notes(i, used, duplicates)]))
        if not used:  # greyed over, as the unused paths are on the map
            ax.add_patch(Rectangle((i * m - 0.5, -0.5), m, d, facecolor=UNUSED_COLOUR, alpha=0.6, lw=0))
        if i:
            ax.axvline(i * m - 0.5, color="black", lw=1)
    ax.set_xticks([i * m + (m - 1) / 2 for i in range(k)], labels, fontsize=6)
    fig.colorbar(shown, ax=ax, label="feature value, as the model sees it", shrink=0.6, extend="both")
    fig.suptitle(_suptitle(title, projection), fontsize=10)
    fig.supxlabel(
        f"each block: one prototype's segment, its {m} steps left to right; pN x%: prototype N, share of "
        "training segments nearest to it; UNUSED (greyed): no training segment is nearest to it",
        fontsize=8,
    )
    return fig


SEGMENT_DRAWINGS: dict[SegmentDrawing, Callable[[np.ndarray, Projection, SourceMetadata, str], Figure]] = {
    "four_rooms": four_rooms_figure,
    "heatmap": heatmap_figure,
}
