"""Action-prediction metrics of the paper (Jaccard, MI-AUC, MA-AUC), via scikit-learn.

Jaccard for single-label actions: each step's true action and predicted (arg-max) action
are one-element sets, and the score is the mean over steps of |A ∩ B| / |A ∪ B|
(scikit-learn's ``jaccard_score(..., average="samples")`` on one-hot indicators). For
single-label actions this equals top-1 accuracy; it is the per-step set Jaccard used in
the treatment-recommendation literature, where a step may carry several medications.

MI-AUC is the micro-averaged one-vs-rest AUC-ROC over all (step, action) cells. MA-AUC is
the unweighted mean of per-action AUC-ROC, over the actions that occur in the test steps
and do not occur everywhere (an action absent from a client's test set has no AUC, so it
is skipped instead of failing).
"""

from __future__ import annotations

import numpy as np
from sklearn.metrics import jaccard_score, roc_auc_score

METRIC_NAMES = ("jaccard", "mi_auc", "ma_auc")


def action_metrics(actions: np.ndarray, probabilities: np.ndarray) -> dict[str, float]:
    """``actions``: (N,) true action ids; ``probabilities``: (N, A) predicted distributions."""
    n_actions = probabilities.shape[1]
    truth = np.eye(n_actions, dtype=int)[actions]
    predicted = np.eye(n_actions, dtype=int)[probabilities.argmax(1)]
    scoreable = [a for a in range(n_actions) if 0 < truth[:, a].sum() < len(truth)]
    return {
        "jaccard": float(jaccard_score(truth, predicted, average="samples")),
        "mi_auc": float(roc_auc_score(truth, probabilities, average="micro")),
        "ma_auc": float(np.mean([roc_auc_score(truth[:, a], probabilities[:, a]) for a in scoreable])),
    }


def mean_metrics(rows: list[dict[str, float]]) -> dict[str, float]:
    return {name: float(np.mean([row[name] for row in rows])) for name in METRIC_NAMES}
