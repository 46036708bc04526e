"""DP-SGD for federated clients, model-agnostic (docs/dp.md).

- ``engine.PrivacyEngine``: one client's calibrated noise, accountant, budget guard and
  CSPRNG, for the whole run; the front door.
- ``calibration``: the noise multiplier for a planned run; the budget guard.
- ``accountant``: the client's composition history as JSON, epsilon via Opacus (PRV).
- ``grad_sample``: per-unit gradients in one backward (a grad sampler per layer type).
- ``optimizer``: Opacus's DPOptimizer with CSPRNG noise and data-independent terms.
- ``noise``: the ChaCha20 CSPRNG behind Poisson sampling and Gaussian noise.
- ``record``: the per-round ledger record, the privacy unit and adjacency, the claim in words.
"""

from privacy.dp.accountant import PrivacyAccountant, epsilon_of
from privacy.dp.calibration import BudgetGuard, TrainingPlan, calibrate_noise_multiplier, default_delta
from privacy.dp.engine import PrivacyEngine
from privacy.dp.grad_sample import per_unit_gradients, set_grad_samples
from privacy.dp.noise import SecureRandom
from privacy.dp.optimizer import SecureDPOptimizer
from privacy.dp.record import DPRoundRecord

__all__ = [
    "BudgetGuard",
    "DPRoundRecord",
    "PrivacyAccountant",
    "PrivacyEngine",
    "SecureDPOptimizer",
    "SecureRandom",
    "TrainingPlan",
    "calibrate_noise_multiplier",
    "default_delta",
    "epsilon_of",
    "per_unit_gradients",
    "set_grad_samples",
]
