"""mfp.model.fused: the oneDNN Linear + bias + activation path is the same function as
`F.linear` + activation, and it is taken only where it may be (eager CPU fp32 on large
inputs), never where autocast, tracing or compiling needs the standard ops; in training the
oneDNN linear has the gradients of `F.linear`."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from mfp.data.batch import collate_scenes
from mfp.model import MFPNet, fused
from mfp.model.fused import FUSED_MIN_WORK, fused_active, linear, set_fused

pytestmark = pytest.mark.skipif(not fused._ONEDNN,
                                reason="no oneDNN linear primitive in this build")

ACT = {"none": lambda y: y, "relu": F.relu, "gelu": F.gelu}


@pytest.mark.parametrize("activation", sorted(ACT))
@pytest.mark.parametrize("bias", [True, False])
def test_fused_linear_equals_linear_then_activation(activation: str, bias: bool) -> None:
    torch.manual_seed(0)
    layer = nn.Linear(24, 40, bias=bias)
    rows = -(-FUSED_MIN_WORK // (3 * 24 * 40))  # just enough rows for the fused path
    x = torch.randn(3, rows, 24) * 3
    strided = torch.randn(3, 24, rows).transpose(1, 2) * 3  # not contiguous
    with torch.inference_mode():
        for inp in (x, strided):
            assert fused_active(inp, 40)
            got = linear(inp, layer, activation)
            want = ACT[activation](F.linear(inp, layer.weight, layer.bias))
            assert got.shape == want.shape == (3, rows, 40)
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_fused_path_is_taken_only_where_it_may_be() -> None:
    rows = -(-FUSED_MIN_WORK // (8 * 10))  # the fewest: rows x in (8) x out (10) multiply-adds
    big = torch.randn(rows, 8)
    small = torch.randn(rows - 1, 8)
    with torch.inference_mode():
        assert fused_active(big, 10) and not fused_active(small, 10)
        assert not fused_active(big, 9)  # the work counts the outputs too
        assert not fused_active(big.double(), 10)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert not fused_active(big, 10)
        previous = set_fused(False)
        try:
            assert not fused_active(big, 10)
        finally:
            set_fused(previous)
    with torch.no_grad():
        assert fused_active(big, 10)
    # grad enabled: not the fused inference primitive (training has its own oneDNN Function)
    assert not fused_active(big, 10) and not fused_active(big.requires_grad_(), 10)
    assert fused.onednn_eligible(big, 10)


@pytest.mark.parametrize("activation", sorted(ACT))
@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("shape", [(24, 40), (16, 64), (64, 16)])  # square-ish, wide, tall
def test_training_linear_through_onednn_has_the_gradients_of_f_linear(
        activation: str, bias: bool, shape: tuple[int, int], monkeypatch) -> None:
    torch.manual_seed(0)
    fan_in, fan_out = shape
    layer = nn.Linear(fan_in, fan_out, bias=bias)
    rows = -(-FUSED_MIN_WORK // (3 * fan_in * fan_out))
    calls = []
    real = fused._primitive
    monkeypatch.setattr(fused, "_primitive", lambda *a: calls.append(1) or real(*a))
    for inp in (torch.randn(3, rows, fan_in), torch.randn(3, fan_in, rows).transpose(1, 2)):
        grads = []
        for use_onednn in (True, False):
            x = inp.detach().clone().requires_grad_()
            layer.zero_grad()
            previous = set_fused(use_onednn)
            try:
                y = linear(x, layer, activation)
            finally:
                set_fused(previous)
            (y * torch.linspace(-1, 1, fan_out)).square().sum().backward()
            grads.append([y, x.grad, layer.weight.grad] + ([layer.bias.grad] if bias else []))
        for got, want in zip(*grads, strict=True):
            torch.testing.assert_close(got, want, atol=2e-4, rtol=1e-4)
    # forward and input gradient, and the weight gradient of a 4x wider or taller weight
    assert len(calls) == 2 * (2 + int(max(shape) >= 3 * min(shape)))


def test_training_step_through_onednn_matches_the_plain_ops(scene, monkeypatch) -> None:
    """Every Linear of a network on the oneDNN training path: the loss gradients of all
    parameters are those of the plain ops."""
    monkeypatch.setattr(fused, "FUSED_MIN_WORK", 1)
    torch.manual_seed(0)
    net = MFPNet(hidden=16, heads=2, gate_hidden=4, ffn_mult=2, t_h=6, t_f=4, num_modes=2,
                 dropout=0.0).train()
    batch = collate_scenes([scene(3, 6, 4), scene(2, 6, 4, seed=1)])
    calls = []
    real = fused._primitive
    monkeypatch.setattr(fused, "_primitive", lambda *a: calls.append(1) or real(*a))
    grads = []
    for use_onednn in (True, False):
        net.zero_grad(set_to_none=True)
        previous = set_fused(use_onednn)
        try:
            out = net(batch)
        finally:
            set_fused(previous)
        (out["traj"].square().mean() + out["vel"].abs().mean()
         + out["logits"].logsumexp(-1).mean()).backward()
        grads.append({n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None})
    assert calls, "training at FUSED_MIN_WORK=1 should use the oneDNN path"
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 50
    for name, want in grads[1].items():
        torch.testing.assert_close(grads[0][name], want, atol=1e-5, rtol=1e-4, msg=name)


def test_weight_and_bias_reads_what_the_module_would() -> None:
    """The parameter-dict shortcut for plain Linear / LayerNorm, the attributes otherwise (a
    parametrized layer's weight is computed; a norm without affine has none)."""
    from torch.nn.utils import parametrize

    from mfp.model.fused import weight_and_bias

    class Doubled(nn.Module):
        def forward(self, w):
            return 2.0 * w

    plain, norm, bare = nn.Linear(4, 3), nn.LayerNorm(4), nn.LayerNorm(4, elementwise_affine=False)
    assert weight_and_bias(plain) == (plain.weight, plain.bias)
    assert weight_and_bias(norm) == (norm.weight, norm.bias)
    assert weight_and_bias(bare) == (None, None)
    assert weight_and_bias(nn.Linear(4, 3, bias=False))[1] is None
    twisted = nn.Linear(4, 3)
    parametrize.register_parametrization(twisted, "weight", Doubled())
    weight, bias = weight_and_bias(twisted)
    torch.testing.assert_close(weight, 2.0 * twisted.parametrizations.weight.original)
    x = torch.randn(2, 4)
    torch.testing.assert_close(linear(x, twisted), twisted(x))
