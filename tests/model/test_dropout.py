"""mfp.model.dropout: the distribution of `F.dropout` (drop rate, independence, scaling), its
gradient, seeded reproducibility and replay under activation checkpointing, on both paths (the
hashed-mask kernel and the composed one), and the residual form `add_dropout`."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from mfp.model import native
from mfp.model.dropout import Dropout, add_dropout, dropout, gelu_dropout, keep_mask
from tests.model.conftest import count_saved


@pytest.fixture(params=["kernel", "composed"], autouse=True)
def path(request):
    """Every test runs on the kernel's path and on the composed one."""
    if request.param == "kernel" and native.unavailable() is not None:
        pytest.skip("mfp's C kernels could not be built here")
    previous = native.set_native(request.param == "kernel")
    yield request.param
    native.set_native(previous)


def draw(shape, p: float) -> torch.Tensor:
    """Where `dropout` keeps the elements of a ones tensor of `shape`, on the active path."""
    return dropout(torch.ones(shape), p, training=True) != 0


@pytest.mark.parametrize("p", [0.1, 0.5, 0.9])
def test_drop_rate_is_p_in_every_slice_of_the_draws(p: float) -> None:
    torch.manual_seed(0)
    n = 400_003  # neither a multiple of 4 (the composed path's last draw is cut) nor of 16
    # (the kernel's tail), and above the kernel's threshold for threads
    assert keep_mask((n,), p, torch.device("cpu")).shape == (n,)
    dropped = ~draw((n,), p)
    assert dropped.dtype == torch.bool and dropped.shape == (n,)
    # each element's rate, and the rate of each of the four 15-bit slices of a 64-bit draw
    # (the highest slice has one bit fewer from the generator) or of every fourth lane of the
    # kernel's vectors and of its tail, within 5 binomial sigmas
    for part in [dropped, *(dropped[k::4] for k in range(4)), dropped[-(n % 16):]]:
        sigma = math.sqrt(p * (1 - p) / part.numel())
        assert abs(part.float().mean().item() - p) < 5 * sigma


def test_neighbouring_elements_are_independent() -> None:
    torch.manual_seed(1)
    dropped = draw((1_000_000,), 0.3).float()
    for lag in (1, 2, 3, 4, 5, 8, 16, 17):
        corr = torch.corrcoef(torch.stack([dropped[:-lag], dropped[lag:]]))[0, 1].item()
        assert abs(corr) < 5e-3, (lag, corr)


def test_kept_elements_are_scaled_and_eval_is_the_identity() -> None:
    torch.manual_seed(2)
    x = torch.randn(64, 33, 17)
    out = dropout(x, 0.25, training=True)
    kept = out != 0
    torch.testing.assert_close(out[kept], x[kept] / 0.75)
    assert 0.2 < 1 - kept.float().mean().item() < 0.3
    assert dropout(x, 0.25, training=False) is x
    assert dropout(x, 0.0, training=True) is x
    assert torch.equal(dropout(x, 1.0, training=True), torch.zeros_like(x))
    module = Dropout(0.25).eval()
    assert module(x) is x and "p=0.25" in repr(module)


def test_gradient_is_the_masked_scaling() -> None:
    torch.manual_seed(3)
    x = torch.randn(50, 40, requires_grad=True)
    weight = torch.randn(50, 40)
    out = dropout(x, 0.4, training=True)
    (out * weight).sum().backward()
    kept = (out != 0).float()
    torch.testing.assert_close(x.grad, weight * kept / 0.6)


def test_the_mean_of_many_masks_is_the_input_and_calls_are_independent() -> None:
    """E[dropout(x)] = x, as for F.dropout; successive calls draw independent masks."""
    torch.manual_seed(4)
    x, p, n = torch.randn(200), 0.2, 4000
    outs = torch.stack([dropout(x, p, training=True) for _ in range(n)])
    # each element's mean within 5 standard errors of the scaled Bernoulli's
    sigma = x.abs() * math.sqrt(p / (1 - p) / n)
    assert ((outs.mean(0) - x).abs() <= 5 * sigma + 1e-6).all()
    kept = (outs != 0).float() - (1 - p)
    corr = (kept[1:] * kept[:-1]).mean().item() / (p * (1 - p))
    assert abs(corr) < 5 / math.sqrt(kept[1:].numel())
    torch.testing.assert_close(F.dropout(x, p, training=False), x)  # the reference's identity


def test_seeded_masks_repeat_and_checkpointing_replays_them() -> None:
    x = torch.randn(30, 20)
    torch.manual_seed(5)
    first = dropout(x, 0.5)
    torch.manual_seed(5)
    assert torch.equal(dropout(x, 0.5), first)
    assert not torch.equal(dropout(x, 0.5), first)  # the generator moved on

    layer = torch.nn.Linear(20, 20)

    def block(inp):
        return dropout(layer(inp).relu(), 0.5).sum(-1)

    grads = []
    for checkpointed in (False, True):
        layer.zero_grad()
        torch.manual_seed(6)
        inp = x.clone().requires_grad_()
        out = checkpoint(block, inp, use_reentrant=False) if checkpointed else block(inp)
        out.square().sum().backward()
        grads.append((out.detach(), inp.grad, layer.weight.grad.clone()))
    for got, want in zip(*grads, strict=True):
        torch.testing.assert_close(got, want)


def test_add_dropout_is_the_residual_sum_and_its_gradients() -> None:
    torch.manual_seed(7)
    base = torch.randn(6, 33, 40, requires_grad=True)
    x = torch.randn(6, 33, 40, requires_grad=True)
    weight = torch.randn(6, 33, 40)
    torch.manual_seed(8)
    out = add_dropout(base, x, 0.3, training=True)
    (out * weight).sum().backward()
    branch = (out - base).detach()
    kept = (branch.abs() > 1e-6).float()
    torch.testing.assert_close(branch, x.detach() * kept / 0.7)
    assert 0.25 < 1 - kept.mean().item() < 0.35
    torch.testing.assert_close(base.grad, weight)
    torch.testing.assert_close(x.grad, weight * kept / 0.7)
    # the same mask as dropout with the same generator state
    torch.manual_seed(8)
    torch.testing.assert_close(dropout(x.detach(), 0.3, training=True), branch)
    # identities outside training or at p = 0; a view of another layout is read as its values
    torch.testing.assert_close(add_dropout(base, x, 0.3, training=False), base + x)
    torch.testing.assert_close(add_dropout(base, x, 0.0, training=True), base + x)
    torch.manual_seed(9)
    strided = add_dropout(base.detach()[:, -1:], x.detach()[:, -1:], 0.3)
    torch.manual_seed(9)
    torch.testing.assert_close(strided, base.detach()[:, -1:].contiguous()
                               + dropout(x.detach()[:, -1:].contiguous(), 0.3))


def test_the_kernel_saves_only_its_seed_for_backward(path: str) -> None:
    x = torch.randn(64, 300, requires_grad=True)
    base = torch.randn(64, 300)
    saved = count_saved(lambda: add_dropout(base, x, 0.1).sum())
    # the composed path keeps its one-byte mask (counted as elements); the kernel nothing
    assert saved == (0 if path == "kernel" else x.numel())


def test_gelu_dropout_is_the_dropout_of_the_exact_gelu_and_its_gradient() -> None:
    torch.manual_seed(10)
    x = (torch.randn(4, 37, 129) * 3).requires_grad_()
    weight = torch.randn(4, 37, 129)
    torch.manual_seed(11)
    out = gelu_dropout(x, 0.2, training=True)
    (out * weight).sum().backward()
    torch.manual_seed(11)  # the same generator state draws the same mask as dropout
    kept = dropout(torch.ones_like(x), 0.2, training=True) != 0
    assert 0.15 < 1 - kept.float().mean().item() < 0.25
    ref, slope = exact_gelu(x.detach())
    scale = kept.double() / 0.8
    torch.testing.assert_close(out.double(), ref * scale, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(x.grad.double(), weight.double() * scale * slope, rtol=1e-5,
                               atol=1e-5)
    assert (out[~kept] == 0).all() and (x.grad[~kept] == 0).all()
    # outside training: the plain GELU
    torch.testing.assert_close(gelu_dropout(x, 0.2, training=False), F.gelu(x))


def exact_gelu(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """GELU(x) = x Phi(x) and its derivative Phi(x) + x phi(x) in float64, Phi from erfc: the
    form without cancellation (`F.gelu`'s 0.5 x (1 + erf(x / sqrt 2)) loses the negative tail,
    even in float64 below x ~ -8)."""
    x = x.double()
    cdf = 0.5 * torch.special.erfc(-x / math.sqrt(2))
    return x * cdf, cdf + x * torch.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)


def test_gelu_dropout_matches_the_exact_gelu_over_the_whole_range(path: str) -> None:
    """GELU to float32's absolute accuracy from -13 to 13, where GELU(x) = x once Phi rounds
    to 1 and ~0 in the negative tail (`F.gelu` gives exactly 0 below x ~ -5.5)."""
    x = torch.linspace(-13.0, 13.0, 200_001).requires_grad_()
    out = gelu_dropout(x, 1e-7, training=True)  # p that drops (almost surely) nothing
    out.sum().backward()
    kept = dropout(torch.ones_like(x), 1e-7) != 0
    assert kept.float().mean().item() > 0.999
    ref, slope = exact_gelu(x.detach())
    scale = 1 / (1 - 1e-7)
    size = x.detach().double().abs().clamp_min(1.0)[kept]
    err = ((out.double() - ref * scale).abs()[kept] / size).max().item()
    grad_err = (x.grad.double() - slope * scale).abs()[kept].max().item()
    # the kernel: A&S 7.1.26's 1.5e-7 on erf plus float32 rounding; F.gelu: its rounding
    bound = 4e-7 if path == "kernel" else 1e-6
    assert err < bound and grad_err < 2.5 * bound, (err, grad_err)
