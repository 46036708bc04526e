"""Per-unit gradients, clipping, CSPRNG noise, and data-independent terms after noising."""

import numpy as np
import pytest
import torch
from opacus.optimizers import DPOptimizer
from torch import nn

from privacy.dp.grad_sample import per_unit_gradients, register_grad_sampler, rows_to_units, set_grad_samples
from privacy.dp.noise import SecureRandom
from privacy.dp.optimizer import SecureDPOptimizer

KEY = b"t" * 32

pytestmark = pytest.mark.usefixtures("one_thread")


class Centred(nn.Module):
    """Like the FedSkill prototype layer: a bare parameter used twice, and two outputs
    the loss reads (Opacus's hooks would see only the first output's gradient)."""

    def __init__(self) -> None:
        super().__init__()
        self.centre = nn.Parameter(torch.tensor([0.5, -1.0, 2.0]))

    def forward(self, x):
        return x * self.centre, (x - self.centre).pow(2).sum(-1)


@register_grad_sampler(Centred)
def centred_grad_sample(layer, x, outputs, grads):
    scaled_grad, distance_grad = grads
    return {
        "centre": torch.einsum("u...i,u...i->ui", scaled_grad, x)
        - 2 * torch.einsum("u...,u...i->ui", distance_grad, x - layer.centre.detach())
    }


class TwoOutputs(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.centred = Centred()
        self.head = nn.Linear(3, 1)

    def forward(self, x):
        scaled, distance = self.centred(x)
        return self.head(scaled).squeeze(-1), distance


def unit_losses(output, x, y):
    prediction, distance = output
    return (prediction - y) ** 2 + 0.1 * distance


def _per_unit(model: nn.Module, x: torch.Tensor, y: torch.Tensor, losses=unit_losses):
    return per_unit_gradients(model, x, lambda output: losses(output, x, y))


def _data(n: int):
    g = torch.Generator().manual_seed(n)
    return torch.randn(n, 3, generator=g), torch.randn(n, generator=g)


def _model() -> TwoOutputs:
    torch.manual_seed(0)
    return TwoOutputs()


def test_per_unit_gradients_equal_autograd_on_each_unit_alone():
    model, (x, y) = _model(), _data(5)
    grads, losses = _per_unit(model, x, y)
    for u in range(5):
        model.zero_grad()
        (loss,) = unit_losses(model(x[u : u + 1]), x[u : u + 1], y[u : u + 1])
        loss.backward()
        assert losses[u].item() == pytest.approx(loss.item())
        for name, p in model.named_parameters():
            torch.testing.assert_close(grads[name][u], p.grad)


def test_an_empty_batch_gives_empty_gradients():
    grads, losses = _per_unit(_model(), torch.zeros(0, 3), torch.zeros(0))
    assert losses.shape == (0,) and grads["centred.centre"].shape == (0, 3)


def _step(model, x, y, *, sigma=0.0, clip=0.5, batch=4.0, extra=None, key=KEY):
    optimizer = SecureDPOptimizer(
        torch.optim.SGD(model.parameters(), lr=1.0),
        noise_multiplier=sigma,
        max_grad_norm=clip,
        expected_batch_size=batch,
        random=SecureRandom(key),
        data_independent_loss=extra,
    )
    grads, _ = _per_unit(model, x, y)
    set_grad_samples(model, grads)
    before = [p.detach().clone() for p in model.parameters()]
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    return grads, [b - p.detach() for b, p in zip(before, model.parameters())]


def test_the_update_is_the_clipped_sum_over_the_expected_batch_size_plus_the_public_term():
    x, y = _data(3)
    model = _model()
    centre = model.centred.centre.detach().clone()
    grads, moved = _step(model, x, y, extra=lambda: 0.5 * model.centred.centre.pow(2).sum())
    names = [name for name, _ in model.named_parameters()]
    norms = torch.stack([torch.cat([grads[n][u].flatten() for n in names]).norm() for u in range(3)])
    factor = (0.5 / (norms + 1e-6)).clamp(max=1.0)
    for name, step in zip(names, moved):
        expected = torch.einsum("u,u...->...", factor, grads[name]) / 4.0
        if name == "centred.centre":
            expected = expected + centre  # d/dw of 0.5 ||w||^2, added after noising
        torch.testing.assert_close(step, expected)


def _ours_or_opacus(optimizer_type, model: nn.Module, **settings) -> DPOptimizer:
    """SecureDPOptimizer or Opacus's own DPOptimizer, with the same settings."""
    if optimizer_type is SecureDPOptimizer:
        settings["random"] = SecureRandom(KEY)
    return optimizer_type(torch.optim.SGD(model.parameters(), lr=1.0), **settings)


@pytest.mark.parametrize("n_units", [0, 5])
def test_clipping_equals_opacus_clip_and_accumulate(n_units):
    x, y = _data(n_units) if n_units else (torch.zeros(0, 3), torch.zeros(0))
    model = _model()
    grads, _ = _per_unit(model, x, y)
    summed = []
    for optimizer_type in (SecureDPOptimizer, DPOptimizer):
        optimizer = _ours_or_opacus(
            optimizer_type, model, noise_multiplier=0.0, max_grad_norm=0.3, expected_batch_size=4.0
        )
        set_grad_samples(model, {name: g.clone() for name, g in grads.items()})
        optimizer.clip_and_accumulate()
        summed.append([p.summed_grad.clone() for p in model.parameters()])
        optimizer.zero_grad(set_to_none=True)
    assert any(s.abs().sum() > 0 for s in summed[0]) == bool(n_units)
    for ours, theirs in zip(*summed):
        torch.testing.assert_close(ours, theirs)


@pytest.mark.parametrize("optimizer_type", [SecureDPOptimizer, DPOptimizer])
def test_a_step_without_zero_grad_is_refused_as_opacus_refuses_it(optimizer_type):
    """Otherwise the last step's noised sum would be added into this one."""
    model, (x, y) = _model(), _data(3)
    optimizer = _ours_or_opacus(optimizer_type, model, noise_multiplier=1.0, max_grad_norm=1.0, expected_batch_size=3.0)
    for step in range(2):
        grads, _ = _per_unit(model, x, y)
        set_grad_samples(model, grads)
        if step == 0:
            optimizer.step()
        else:
            with pytest.raises(ValueError, match="haven't been cleared"):
                optimizer.step()


def test_the_data_independent_term_really_changes_the_update():
    x, y = _data(3)
    _, without = _step(_model(), x, y, sigma=1.0)
    model = _model()
    _, with_term = _step(model, x, y, sigma=1.0, extra=lambda: 3.0 * model.centred.centre.sum())
    names = [name for name, _ in model.named_parameters()]
    for name, a, b in zip(names, without, with_term):
        # Same key, same noise: the only difference is the term's gradient, exactly.
        torch.testing.assert_close(b - a, torch.full_like(a, 3.0) if name == "centred.centre" else torch.zeros_like(a))


def test_an_empty_poisson_sample_is_a_noise_only_step_from_the_csprng():
    model = _model()
    _, moved = _step(model, torch.zeros(0, 3), torch.zeros(0), sigma=2.0, clip=0.5, batch=4.0)
    sizes = [p.numel() for p in model.parameters()]
    noise = SecureRandom(KEY).gaussian_noise(sum(sizes), 2.0 * 0.5) / 4.0
    flat = torch.cat([m.flatten() for m in moved]).double().numpy()
    np.testing.assert_allclose(flat, noise, rtol=1e-5, atol=1e-7)


class SharedLayer(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.layer = nn.Linear(3, 3)

    def forward(self, x):
        return self.layer(self.layer(x)).sum(-1), x.sum(-1)


class Unsampled(Centred):
    """A layer type without a registered grad sampler (the registry matches exact types)."""


def test_a_parameter_whose_layer_has_no_grad_sampler_is_refused():
    x, y = _data(3)
    model = _model()
    model.centred = Unsampled()
    with pytest.raises(ValueError, match="centred.centre"):
        _per_unit(model, x, y)


class Forgotten(Centred):
    """A layer type whose grad sampler forgets its parameter."""


register_grad_sampler(Forgotten)(lambda layer, x, outputs, grads: {})


def test_a_grad_sampler_that_leaves_out_a_trainable_parameter_is_refused():
    x, y = _data(3)
    model = _model()
    model.centred = Forgotten()
    with pytest.raises(ValueError, match=r"no gradient for centred: \['centre'\]"):
        _per_unit(model, x, y)


def test_continued_rows_merge_by_sum_or_minimum_only():
    values, continues = torch.tensor([1.0, 2.0, 5.0]), torch.tensor([0])
    assert rows_to_units(values, continues).tolist() == [6.0, 2.0]
    assert rows_to_units(values, continues, "amin").tolist() == [1.0, 2.0]
    with pytest.raises(ValueError, match="'sum' or 'amin'"):
        rows_to_units(values, continues, "mean")


def test_a_linear_layer_called_twice_is_refused():
    x, y = _data(3)
    with pytest.raises(ValueError, match="more than once"):
        _per_unit(SharedLayer(), x, y)


def test_a_loss_that_is_not_one_value_per_unit_is_refused():
    x, y = _data(3)
    with pytest.raises(ValueError, match=r"one loss per unit, shape \(3,\); got \(\)"):
        _per_unit(_model(), x, y, lambda output, x, y: unit_losses(output, x, y).sum())


class UnusedLayer(TwoOutputs):
    """A trainable nn.Linear that this forward never calls (e.g. a head for another mode)."""

    def __init__(self) -> None:
        super().__init__()
        self.spare = nn.Linear(3, 2)


def test_a_linear_layer_the_forward_never_calls_gets_zero_gradients():
    torch.manual_seed(0)
    model, (x, y) = UnusedLayer(), _data(4)
    grads, _ = _per_unit(model, x, y)
    assert torch.count_nonzero(grads["spare.weight"]) == 0 and grads["spare.weight"].shape == (4, 2, 3)
    assert torch.count_nonzero(grads["spare.bias"]) == 0 and grads["spare.bias"].shape == (4, 2)
    model.zero_grad()
    unit_losses(model(x[:1]), x[:1], y[:1]).sum().backward()
    torch.testing.assert_close(grads["head.weight"][0], model.head.weight.grad)
