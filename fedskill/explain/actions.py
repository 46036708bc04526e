"""How every figure summarises, names and colours actions, from the source's metadata.

A segment's actions are summarised as in the paper's Figure 4: by their mean where actions
are ordered levels (``SourceMetadata.ordinal_actions``, e.g. IV-fluid doses), by their mode
(ties: the lowest action id) where they are unordered choices. Padding rows (before a
trajectory's start) take no part. One colour per action on every figure: a sequential map
over the levels for ordinal actions, distinct colours for categorical ones.
"""

from __future__ import annotations

import numpy as np
from matplotlib import colormaps
from matplotlib.colors import Colormap, ListedColormap

from fedskill.data.types import SourceMetadata
from fedskill.explain.site import PADDING

ORDINAL_COLOURS = "viridis"
# Distinct colours for categorical actions: tab10's for up to 10, else tab20's and tab20b's
# (40; beyond that they repeat).
FEW_ACTIONS, FEW_COLOURS, MANY_COLOURS = 10, ("tab10",), ("tab20", "tab20b")


def action_statistic(actions: np.ndarray, ordinal: bool) -> np.ndarray:
    """Per row of ``actions`` (n, m): the mean (ordinal) or mode (categorical) of its real
    steps, NaN for a row of padding only. Mode ties go to the lowest action id."""
    real = actions != PADDING
    if ordinal:
        counts = real.sum(1)
        totals = np.where(real, actions, 0).sum(1)
        return np.where(counts > 0, totals / np.maximum(counts, 1), np.nan)
    n_actions = int(actions.max(initial=0)) + 1
    tallies = np.stack([(actions == a).sum(1) for a in range(n_actions)], axis=1)  # (n, A)
    return np.where(real.any(1), tallies.argmax(1), np.nan).astype(float)


def action_label(statistic: float, metadata: SourceMetadata) -> str:
    """A segment's action summary in words: "IV fluid level 3, mean 2.8", "right"."""
    if np.isnan(statistic):
        return "no action"
    if metadata.ordinal_actions:
        return f"{metadata.action_names[int(round(statistic))]}, mean {statistic:.1f}"
    return metadata.action_names[int(statistic)]


def action_colours(metadata: SourceMetadata) -> Colormap:
    """The colour map actions (or their mean level) are drawn with, over 0 .. n_actions - 1."""
    if metadata.ordinal_actions:
        return colormaps[ORDINAL_COLOURS]
    palettes = FEW_COLOURS if metadata.n_actions <= FEW_ACTIONS else MANY_COLOURS
    colours = [palette(i) for palette in map(colormaps.get_cmap, palettes) for i in range(palette.N)]
    return ListedColormap([colours[a % len(colours)] for a in range(metadata.n_actions)])


def colour_of(statistic: float, metadata: SourceMetadata) -> tuple[float, float, float, float]:
    """The RGBA colour of an action, or of a mean level (grey for no action)."""
    if np.isnan(statistic):
        return (0.8, 0.8, 0.8, 1.0)
    top = max(metadata.n_actions - 1, 1)
    colours = action_colours(metadata)
    if metadata.ordinal_actions:
        return colours(statistic / top)
    return colours(int(statistic))


def action_legend_text(metadata: SourceMetadata) -> str:
    """ "0 up, 1 down, ...": what the action ids on the figures stand for."""
    return ", ".join(f"{a} {name}" for a, name in enumerate(metadata.action_names))
