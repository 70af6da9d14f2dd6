"""mfp.model.dropout: the distribution of `F.dropout` (drop rate, independence, scaling), its
gradient, seeded reproducibility and replay under activation checkpointing."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from mfp.model.dropout import Dropout, dropout, keep_mask


@pytest.mark.parametrize("p", [0.1, 0.5, 0.9])
def test_drop_rate_is_p_in_every_slice_of_the_draws(p: float) -> None:
    torch.manual_seed(0)
    n = 400_003  # not a multiple of 4: the last draw is cut
    dropped = ~keep_mask((n,), p, torch.device("cpu"))
    assert dropped.dtype == torch.bool and dropped.shape == (n,)
    # each element's rate, and the rate of each of the four 15-bit slices of a 64-bit draw
    # (the highest slice has one bit fewer from the generator), within 5 binomial sigmas
    for part in [dropped, *(dropped[k::4] for k in range(4))]:
        sigma = math.sqrt(p * (1 - p) / part.numel())
        assert abs(part.float().mean().item() - p) < 5 * sigma


def test_neighbouring_elements_are_independent() -> None:
    torch.manual_seed(1)
    dropped = keep_mask((1_000_000,), 0.3, torch.device("cpu")).float()
    for lag in (1, 2, 3, 4, 5, 8):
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


def test_the_mean_of_many_masks_is_the_input() -> None:
    """E[dropout(x)] = x, as for F.dropout."""
    torch.manual_seed(4)
    x = torch.randn(200)
    mean = torch.stack([dropout(x, 0.2, training=True) for _ in range(4000)]).mean(0)
    ours = (mean - x).abs().max().item()
    ref = (torch.stack([F.dropout(x, 0.2, training=True) for _ in range(4000)]).mean(0)
           - x).abs().max().item()
    assert ours < 2 * ref + 1e-3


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
