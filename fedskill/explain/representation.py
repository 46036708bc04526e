"""Part 1, the representation space (the paper's Figure 4): t-SNE and PCA of the site's
training segment representations, the projected prototypes as stars.

Each dot is one training segment, coloured by its actions' mean level (ordinal actions)
or mode (categorical ones, ``fedskill.explain.actions``); each star is a projected
prototype, coloured the same way by its own segment. Segments that share a skill should
form clusters of one colour with a prototype among them; a prototype far from every
cluster, or a colour spread everywhere, shows a skill the model did not separate.

t-SNE's cost grows with the number of points, so above ``MAX_POINTS`` segments a random
subsample of that many (fixed seed ``SUBSAMPLE_SEED``) is drawn, and the page says so;
the prototypes' own segments are always included. t-SNE (perplexity ``PERPLEXITY``, PCA
initialisation) and PCA are scikit-learn's, with the same seed, so a page is reproducible.
t-SNE runs on one thread: on a 2-core machine busy with other work, its OpenMP threads
contend with each other: 2000 points took 42 s on one thread and 104 s on two.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from sklearn.decomposition import PCA
from sklearn.manifold import TSNE
from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]  # scikit-learn's dependency, no stubs

from fedskill.data.types import SourceMetadata
from fedskill.explain.actions import action_colours, action_statistic, colour_of
from fedskill.explain.site import Site

MAX_POINTS = 1000
SUBSAMPLE_SEED = 0
PERPLEXITY = 30.0


@dataclass(frozen=True, eq=False)
class RepresentationSpace:
    segments: np.ndarray  # (n,) training segments plotted, ascending: the subsample and the prototypes' own
    statistic: np.ndarray  # (n,) each one's action mean or mode (fedskill.explain.actions)
    representations: np.ndarray  # (n, h)
    tsne: np.ndarray  # (n, 2)
    pca: np.ndarray  # (n, 2)
    pca_variance: np.ndarray  # (2,) share of the variance along each PCA axis
    prototype_rows: np.ndarray  # (k,) the row of each prototype's segment
    total: int  # the site's training segments, before subsampling

    @property
    def subsampled(self) -> bool:
        return len(self.segments) < self.total


def plotted_segments(site: Site, max_points: int = MAX_POINTS, seed: int = SUBSAMPLE_SEED) -> np.ndarray:
    """Every training segment, or ``max_points`` of them drawn at random without
    replacement, with the prototypes' own segments added; ascending."""
    total = len(site.train_representations)
    if total <= max_points:
        return np.arange(total)
    drawn = np.random.default_rng(seed).choice(total, size=max_points, replace=False)
    return np.union1d(drawn, site.prototype_segments)


def _pca(representations: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Two PCA coordinates; with one representation dimension the second is 0."""
    components = min(2, representations.shape[1], len(representations))
    pca = PCA(n_components=components, random_state=seed)
    coordinates = np.zeros((len(representations), 2))
    coordinates[:, :components] = pca.fit_transform(representations)
    variance = np.zeros(2)
    variance[:components] = pca.explained_variance_ratio_
    return coordinates, variance


def representation_space(site: Site, max_points: int = MAX_POINTS, seed: int = SUBSAMPLE_SEED) -> RepresentationSpace:
    segments = plotted_segments(site, max_points, seed)
    representations = site.train_representations[segments]
    # t-SNE needs the perplexity below the number of points; a tiny site gets a smaller one.
    perplexity = min(PERPLEXITY, max((len(segments) - 1) / 3, 1.0))
    tsne = TSNE(n_components=2, perplexity=perplexity, init="pca", learning_rate="auto", random_state=seed)
    pca, variance = _pca(representations, seed)
    with threadpool_limits(1):
        embedded = tsne.fit_transform(representations)
    return RepresentationSpace(
        segments=segments,
        statistic=action_statistic(site.train_window_actions[segments], site.metadata.ordinal_actions),
        representations=representations,
        tsne=embedded,
        pca=pca,
        pca_variance=variance,
        prototype_rows=np.searchsorted(segments, site.prototype_segments),
        total=len(site.train_representations),
    )


def sampling_note(space: RepresentationSpace, max_points: int = MAX_POINTS, seed: int = SUBSAMPLE_SEED) -> str:
    if not space.subsampled:
        return f"All {space.total} of the site's training segments are drawn."
    return (
        f"{len(space.segments)} of the site's {space.total} training segments are drawn: a random subsample "
        f"of {max_points} (seed {seed}) plus the prototypes' own segments."
    )


def representation_figure(space: RepresentationSpace, metadata: SourceMetadata) -> Figure:
    fig = Figure(figsize=(12, 5.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    colours = np.array([colour_of(value, metadata) for value in space.statistic])
    stars = space.prototype_rows
    pc1, pc2 = space.pca_variance
    panels = (
        ("t-SNE", space.tsne, ("t-SNE 1", "t-SNE 2")),
        ("PCA", space.pca, (f"PC 1 ({pc1:.0%} of the variance)", f"PC 2 ({pc2:.0%})")),
    )
    for ax, (name, coordinates, (xlabel, ylabel)) in zip(axes, panels):
        ax.scatter(coordinates[:, 0], coordinates[:, 1], s=10, c=colours, alpha=0.6, linewidths=0)
        ax.scatter(
            coordinates[stars, 0],
            coordinates[stars, 1],
            s=240,
            marker="*",
            c=colours[stars],
            edgecolors="black",
            linewidths=1.0,
            zorder=3,
        )
        for row, names in _star_labels(stars).items():
            ax.annotate(names, coordinates[row], xytext=(5, 5), textcoords="offset points", fontsize=8, zorder=4)
        ax.set_title(name)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_xticks([])
        ax.set_yticks([])
    if metadata.ordinal_actions:
        mappable = fig.colorbar(_level_scale(metadata), ax=axes, shrink=0.8, label="segment's mean action level")
        mappable.set_ticks(range(metadata.n_actions), labels=list(metadata.action_names))
    else:
        present = sorted({int(v) for v in space.statistic if not np.isnan(v)})
        handles = [
            Line2D([], [], marker="o", ls="", color=colour_of(a, metadata), label=metadata.action_names[a])
            for a in present
        ]
        fig.legend(handles=handles, loc="outside right center", title="segment's most frequent action", fontsize=8)
    fig.suptitle("Training segment representations (dots) and projected prototypes (stars pN)")
    return fig


def _star_labels(rows: np.ndarray) -> dict[int, str]:
    """Row -> "p0, p3": prototypes projected onto the same segment share one star and one label."""
    names: dict[int, list[str]] = {}
    for i, row in enumerate(rows.tolist()):
        names.setdefault(row, []).append(f"p{i}")
    return {row: ", ".join(labels) for row, labels in names.items()}


def _level_scale(metadata: SourceMetadata) -> ScalarMappable:
    return ScalarMappable(Normalize(0, max(metadata.n_actions - 1, 1)), action_colours(metadata))
