"""mfp.model.packed: one GEMM for several Linears equals the Linears one by one, in training
(gradients per layer) and at inference (a cached stacked copy that follows every parameter
update)."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from mfp.model import MFPNet
from mfp.model.packed import PackedLinear


def _layers() -> tuple[nn.Linear, ...]:
    return nn.Linear(8, 5), nn.Linear(8, 7), nn.Linear(8, 3, bias=False)


def _separate(layers, x: torch.Tensor) -> torch.Tensor:
    return torch.cat([layer(x) for layer in layers], dim=-1)


@pytest.mark.parametrize("grad_mode", ["train", "no_grad", "inference"])
def test_packed_equals_the_layers_one_by_one(grad_mode: str) -> None:
    layers = _layers()
    packed = PackedLinear(*layers)
    x = torch.randn(2, 4, 8)
    ctx = {"train": torch.enable_grad, "no_grad": torch.no_grad,
           "inference": torch.inference_mode}[grad_mode]
    with ctx():
        got, want = packed(x), _separate(layers, x)
    torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-6)
    assert [p.shape[-1] for p in packed.split(got)] == [5, 7, 3]


def test_block_diagonal_gives_each_layer_its_own_input_slice() -> None:
    layers = nn.Linear(4, 6), nn.Linear(3, 2), nn.Linear(5, 1)
    packed = PackedLinear(*layers, block_diagonal=True)
    parts = [torch.randn(3, 4), torch.randn(3, 3), torch.randn(3, 5)]
    want = torch.cat([layer(p) for layer, p in zip(layers, parts, strict=True)], dim=-1)
    with torch.inference_mode():
        got = packed(torch.cat(parts, dim=-1), "relu")
    torch.testing.assert_close(got, want.relu(), atol=1e-6, rtol=1e-6)


def test_training_gradients_reach_each_layer_unchanged() -> None:
    layers = _layers()
    twins = copy.deepcopy(layers)
    x = torch.randn(6, 8)
    PackedLinear(*layers)(x, "gelu").square().sum().backward()
    torch.nn.functional.gelu(_separate(twins, x)).square().sum().backward()
    for a, b in zip(layers, twins, strict=True):
        for p, q in zip(a.parameters(), b.parameters(), strict=True):
            torch.testing.assert_close(p.grad, q.grad, atol=1e-6, rtol=1e-6)


def test_outputs_follow_every_parameter_update() -> None:
    layers = _layers()
    packed = PackedLinear(*layers)
    x = torch.randn(3, 8)

    def check() -> None:
        with torch.inference_mode():
            got = packed(x.to(layers[0].weight.dtype))
        with torch.no_grad():
            want = _separate(layers, x.to(layers[0].weight.dtype))
        torch.testing.assert_close(got, want, atol=1e-6, rtol=1e-6)

    check()
    optimiser = torch.optim.AdamW([p for layer in layers for p in layer.parameters()], lr=0.1)
    _separate(layers, x).sum().backward()
    optimiser.step()  # in-place updates
    check()
    with torch.no_grad():
        nn.init.normal_(layers[1].weight)
    check()
    layers[2].load_state_dict({"weight": torch.randn(3, 8)})
    check()
    for layer in layers:
        layer.double()  # new storage
    check()
    layers[0].weight.data.mul_(2.0)  # no version counter sees this: nothing may be cached
    check()


def test_inference_outputs_can_be_read_outside_inference_mode() -> None:
    layers = _layers()
    packed = PackedLinear(*layers)
    x = torch.randn(3, 8)
    with torch.inference_mode():
        packed(x)
    with torch.no_grad():
        torch.testing.assert_close(packed(x), _separate(layers, x))
    y = packed(x.requires_grad_())  # autograd: built afresh from the parameters
    y.sum().backward()
    assert all(p.grad is not None for layer in layers for p in layer.parameters())


def test_different_input_widths_need_block_diagonal() -> None:
    with pytest.raises(ValueError, match="block_diagonal"):
        PackedLinear(nn.Linear(4, 2), nn.Linear(5, 2))


def test_packing_adds_no_state() -> None:
    """Checkpoints keep exactly the separate layers' names (old checkpoints load strictly)."""
    net = MFPNet(hidden=16, heads=2, t_h=8, t_f=6, num_modes=3)
    names = set(net.state_dict())
    assert not any("proj" in n or "packed" in n for n in names)
    assert {"temporal.points.blocks.0.attn.q.weight", "temporal.points.blocks.0.attn.kv.weight",
            "temporal.points.blocks.0.attn.gate_q.bias", "head.traj.0.weight"} <= names


def test_layers_built_in_inference_mode() -> None:
    with torch.inference_mode():
        layers = _layers()
        packed = PackedLinear(*layers)
        x = torch.randn(3, 8)
        torch.testing.assert_close(packed(x), _separate(layers, x))
        layers[0].weight.mul_(3.0)
        torch.testing.assert_close(packed(x), _separate(layers, x))
