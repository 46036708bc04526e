"""The front door: one client's DP-SGD machinery, created once and kept for the whole run.

    engine = PrivacyEngine(target_epsilon=8, delta=3e-5, max_grad_norm=1.0,
                           plan=TrainingPlan(public_units, expected_batch_units, rounds, epochs),
                           privacy_unit="trajectory")
    if engine.check_round().allowed:                 # the budget guard
        optimizer = engine.make_optimizer(torch.optim.Adam(...))
        for _ in range(engine.plan.steps_per_round):
            units = engine.sample_units(n_units)     # Poisson sampling, CSPRNG
            ...set p.grad_sample for those units...  # privacy.dp.grad_sample
            optimizer.step(); optimizer.zero_grad()  # clip, noise (CSPRNG), update
            engine.spend(1)
    engine.epsilon                                   # cumulative, never reset

Like Opacus's ``PrivacyEngine.make_private_with_epsilon`` it calibrates the noise to a
target; unlike it, the plan covers all rounds of a federation, the batches are built by
the caller from sampled unit indices, and the state (``state_dict``) is plain JSON.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch

from privacy.dp.accountant import PrivacyAccountant
from privacy.dp.calibration import BudgetGuard, GuardDecision, TrainingPlan, calibrate_noise_multiplier
from privacy.dp.noise import SecureRandom
from privacy.dp.optimizer import SecureDPOptimizer
from privacy.dp.record import DPRoundRecord, adjacency


def poisson_sample(random: SecureRandom, n_units: int, sample_rate: float) -> np.ndarray:
    """Indices of the units in one Poisson sample: one Bernoulli(``sample_rate``) draw per unit."""
    return np.flatnonzero(random.bernoulli(n_units, sample_rate))


class PrivacyEngine:
    def __init__(
        self,
        *,
        target_epsilon: float,
        delta: float,
        max_grad_norm: float,
        plan: TrainingPlan,
        privacy_unit: str,
        mechanism: str = "prv",
        random: SecureRandom | None = None,
    ) -> None:
        if not 0.0 < delta < 1.0:
            raise ValueError(f"delta must be in (0, 1), got {delta}")
        if plan.total_steps < 1:
            raise ValueError("the training plan has no DP-SGD steps to calibrate for")
        self.target_epsilon = target_epsilon
        self.delta = delta
        self.max_grad_norm = max_grad_norm
        self.plan = plan
        self.privacy_unit = privacy_unit
        self.accountant = PrivacyAccountant(mechanism)
        self.guard = BudgetGuard(target_epsilon, delta)
        self.random = random or SecureRandom()
        # Chosen once, for every step of the plan; saved and restored, never recalibrated.
        self.noise_multiplier = calibrate_noise_multiplier(
            target_epsilon, delta, plan.sample_rate, plan.total_steps, mechanism
        )

    @property
    def sample_rate(self) -> float:
        return self.plan.sample_rate

    @property
    def epsilon(self) -> float:
        return self.accountant.epsilon(self.delta)

    def check_round(self) -> GuardDecision:
        """May the client take one more round's planned steps without passing the target?"""
        return self.guard.check(self.accountant, self.noise_multiplier, self.sample_rate, self.plan.steps_per_round)

    def sample_units(self, n_units: int) -> np.ndarray:
        """One Poisson sample of the ``n_units`` units the client actually holds: each is in
        this step's batch with probability ``sample_rate``, independently (maybe none)."""
        return poisson_sample(self.random, n_units, self.sample_rate)

    def make_optimizer(
        self,
        optimizer: torch.optim.Optimizer,
        data_independent_loss: Callable[[], torch.Tensor] | None = None,
    ) -> SecureDPOptimizer:
        """Wrap ``optimizer``: per-unit losses are summed and divided by the expected
        batch size, a constant, never by the realised one (that would couple units)."""
        return SecureDPOptimizer(
            optimizer,
            noise_multiplier=self.noise_multiplier,
            max_grad_norm=self.max_grad_norm,
            expected_batch_size=self.plan.expected_batch_units,
            random=self.random,
            data_independent_loss=data_independent_loss,
        )

    def spend(self, steps: int) -> None:
        self.accountant.spend(self.noise_multiplier, self.sample_rate, steps)

    def record(self, client: int, round_index: int, steps: int, skipped: bool, reason: str) -> DPRoundRecord:
        """The ledger entry for a round that has just ended (after ``spend``). ``round_index``
        counts from 0, as the trainer does; the record holds the round's number, from 1."""
        return DPRoundRecord(
            client=client,
            round=round_index + 1,
            privacy_unit=self.privacy_unit,
            adjacency=adjacency(self.privacy_unit),
            sample_rate=self.sample_rate,
            noise_multiplier=self.noise_multiplier,
            max_grad_norm=self.max_grad_norm,
            steps=steps,
            total_steps=self.accountant.total_steps,
            delta=self.delta,
            epsilon=self.epsilon,
            target_epsilon=self.target_epsilon,
            accountant=f"opacus.{self.accountant.mechanism}",
            skipped=skipped,
            reason=reason,
        )

    def state_dict(self) -> dict[str, Any]:
        return {
            "noise_multiplier": self.noise_multiplier,
            "sample_rate": self.sample_rate,
            "target_epsilon": self.target_epsilon,
            "delta": self.delta,
            "accountant": self.accountant.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a saved engine; its budget and sampling must be those of this run."""
        for key in ("sample_rate", "target_epsilon", "delta"):
            if state[key] != getattr(self, key):
                raise ValueError(f"saved DP state has {key}={state[key]}, this run has {getattr(self, key)}")
        self.noise_multiplier = float(state["noise_multiplier"])
        self.accountant.load_state_dict(state["accountant"])
