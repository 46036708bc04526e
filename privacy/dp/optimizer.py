"""Opacus's DPOptimizer with CSPRNG noise and data-independent terms added after noising.

One step, in order (Opacus's ``pre_step`` does 1-3):
1. clip each unit's gradient (``p.grad_sample``) to norm ``max_grad_norm`` and sum;
2. add N(0, (noise_multiplier * max_grad_norm)^2) per coordinate, from ``SecureRandom``;
3. divide by the expected batch size (for ``loss_reduction="mean"``), a constant;
4. add the gradient of the data-independent loss (e.g. a regulariser on the parameters
   alone), which needs no clipping or noise: it reads no data, so it costs no privacy;
5. let the wrapped optimizer (Adam) update the parameters.

Why step 4 is here and not in the loss: Opacus builds ``p.grad`` from the per-sample
gradients only, so a term added to the loss outside the per-sample computation is
silently dropped. Adding it to the noised gradient is the correct place, and the update
then sees exactly the same objective as the non-private one.
"""

from __future__ import annotations

from typing import Callable

import torch
from opacus.optimizers import DPOptimizer

# Opacus's own guards against reusing a gradient twice; we keep them in our noise step.
from opacus.optimizers.optimizer import _check_processed_flag, _mark_as_processed

from privacy.dp.noise import SecureRandom


class SecureDPOptimizer(DPOptimizer):
    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        *,
        noise_multiplier: float,
        max_grad_norm: float,
        expected_batch_size: float,
        random: SecureRandom,
        loss_reduction: str = "mean",
        data_independent_loss: Callable[[], torch.Tensor] | None = None,
    ) -> None:
        super().__init__(
            optimizer,
            noise_multiplier=noise_multiplier,
            max_grad_norm=max_grad_norm,
            expected_batch_size=expected_batch_size,
            loss_reduction=loss_reduction,
        )
        self.random = random
        self.data_independent_loss = data_independent_loss

    def clip_and_accumulate(self) -> None:
        """Opacus's ``clip_and_accumulate`` (same norms, same clip factor
        ``min(1, C / (norm + 1e-6))``), with each parameter's weighted sum over units as
        one matrix-vector product instead of an einsum: a third of the time on this model."""
        params = self.params
        for p in params:
            _check_processed_flag(p.grad_sample)
        flat = [p.grad_sample.reshape(len(p.grad_sample), p.numel()) for p in params]
        norms = torch.stack([g.norm(2, dim=-1) for g in flat], dim=1).norm(2, dim=1)
        clip_factor = (self.max_grad_norm / (norms + 1e-6)).clamp(max=1.0)
        for p, g in zip(params, flat):
            clipped_sum = (clip_factor @ g).view_as(p)
            if p.summed_grad is None:
                p.summed_grad = clipped_sum
            else:  # in place, as Opacus: the sum keeps its processed flag, so a step
                p.summed_grad += clipped_sum  # without zero_grad() is refused by add_noise
            _mark_as_processed(p.grad_sample)

    def add_noise(self) -> None:
        """Opacus's ``add_noise``, with one vectorised CSPRNG draw for all parameters."""
        params = self.params
        for p in params:
            _check_processed_flag(p.summed_grad)
        sizes = [p.summed_grad.numel() for p in params]
        noise = torch.from_numpy(self.random.gaussian_noise(sum(sizes), self.noise_multiplier * self.max_grad_norm))
        for p, chunk in zip(params, noise.to(params[0].summed_grad).split(sizes)):
            p.grad = (p.summed_grad + chunk.view_as(p.summed_grad)).view_as(p)
            _mark_as_processed(p.summed_grad)

    def add_data_independent_gradient(self) -> None:
        if self.data_independent_loss is None:
            return
        params = self.params
        with torch.enable_grad():
            grads = torch.autograd.grad(self.data_independent_loss(), params, allow_unused=True)
        for p, g in zip(params, grads):
            if g is not None:
                p.grad += g

    def step(self, closure: Callable[[], float] | None = None) -> float | None:
        if closure is not None:
            with torch.enable_grad():
                closure()
        if not self.pre_step():
            return None
        self.add_data_independent_gradient()
        return self.original_optimizer.step()
