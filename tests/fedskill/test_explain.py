"""The prototype picture and the prototype counts: what a client's explanation shows."""

import matplotlib.colors
import numpy as np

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


def test_the_picture_marks_unused_and_duplicate_prototypes_and_has_a_legend(tmp_path):
    figure = prototype_figure(_windows(), _projection(np.zeros((4, 2))), "client 0")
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

    plot_prototype_segments(_windows(), _projection(np.zeros((4, 2))), tmp_path / "p.png", "client 0")
    assert (tmp_path / "p.png").read_bytes().startswith(b"\x89PNG")
