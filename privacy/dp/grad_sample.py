"""Per-unit gradients in one forward and one backward over the whole batch.

A unit (a trajectory, or a segment) is a slice of the batch's leading axis; its loss
``unit_loss(output, *unit)`` reads only its own slice of the model's output. The loss is
summed over units and differentiated once. Each parameter's per-unit gradient then comes
from one of two rules:

- **nn.Linear layers**, each called once per forward: the gradient of the weight for unit
  u is the sum, over u's rows, of the outer product of the layer's output gradient and
  its input (Opacus's Linear grad sampler, summed within the unit instead of per row);
  the bias gets the output gradient summed within the unit. A layer the forward does not
  call has a zero gradient for every unit.
- **every other parameter** (``per_unit_copies``): the forward runs with a per-unit copy
  of it, of shape (U, 1, ..., *shape), so that autograd hands back each unit's gradient
  directly, whatever the number of places the parameter is used in. This is what Opacus's
  ``GradSampleModule`` cannot do: its hooks see only a layer's *first* output
  (``forward_output[0]`` in ``capture_backprops_hook``), and the FedSkill prototype layer
  returns the skill embedding *and* the distances that L_c and L_e read, through one bare
  ``nn.Parameter`` used twice. The int is the number of singleton axes between the unit
  axis and the parameter's shape, so that the copy broadcasts like the parameter does.

A parameter that follows neither rule is refused. Both rules are exact only if a unit's
rows never influence another unit's loss (a decomposable loss); for a loss that is not,
they would silently compute something else, which is why every DP run checks
decomposability on its own data before training (``fedskill.dp_selftest``) and the tests
compare against autograd on each unit alone. The results go to ``p.grad_sample``, where
Opacus's ``DPOptimizer`` reads them for clipping and noising.

Why not ``torch.func.vmap(grad(...))`` over units, which is exact for any module by
construction: it costs a fixed ~5 ms per call on this model, which made a DP step 2.1x a
non-private one (docs/dp.md). The loss alone is still vmapped (no parameters inside, so
its backward is an ordinary batched one).
"""
from __future__ import annotations

from functools import partial
from typing import Any, Callable, Mapping, Sequence

import torch
from torch import nn
from torch.func import functional_call, vmap
from torch.utils._pytree import tree_flatten, tree_unflatten

# unit_loss(output, *unit_tensors) -> scalar, for one unit. ``output`` is the module's
# output on the batch's first tensor, sliced to the unit; every tensor keeps a leading
# axis of size 1 (the unit is a batch of one), so batch-shaped loss code runs unchanged.
UnitLoss = Callable[..., torch.Tensor]


def per_unit_gradients(
    module: nn.Module,
    unit_loss: UnitLoss,
    batch: Sequence[torch.Tensor],
    per_unit_copies: Mapping[str, int] | None = None,
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Gradients of ``unit_loss`` for each unit (axis 0 of every tensor in ``batch``);
    the module is called once, on ``batch[0]``.

    Returns ({parameter name: (U, *shape)}, per-unit losses (U,)). An empty batch gives
    empty gradients, which ``DPOptimizer`` turns into a noise-only step.
    """
    copies_axes = dict(per_unit_copies or {})
    params = {name: p for name, p in module.named_parameters() if p.requires_grad}
    linears = _linear_layers(module)
    covered = {f"{layer}.{kind}" for layer, m in linears.items() for kind in ("weight", "bias") if getattr(m, kind) is not None}
    uncovered = sorted(set(params) - covered - set(copies_axes))
    if uncovered:
        raise ValueError(f"no per-unit gradient rule for {uncovered}: not in an nn.Linear, not in per_unit_copies")
    n_units = batch[0].shape[0]
    if n_units == 0:
        empty = {name: p.new_zeros((0, *p.shape)) for name, p in params.items()}
        return empty, batch[0].new_zeros(0)

    copies = {
        name: params[name].detach().reshape(1, *[1] * axes, *params[name].shape)
        .expand(n_units, *[1] * axes, *params[name].shape).clone().requires_grad_()
        for name, axes in copies_axes.items()
    }
    captured: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    hooks = [m.register_forward_hook(partial(_capture, captured, name)) for name, m in linears.items()]
    try:
        with torch.enable_grad():
            output = functional_call(module, copies, (batch[0],))
    finally:
        for hook in hooks:
            hook.remove()

    called = [name for name in linears if name in captured]
    with torch.enable_grad():
        losses = per_unit_losses(output, unit_loss, batch)
        targets = [captured[name][1] for name in called] + list(copies.values())
        backprops = torch.autograd.grad(losses.sum(), targets, allow_unused=True)

    # A layer the forward never called, or whose output the loss never reads, has a zero
    # gradient for every unit.
    grads = {name: p.new_zeros((n_units, *p.shape)) for name, p in params.items()}
    for name, backprop in zip(called, backprops):
        if backprop is None:
            continue
        activation, layer = captured[name][0], linears[name]
        if layer.weight.requires_grad:
            grads[f"{name}.weight"] = torch.einsum("u...o,u...i->uoi", backprop, activation)
        if layer.bias is not None and layer.bias.requires_grad:
            grads[f"{name}.bias"] = backprop.reshape(n_units, -1, layer.out_features).sum(1)
    for name, backprop in zip(copies, backprops[len(called) :]):
        if backprop is not None:
            grads[name] = backprop.reshape(n_units, *params[name].shape)
    return grads, losses.detach()


def per_unit_losses(output: Any, unit_loss: UnitLoss, batch: Sequence[torch.Tensor]) -> torch.Tensor:
    """Each unit's loss (U,), differentiable as usual: ``unit_loss`` vmapped over the
    units' slices of ``output`` (any pytree of tensors) and of ``batch``."""
    leaves, spec = tree_flatten(output)

    def loss_of_one(unit_leaves: list[torch.Tensor], *unit: torch.Tensor) -> torch.Tensor:
        sliced = tree_unflatten([leaf.unsqueeze(0) for leaf in unit_leaves], spec)
        return unit_loss(sliced, *(t.unsqueeze(0) for t in unit))

    return vmap(loss_of_one)(leaves, *batch)


def _linear_layers(module: nn.Module) -> dict[str, nn.Linear]:
    """The nn.Linear layers that hold a trainable parameter, by module name."""
    return {
        name: m
        for name, m in module.named_modules()
        if isinstance(m, nn.Linear) and any(p.requires_grad for p in m.parameters(recurse=False))
    }


def _capture(captured: dict[str, Any], name: str, layer: nn.Module, inputs: tuple, output: torch.Tensor) -> None:
    if name in captured:
        raise ValueError(f"{name} is called more than once per forward: its per-unit gradient would be wrong")
    captured[name] = (inputs[0].detach(), output)


def set_grad_samples(module: nn.Module, grads: dict[str, torch.Tensor]) -> None:
    """Hand per-unit gradients to Opacus's ``DPOptimizer`` (it reads ``p.grad_sample``)."""
    for name, p in module.named_parameters():
        if p.requires_grad:
            p.grad_sample = grads[name]
