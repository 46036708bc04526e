"""Per-unit gradients in one forward and one backward over the whole batch.

A unit (a trajectory, or a segment) is a slice of the inputs' leading axis: one row, or
for a unit longer than a row, that row and extra rows after the first U (``continues``).
``unit_losses(output)`` returns every unit's loss, shape (U,), entry u computed from u's
rows alone. The losses are summed and differentiated once, with respect to the
*outputs* of every layer that holds a trainable parameter; each layer's grad sampler then
turns its input and its output gradients into per-row gradients of its own parameters,
summing the contributions of everything in a row (axes 1.. of the layer's tensors), and
a unit's extra rows are added to it (``rows_to_units``). This is Opacus's grad-sampler
design (one function per layer type, in a registry), with two changes:

- a row holds many samples in Opacus's sense (a trajectory's segments and their steps),
  so a sampler sums within the row instead of returning one gradient per sample;
- a sampler receives the gradients of *every* tensor its layer returns. Opacus's hooks
  see only a layer's first output (``forward_output[0]`` in ``capture_backprops_hook``),
  and the FedSkill prototype layer returns the skill embedding *and* the distances that
  L_c and L_e read, through one bare ``nn.Parameter`` used twice.

``nn.Linear`` has a sampler here; a model registers its own layers' samplers with
``register_grad_sampler`` (FedSkill's prototype layer: ``fedskill.dp_client``). A
trainable parameter whose layer has no sampler is refused, and so is a sampled layer
called twice in one forward (its hook would see only one of the calls).

Both halves are exact only if a unit's rows never influence another unit's loss (a
decomposable loss); for a loss that is not, this computes something else without any
error, which is why every DP run checks decomposability on its own data before training
(``fedskill.dp_selftest``) and the tests compare against autograd on each unit alone.
The results go to ``p.grad_sample``, where Opacus's ``DPOptimizer`` reads them for
clipping and noising.

Why not ``torch.func.vmap(grad(...))`` over units, which is exact for any module by
construction: it costs a fixed ~5 ms per call on this model, which made a DP step 2.1x a
non-private one (docs/dp.md).
"""

from __future__ import annotations

from functools import partial
from typing import Any, Callable

import torch
from torch import nn
from torch.utils._pytree import tree_flatten

# unit_losses(output) -> (U,): the module's output on the inputs in, each unit's loss out
# (the caller closes over whatever else the loss reads: targets, masks).
UnitLosses = Callable[[Any], torch.Tensor]

# sampler(layer, input, outputs, output_gradients) -> {parameter name: (R, *shape)}, per row.
# ``input`` is the layer's first positional input; ``outputs`` are the tensors it returned
# (flattened as a pytree) and ``output_gradients`` their gradients, zero where the loss
# does not read them. Names are the layer's own (``weight``, not ``policy.0.weight``).
# The first argument is the layer, of the type the sampler is registered for.
GradSampler = Callable[[Any, torch.Tensor, list, list], dict[str, torch.Tensor]]

GRAD_SAMPLERS: dict[type[nn.Module], GradSampler] = {}


def register_grad_sampler(layer_type: type[nn.Module]) -> Callable[[GradSampler], GradSampler]:
    """Decorator: ``sampler`` computes per-row gradients for layers of ``layer_type``."""

    def register(sampler: GradSampler) -> GradSampler:
        GRAD_SAMPLERS[layer_type] = sampler
        return sampler

    return register


@register_grad_sampler(nn.Linear)
def linear_grad_sample(
    layer: nn.Linear, activation: torch.Tensor, outputs: list, grads: list
) -> dict[str, torch.Tensor]:
    """Opacus's Linear grad sampler, summed within each row: the weight's gradient is the
    sum of outer products of output gradient and input; the bias's, the sum of output
    gradients."""
    (backprop,) = grads
    result = {"weight": torch.einsum("r...o,r...i->roi", backprop, activation)}
    if layer.bias is not None:
        result["bias"] = backprop.reshape(len(backprop), -1, layer.out_features).sum(1)
    return result


def per_unit_gradients(
    module: nn.Module,
    inputs: torch.Tensor,
    unit_losses: UnitLosses,
    continues: torch.Tensor | None = None,
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Gradients of each unit's loss; the module is called once, on ``inputs``.

    Axis 0 of ``inputs`` holds rows: row u < U is unit u, and row U + e continues unit
    ``continues[e]`` (a unit longer than a row; none by default). Returns ({parameter
    name: (U, *shape)}, per-unit losses (U,)). An empty batch gives empty gradients,
    which ``DPOptimizer`` turns into a noise-only step.
    """
    params = {name: p for name, p in module.named_parameters() if p.requires_grad}
    layers = _sampled_layers(module)
    covered = {f"{name}.{kind}" for name, layer in layers.items() for kind, _ in layer.named_parameters(recurse=False)}
    uncovered = sorted(set(params) - covered)
    if uncovered:
        raise ValueError(
            f"no per-unit gradient rule for {uncovered}: their layer's type has no registered grad sampler"
        )
    if continues is None:
        continues = torch.zeros(0, dtype=torch.long)
    n_units = inputs.shape[0] - len(continues)
    if n_units == 0:
        empty = {name: p.new_zeros((0, *p.shape)) for name, p in params.items()}
        return empty, inputs.new_zeros(0)

    captured: dict[str, tuple[torch.Tensor, list]] = {}
    hooks = [layer.register_forward_hook(partial(_capture, captured, name)) for name, layer in layers.items()]
    try:
        with torch.enable_grad():
            losses = unit_losses(module(inputs))
    finally:
        for hook in hooks:
            hook.remove()
    if losses.shape != (n_units,):
        raise ValueError(f"unit_losses must return one loss per unit, shape ({n_units},); got {tuple(losses.shape)}")

    called = [name for name in layers if name in captured]  # the others: zero for every unit
    targets = [t for name in called for t in captured[name][1] if t.requires_grad]
    backprops = iter(torch.autograd.grad(losses.sum(), targets, allow_unused=True))
    grads: dict[str, torch.Tensor] = {}
    for name in called:
        activation, outputs = captured[name]
        output_grads = [next(backprops) if t.requires_grad else None for t in outputs]
        if all(g is None for g in output_grads):
            continue  # the loss reads nothing this layer returned
        output_grads = [torch.zeros_like(t) if g is None else g for t, g in zip(outputs, output_grads)]
        layer = layers[name]
        sampled = GRAD_SAMPLERS[type(layer)](layer, activation, outputs, output_grads)
        missing = [kind for kind, p in layer.named_parameters(recurse=False) if p.requires_grad and kind not in sampled]
        if missing:
            raise ValueError(f"the grad sampler of {type(layer).__name__} returned no gradient for {name}: {missing}")
        for kind, grad in sampled.items():
            if f"{name}.{kind}" in params:  # a frozen parameter's gradient is not merged, nor returned
                grads[f"{name}.{kind}"] = rows_to_units(grad, continues)
    # A trainable parameter the loss never reached is zero for every unit.
    return {
        name: grads[name] if name in grads else p.new_zeros((n_units, *p.shape)) for name, p in params.items()
    }, losses.detach()


def rows_to_units(values: torch.Tensor, continues: torch.Tensor, reduce: str = "sum") -> torch.Tensor:
    """Per-row values (R, ...) as per-unit values (U, ...), U = R - len(continues): row
    u < U is unit u's first row, and row U + e is added to (``reduce="amin"``: compared
    with) unit ``continues[e]``."""
    if reduce not in ("sum", "amin"):
        raise ValueError(f"reduce must be 'sum' or 'amin', got {reduce!r}")
    if not len(continues):
        return values
    n_units = len(values) - len(continues)
    first, rest = values[:n_units], values[n_units:]
    if reduce == "sum":
        return first.index_add(0, continues, rest)
    # A minimum tied between two of a unit's rows shares its gradient between them (a
    # subgradient like any other; it stays within the unit).
    index = continues.view(-1, *[1] * (rest.dim() - 1)).expand_as(rest)
    return first.scatter_reduce(0, index, rest, "amin")


def _sampled_layers(module: nn.Module) -> dict[str, nn.Module]:
    """The layers that hold a trainable parameter and have a grad sampler, by module name."""
    return {
        name: m
        for name, m in module.named_modules()
        if type(m) in GRAD_SAMPLERS and any(p.requires_grad for p in m.parameters(recurse=False))
    }


def _capture(captured: dict[str, Any], name: str, layer: nn.Module, inputs: tuple, output: Any) -> None:
    if name in captured:
        raise ValueError(f"{name} is called more than once per forward: its per-unit gradient would be wrong")
    captured[name] = (inputs[0].detach(), [t for t in tree_flatten(output)[0] if isinstance(t, torch.Tensor)])


def set_grad_samples(module: nn.Module, grads: dict[str, torch.Tensor]) -> None:
    """Hand per-unit gradients to Opacus's ``DPOptimizer`` (it reads ``p.grad_sample``)."""
    for name, p in module.named_parameters():
        if p.requires_grad:
            # An attribute Opacus adds to parameters at run time; torch's type has no such field.
            setattr(p, "grad_sample", grads[name])
