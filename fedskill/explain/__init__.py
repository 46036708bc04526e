"""Explanations a site can read: the paper's Figures 4 and 5, built from the site's own files.

``fedskill-secure explain RUN_DIR --client C`` (``page.write_explanation``) writes one
self-contained HTML page, or a folder of PNGs, with five parts, one module each:

- ``representation``: t-SNE and PCA of the site's training segment representations, the
  projected prototypes as stars (Figure 4);
- ``heatmaps``: each prototype's segment as a feature-by-step heat map beside its nearest
  training segments (Figure 5 a-b); ``prototypes`` draws grid-world segments on the map;
- ``trajectory``: one trajectory's features, expert and predicted actions, and each
  segment's skill weights over the prototypes (Figure 5 c-d);
- ``usage``: how often each prototype is the most similar one over the site's test steps;
- ``curves``: the training curves the site recorded (``fedskill.training_curves``) and, in a
  DP run, its epsilon after each round (from the ledger).

``site`` loads what they all read. Everything is built from the data source's metadata
(feature and action names, whether actions are ordered levels), so it works for any source.
"""

from fedskill.explain.prototypes import plot_prototype_segments, prototype_counts, prototype_figure

# One page with the figures embedded, or a folder of the figures. Here, not in ``page``, so
# that the command line can offer them without importing scikit-learn.
FORMATS = ("html", "png")

__all__ = ["FORMATS", "plot_prototype_segments", "prototype_counts", "prototype_figure"]
