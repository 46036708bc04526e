"""Part 2, the prototypes (the paper's Figure 5 a-b): each projected prototype's segment as a
heat map, beside the training segments nearest to it in representation space.

Each heat map has the source's features on the vertical axis (by name) and the segment's m
steps on the horizontal one (the last is the step the representation stands for), each
feature min-max scaled over the site's training states, so that one colour is one value on
every panel. Under each map, a strip gives the action taken at each step (its id and
colour; padding before a trajectory's start is blank). The prototype's panel comes first
in its block, titled with its share of training segments (those nearest to it) and its
action summary; then its ``N_NEIGHBOURS`` nearest other training segments, nearest first
(squared distance in representation space, ties by segment order). A prototype whose
neighbours look like it and share its actions stands for a skill the site really has.
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from fedskill.explain.actions import action_label, action_legend_text, action_statistic, colour_of
from fedskill.explain.site import PADDING, Site

N_NEIGHBOURS = 4
FEATURE_COLOURS = "magma"


@dataclass(frozen=True, eq=False)
class PrototypeNeighbours:
    prototype: int
    segment: int  # the training segment the prototype is
    neighbours: np.ndarray  # (n,) the nearest other training segments, nearest first
    distances: np.ndarray  # (n,) their squared distances to the prototype


def nearest_segments(site: Site, n: int = N_NEIGHBOURS) -> list[PrototypeNeighbours]:
    """Each prototype's ``n`` nearest training segments other than its own."""
    squared = ((site.prototypes[:, None, :] - site.train_representations[None, :, :]) ** 2).sum(-1)
    blocks = []
    for i, segment in enumerate(site.prototype_segments.tolist()):
        order = np.argsort(squared[i], kind="stable")  # stable: equal distances in segment order
        order = order[order != segment][:n]
        blocks.append(PrototypeNeighbours(i, segment, order, squared[i, order]))
    return blocks


# The layout, in inches. A block is one prototype and its neighbours, drawn as one image: m
# columns per panel and a blank column between panels, one row per feature; a panel is at
# least MIN_PANEL_WIDTH wide. Blocks go side by side up to MAX_WIDTH, what a page shows unscaled.
COLUMN_WIDTH = 0.16
MIN_PANEL_WIDTH = 0.95
MAX_WIDTH = 14.5
LABELS_WIDTH = 1.5  # room for the feature names left of each block
TITLE_HEIGHT = 0.5
STRIP_HEIGHT = 0.17
ROW_GAP = 0.3
HEADER_LINE = 0.19  # a line of the header, at its font size
FOOTER_HEIGHT = 0.75
WHITE = (1.0, 1.0, 1.0, 1.0)


def _cell_height(n_features: int) -> float:
    return 0.17 if n_features <= 10 else 0.095


def _stacked(label: str) -> str:
    """An action summary over two lines, to fit a narrow panel."""
    return label.replace(", ", ",\n", 1)


def _header(site: Site, neighbours: int, width: float) -> str:
    """What the figure shows, wrapped to its width (about 14 characters an inch at 8.5 pt)."""
    text = (
        f"Client {site.client.id}: each projected prototype (bold frame; pN · share of the training segments nearest "
        f"to it) and its {neighbours} nearest training segments in representation space (d²: squared distance). "
        f"Rows: features, min-max scaled over the site's training states; columns: the {site.m} steps of each "
        f"segment, the last on the right; strip: the action at each step ({action_legend_text(site.metadata)})."
    )
    return textwrap.fill(text, width=int(width * 14))


def _ink(background: tuple[float, float, float, float]) -> str:
    """Black on a light colour, white on a dark one (relative luminance, ITU-R BT.709)."""
    red, green, blue, _ = background
    return "black" if 0.2126 * red + 0.7152 * green + 0.0722 * blue > 0.5 else "white"


def _block_images(site: Site, segments: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The heat map (d, columns) and the action strip (1, columns, RGBA) of one block: each
    segment's m steps, a blank column between segments; padding steps are blank (NaN, white)."""
    m, d = site.m, site.metadata.n_features
    width = len(segments) * (m + 1) - 1
    heat = np.full((d, width), np.nan)
    strip = np.ones((1, width, 4))
    for p, segment in enumerate(segments):
        actions = site.train_window_actions[segment]
        real = actions != PADDING
        columns = slice(p * (m + 1), p * (m + 1) + m)
        heat[:, columns] = np.where(real[None, :], site.scaled(site.train_windows[segment]).T, np.nan)
        strip[0, columns] = [colour_of(a, site.metadata) if a != PADDING else WHITE for a in actions.tolist()]
    return heat, strip


def prototype_heatmap_figure(site: Site, blocks: list[PrototypeNeighbours]) -> Figure:
    metadata = site.metadata
    m, d = site.m, metadata.n_features
    share = site.training_share
    cell_h = _cell_height(d)
    panels = 1 + max((len(b.neighbours) for b in blocks), default=0)
    column_w = max(COLUMN_WIDTH, MIN_PANEL_WIDTH / m)
    image_w = (panels * (m + 1) - 1) * column_w
    block_w = LABELS_WIDTH + image_w
    row_h = TITLE_HEIGHT + d * cell_h + STRIP_HEIGHT + ROW_GAP
    columns = max(1, min(len(blocks), int(MAX_WIDTH // block_w)))
    rows = -(-len(blocks) // columns)
    width = columns * block_w + 0.3
    header = _header(site, panels - 1, width)
    height = HEADER_LINE * (header.count("\n") + 1) + 0.3 + rows * row_h + FOOTER_HEIGHT
    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    features = colormaps[FEATURE_COLOURS]
    label_size = 7.5 if d <= 10 else 6

    def axes(left: float, top: float, w: float, h: float):
        """An axes placed in inches from the figure's top left corner."""
        return fig.add_axes((left / width, 1 - (top + h) / height, w / width, h / height))

    for number, block in enumerate(blocks):
        row, column = divmod(number, columns)
        top = height - FOOTER_HEIGHT - (rows - row) * row_h
        left = column * block_w + LABELS_WIDTH
        segments = [block.segment, *block.neighbours.tolist()]
        heat_image, strip_image = _block_images(site, segments)
        heat = axes(left, top + TITLE_HEIGHT, image_w, d * cell_h)
        heat.imshow(heat_image, cmap=features, vmin=0, vmax=1, aspect="auto", interpolation="nearest")
        heat.set_xticks([])
        heat.set_yticks(range(d), metadata.feature_names, fontsize=label_size)
        for spine in heat.spines.values():
            spine.set_visible(False)
        strip = axes(left, top + TITLE_HEIGHT + d * cell_h, image_w, STRIP_HEIGHT)
        strip.imshow(strip_image, aspect="auto", interpolation="nearest")
        strip.set_axis_off()
        for p, segment in enumerate(segments):
            x = p * (m + 1) - 0.5  # the panel's left edge, in image columns
            frame = Rectangle((x, -0.5), m, d, fill=False, edgecolor="black", linewidth=2.5 if p == 0 else 0.6)
            frame.set_clip_on(False)  # the frame of the last panel lies on the axes' edge
            heat.add_patch(frame)
            actions = site.train_window_actions[segment]
            for step, action in enumerate(actions.tolist()):
                if action != PADDING:
                    ink = _ink(colour_of(action, metadata))
                    strip.text(x + 0.5 + step, 0, str(action), ha="center", va="center", fontsize=6.5, color=ink)
            statistic = float(action_statistic(actions[None], metadata.ordinal_actions)[0])
            summary = _stacked(action_label(statistic, metadata))
            if p == 0:
                i = block.prototype
                used = share[i] > 0
                title = f"p{i} · {share[i]:.0%}{'' if used else ' UNUSED'}\n{summary}"
                style = {"fontsize": 8, "fontweight": "bold", "color": "black" if used else "0.45"}
            else:
                title = f"d² {block.distances[p - 1]:.2g}\n{summary}"
                style = {"fontsize": 7, "color": "0.25"}
            heat.text(x, -0.9, title, ha="left", va="bottom", **style)
    fig.text(0.01, 1 - 0.1 / height, header, fontsize=8.5, va="top", linespacing=1.4)
    bar = fig.add_axes((0.3, 0.35 / height, 0.4, 0.12 / height))
    fig.colorbar(ScalarMappable(Normalize(0, 1), features), cax=bar, orientation="horizontal")
    bar.set_xlabel("scaled feature value: 0 = the site's minimum, 1 = its maximum", fontsize=8)
    bar.tick_params(labelsize=7)
    return fig
