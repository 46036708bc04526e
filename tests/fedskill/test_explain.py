"""The prototype picture and the prototype counts: what a client's explanation shows."""

import matplotlib.colors
import numpy as np
from matplotlib.patches import Rectangle

from fedskill.data.gridworld import METADATA as GRIDWORLD
from fedskill.data.types import SourceMetadata
from fedskill.explain import plot_prototype_segments, prototype_counts, prototype_figure
from fedskill.projection import Projection

# Four projected prototypes: p1 became the same segment as p0, and p1 and p3 are nearest to
# no training segment.
SEGMENTS = np.array([5, 5, 7, 8])
USAGE = np.array([0.6, 0.0, 0.4, 0.0])


def _projection(prototypes: np.ndarray) -> Projection:
    return Projection(prototypes=prototypes, segment_index=SEGMENTS, distance=np.zeros(4), usage=USAGE)


def _windows() -> np.ndarray:
    """(4, 3, 4) grid-world windows: a three-step walk to a target, per prototype."""
    steps = np.array([[2, 2, 9, 9], [2, 3, 9, 9], [3, 3, 9, 9]], dtype=float) / 12
    return np.stack([steps + 0.05 * i for i in range(4)])


def test_prototype_counts_are_distinct_rows_before_and_used_ones_after_projection():
    a, b = np.array([0.1, 0.2]), np.array([0.3, 0.4])
    # The first two rows differ by float noise only: one prototype.
    prototypes = np.stack([a, a + 1e-12, b, a + 1e-3])
    counts = prototype_counts(prototypes, _projection(prototypes))
    assert counts.as_dict() == {"k": 4, "distinct": 3, "used": 2}


def test_the_grid_world_picture_marks_unused_and_duplicate_prototypes_and_has_a_legend(tmp_path):
    figure = prototype_figure(_windows(), _projection(np.zeros((4, 2))), GRIDWORLD, "client 0")
    panels = [axes for axes in figure.axes if axes.get_title()]
    titles = [axes.get_title() for axes in panels]
    assert ["UNUSED" in title for title in titles] == [False, True, False, True]
    assert "same segment as p0" in titles[1] and "same segment as" not in titles[0] + titles[2] + titles[3]
    assert titles[0].startswith("p0  60%")
    grey = matplotlib.colors.to_rgba("0.6")
    for axes, used in zip(panels, USAGE > 0):
        (path, *_) = axes.get_lines()
        assert (matplotlib.colors.to_rgba(path.get_color()) == grey) != used
    (legend,) = figure.legends
    labels = [text.get_text() for text in legend.get_texts()]
    for entry in ("path over the segment", "start", "end (arrow head)", "target", "UNUSED"):
        assert any(label.startswith(entry) for label in labels), entry
    assert any("share of training segments" in label for label in labels)
    assert "2 of 4 prototypes used" in figure.get_suptitle()

    plot_prototype_segments(_windows(), _projection(np.zeros((4, 2))), GRIDWORLD, tmp_path / "p.png", "client 0")
    assert (tmp_path / "p.png").read_bytes().startswith(b"\x89PNG")


FEATURES = ("heart rate", "lactate", "SOFA")
HEATMAP = SourceMetadata(FEATURES, ("none", "some"), ordinal_actions=True, segment_length=3, evaluation_subset="all")


def test_other_features_are_drawn_as_one_heatmap_under_their_names(tmp_path):
    """A block of m columns per prototype, a row per named feature; padding left blank,
    unused prototypes greyed over, duplicates named, as on the map."""
    windows = np.arange(4 * 3 * 3, dtype=float).reshape(4, 3, 3) + 1.0
    windows[2, 0] = 0.0  # p2's segment starts its trajectory one step late: a padding row
    figure = prototype_figure(windows, _projection(np.zeros((4, 2))), HEATMAP, "client 0")
    (heatmap, _colourbar) = figure.axes
    assert [label.get_text() for label in heatmap.get_yticklabels()] == list(FEATURES)
    labels = [label.get_text().splitlines() for label in heatmap.get_xticklabels()]
    assert [lines[0] for lines in labels] == ["p0", "p1", "p2", "p3"]
    assert labels[0] == ["p0", "60%"] and labels[1] == ["p1", "0%", "UNUSED", "same segment as p0"]
    assert ["UNUSED" in lines for lines in labels] == [False, True, False, True]
    image = heatmap.get_images()[0].get_array()
    assert image.shape == (3, 12)  # 3 features, 4 prototypes x 3 steps
    # Feature f of prototype i's step t is column 3 i + t of row f.
    assert image[1, 3 * 3 + 2] == windows[3, 2, 1] and image[0, 0] == windows[0, 0, 0]
    assert np.ma.getmaskarray(image)[:, 2 * 3].all() and not np.ma.getmaskarray(image)[:, 2 * 3 + 1].any()
    greyed = [patch.get_x() for patch in heatmap.patches if isinstance(patch, Rectangle)]
    assert greyed == [1 * 3 - 0.5, 3 * 3 - 0.5]
    assert "2 of 4 prototypes used" in figure.get_suptitle()

    plot_prototype_segments(windows, _projection(np.zeros((4, 2))), HEATMAP, tmp_path / "p.png", "client 0")
    assert (tmp_path / "p.png").read_bytes().startswith(b"\x89PNG")
