"""mfp.model.packed: one GEMM for several Linears equals the Linears one by one, in training
(gradients per layer) and at inference (the layers' parameters are views of one stacked
tensor, which follows every parameter update; a parameter moved elsewhere is stacked afresh)."""

from __future__ import annotations

import copy
import io

import pytest
import torch
from torch import nn

from mfp.model import MFPNet
from mfp.model.attention import SelectiveAttention, build_attention_mask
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


def _shares_storage(packed: PackedLinear) -> bool:
    with torch.inference_mode():
        weight, _ = packed.packed()
    return weight.data_ptr() == packed.layers[0].weight.data_ptr()


def test_inference_reads_the_parameters_in_place() -> None:
    """No stacked copy at inference: the parameters are row blocks of the packed weight."""
    layers = _layers()
    packed = PackedLinear(*layers)
    assert _shares_storage(packed)
    weight, bias = packed.packed()  # with grad: stacked afresh, for autograd
    assert weight.data_ptr() != layers[0].weight.data_ptr() and weight.requires_grad
    part = packed.part(1, 3)
    assert part.layers == layers[1:] and _shares_storage(part)
    x = torch.randn(3, 8)
    with torch.inference_mode():
        torch.testing.assert_close(part(x), _separate(layers[1:], x))


@pytest.mark.parametrize("change", ["data", "assign", "deepcopy", "new_bias"])
def test_a_parameter_given_new_storage_is_stacked_afresh(change: str) -> None:
    layers = _layers()
    packed = PackedLinear(*layers)
    x = torch.randn(3, 8)
    if change == "data":
        layers[1].weight.data = torch.randn(7, 8)
    elif change == "assign":
        layers[0].load_state_dict({"weight": torch.randn(5, 8), "bias": torch.randn(5)},
                                  assign=True)
    elif change == "deepcopy":
        layers, packed = copy.deepcopy((layers, packed))
        with torch.no_grad():
            layers[2].weight.mul_(-1.0)
    else:
        layers[2].bias = nn.Parameter(torch.randn(3))
    assert not _shares_storage(packed)  # deepcopy clones each parameter on its own
    with torch.inference_mode():
        torch.testing.assert_close(packed(x), _separate(layers, x))


def test_a_saved_and_loaded_module_keeps_sharing() -> None:
    layers = _layers()
    packed = PackedLinear(*layers)
    buffer = io.BytesIO()
    torch.save((layers, packed), buffer)
    buffer.seek(0)
    layers, packed = torch.load(buffer, weights_only=False)
    assert _shares_storage(packed) and packed._intact()


def test_attention_projections_share_one_storage() -> None:
    """Self-attention's packed projection and the query / context halves of cross-attention
    read the same tensors, and stay correct after a state_dict load."""
    attn = SelectiveAttention(16, 2, "selective", gate_hidden=4).eval()
    for proj in (attn.self_proj, attn.query_proj, attn.context_proj):
        assert _shares_storage(proj)
    assert attn.query_proj.layers == (attn.gate_q, attn.q)
    assert attn.context_proj.layers == (attn.kv, attn.gate_k)
    twin = SelectiveAttention(16, 2, "selective", gate_hidden=4).eval()
    attn.load_state_dict(twin.state_dict())
    assert _shares_storage(attn.self_proj)
    x, ctx = torch.randn(2, 5, 16), torch.randn(2, 7, 16)
    with torch.inference_mode():
        for q, c in ((x, x), (x, ctx)):
            mask = build_attention_mask(torch.ones(2, c.shape[1], dtype=torch.bool))
            torch.testing.assert_close(attn(q, c, mask), twin(q, c, mask))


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


def test_layers_must_read_the_same_input_width() -> None:
    with pytest.raises(ValueError, match="input widths"):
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
