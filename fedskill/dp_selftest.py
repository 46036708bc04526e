"""The start-up decomposability self-test of a DP run (design section 6, audit check 5).

DP-SGD's guarantee needs every data-dependent loss term to be a sum of per-unit terms.
Before any training, each DP run checks this on its own first client's data: a unit's
per-unit gradient must not change when every other unit in its batch is replaced. The
result goes into the ledger, where the audit reads it.
"""
from __future__ import annotations


import numpy as np

from fedskill.config import Config, dp_loss_settings
from fedskill.data.segments import SegmentSet
from fedskill.dp_client import PRIVACY_UNITS, unit_gradients
from fedskill.model import FedSkillModel


def decomposability_selftest(model: FedSkillModel, segments: SegmentSet, config: Config) -> tuple[bool, str]:
    unit_kind = PRIVACY_UNITS[config.dp.privacy_unit]
    n_units = unit_kind.count(segments)
    if n_units < 7:
        return False, f"only {n_units} units: too few to compare two disjoint batches"
    rng = np.random.default_rng(config.seed)
    unit, *others = rng.choice(n_units, size=7, replace=False)
    loss_config = dp_loss_settings(config)
    gradients = []
    for companions in (others[:3], others[3:]):
        index = np.array([*companions, unit])
        grads, _ = unit_gradients(model, loss_config, unit_kind.batch(segments, index))
        gradients.append({name: value[-1] for name, value in grads.items()})
    worst = max(float((gradients[0][n] - gradients[1][n]).abs().max()) for n in gradients[0])
    scale = max(float(g.abs().max()) for g in gradients[0].values())
    passed = scale > 0 and worst <= 1e-5 * max(scale, 1.0)
    return passed, (
        f"{config.dp.privacy_unit} {unit}: per-unit gradient changed by at most {worst:.2e} "
        f"(largest entry {scale:.2e}) when its 3 batch companions were replaced"
    )
