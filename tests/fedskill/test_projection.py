import numpy as np
import torch

from fedskill.config import ModelConfig
from fedskill.data.segments import SegmentSet
from fedskill.model import FedSkillModel
from fedskill.projection import project_prototypes, segment_representations


def test_projection_picks_the_nearest_training_segment_by_brute_force():
    torch.manual_seed(0)
    m, d, n = 3, 2, 40
    model = FedSkillModel(ModelConfig(prototypes=5, dim=3), m, d, 4)
    rng = np.random.default_rng(0)
    mask = np.ones((n, m), dtype=bool)
    mask[::4, 2] = False  # some short last segments: their last step is step 1
    segments = SegmentSet(
        windows=rng.normal(size=(n, m, m, d)).astype(np.float32),
        actions=np.zeros((n, m), dtype=np.int64),
        step_mask=mask,
        unit_offsets=np.arange(n + 1),
        negative=np.zeros(n, dtype=bool),
    )
    projection = project_prototypes(model, segments)
    reps = segment_representations(model, segments)
    for i, p in enumerate(model.prototypes.detach().double().numpy()):
        brute = min(range(n), key=lambda j: float(((p - reps[j]) ** 2).sum()))
        assert projection.segment_index[i] == brute
        np.testing.assert_allclose(projection.prototypes[i], reps[brute])
    # A short segment's representation is that of its last real step.
    last = torch.from_numpy(segments.windows[0, 1])
    np.testing.assert_allclose(reps[0], model.encoder(last).detach().double().numpy(), rtol=1e-6)
