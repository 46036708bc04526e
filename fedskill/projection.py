"""Local prototype projection (paper Algorithm 2), run once per client after the last round.

Each prototype is replaced by the representation of the nearest training segment (its
last step), so that it *is* a real segment the client can show as an explanation. The
result is patient data: it stays on the client and is never uploaded, and no round runs after it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from fedskill.data.segments import SegmentSet
from fedskill.model import FedSkillModel


@dataclass(frozen=True)
class Projection:
    prototypes: np.ndarray  # (k, h): the chosen segments' representations
    segment_index: np.ndarray  # (k,): which training segment each prototype became
    distance: np.ndarray  # (k,): squared distance moved by each prototype
    usage: np.ndarray  # (k,): share of training segments nearest to each projected prototype


def segment_representations(model: FedSkillModel, segments: SegmentSet) -> np.ndarray:
    """R_train: the representation of every segment's last real step, (N, h)."""
    last = segments.step_mask.sum(1) - 1
    windows = torch.from_numpy(segments.windows[np.arange(segments.n_segments), last])
    with torch.no_grad():
        return model.encoder(windows).double().numpy()


def project_prototypes(model: FedSkillModel, segments: SegmentSet) -> Projection:
    representations = segment_representations(model, segments)
    prototypes = model.prototypes.detach().double().numpy()
    squared = ((prototypes[:, None, :] - representations[None, :, :]) ** 2).sum(-1)
    nearest = squared.argmin(1)
    projected = representations[nearest]
    owner = ((representations[:, None, :] - projected[None, :, :]) ** 2).sum(-1).argmin(1)
    return Projection(
        prototypes=projected,
        segment_index=nearest,
        distance=squared[np.arange(len(prototypes)), nearest],
        usage=np.bincount(owner, minlength=len(prototypes)) / len(representations),
    )
