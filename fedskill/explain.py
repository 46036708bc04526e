"""Explanations a clinician would look at: each projected prototype drawn as its segment.

After projection every prototype *is* a real training segment (paper section 3.3.2), so a
client can show what each skill means by drawing that segment. On the grid-world, that is
the agent's path over the window (start marked by a dot, end by an arrow head) and the
target, on the four-rooms map. The figure shows real training data: it is written to the
client's private directory only.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fedskill.data.gridworld import FEATURE_SCALE, LAYOUT  # noqa: E402


def plot_prototype_segments(windows: np.ndarray, weights: np.ndarray, path: Path, title: str) -> None:
    """``windows``: (k, m, 4) the prototypes' segments; ``weights``: (k,) the share of the
    client's training segments nearest to each projected prototype (``Projection.usage``),
    shown in each panel's title."""
    k = len(windows)
    columns = min(k, 5)
    rows = -(-k // columns)
    walls = np.array([[cell == "w" for cell in row] for row in LAYOUT])
    fig, axes = plt.subplots(rows, columns, figsize=(2.2 * columns, 2.4 * rows), squeeze=False)
    for i, ax in enumerate(axes.flat):
        ax.set_axis_off()
        if i >= k:
            continue
        ax.imshow(walls, cmap="Greys", vmin=0, vmax=1.4)
        real = windows[i][np.abs(windows[i]).sum(1) > 0] * FEATURE_SCALE  # drop padding rows
        rows_, cols_ = real[:, 0], real[:, 1]
        ax.plot(cols_, rows_, "-", color="tab:blue", lw=2)
        ax.plot(cols_[0], rows_[0], "o", color="tab:blue", ms=4)
        if len(real) > 1:
            ax.annotate(
                "",
                xy=(cols_[-1], rows_[-1]),
                xytext=(cols_[-2], rows_[-2]),
                arrowprops={"arrowstyle": "->", "color": "tab:blue", "lw": 2},
            )
        ax.plot(real[-1, 3], real[-1, 2], "*", color="tab:red", ms=9)
        ax.set_title(f"p{i}  {weights[i]:.0%}", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
