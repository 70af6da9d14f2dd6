"""mfp.model.fused: the oneDNN Linear + bias + activation path is the same function as
`F.linear` + activation, and it is taken only where it may be (eager CPU fp32 inference on
large inputs), never where autograd, autocast, tracing or compiling needs the standard ops."""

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
    assert not fused_active(big, 10)  # grad enabled: training keeps autograd-aware ops
    assert not fused_active(big.requires_grad_(), 10)


def test_training_step_never_calls_the_primitive(scene, monkeypatch) -> None:
    """With gradients on, the fused op must not run (it has no autograd formula)."""
    def boom(*args, **kwargs):
        raise AssertionError("oneDNN primitive called while autograd records")

    monkeypatch.setattr(fused, "FUSED_MIN_WORK", 1)
    net = MFPNet(hidden=16, heads=2, gate_hidden=4, ffn_mult=2, t_h=6, t_f=4, num_modes=2)
    batch = collate_scenes([scene(3, 6, 4), scene(2, 6, 4, seed=1)])
    calls = []
    real = fused._primitive
    monkeypatch.setattr(fused, "_primitive", lambda *a: calls.append(1) or real(*a))
    with torch.inference_mode():
        net.eval()(batch)
    assert calls, "inference at FUSED_MIN_WORK=1 should use the primitive"
    monkeypatch.setattr(fused, "_primitive", boom)
    out = net.train()(batch)
    (out["traj"].sum() + out["vel"].sum() + out["logits"].sum()).backward()
    assert net.head.traj[0].weight.grad is not None and net.embed.mlp[0].weight.grad is not None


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
