"""The temporal-branch kernel (mfp/model/native.py `temporal_branch`, branch_kernel.c): the same
function as TemporalBranch's composed operators for every attention mode and mask, only in eager
CPU inference, and never stale when the weights change."""

from __future__ import annotations

import pytest
import torch

from mfp.data.batch import collate_scenes
from mfp.model import MFPNet, native
from mfp.model.spatial import ModeQueryDecoder, SocialEncoder
from mfp.model.temporal import TemporalBranch

pytestmark = pytest.mark.skipif(native.unavailable() is not None,
                                reason=f"the kernel cannot be built here: {native.unavailable()}")

MODES = ["selective", "weighted", "sparse", "dense"]


def branch(mode: str, length: int, layers: int, dim: int = 64, heads: int = 4,
           gate_hidden: int = 16, seed: int = 0) -> TemporalBranch:
    """A branch in eval mode with its gates and mixes moved off their symmetric start."""
    torch.manual_seed(seed)
    br = TemporalBranch(dim, length, heads, layers, mode, gate_hidden=gate_hidden,
                        dropout=0.1).eval()
    off_symmetric_start(br.blocks, mode)
    with torch.no_grad():
        for block in br.blocks:
            for norm in (block.norm_q, block.norm_ff):
                norm.weight.normal_(1.0, 0.2)
                norm.bias.normal_(std=0.2)
    return br


def observed(n: int, length: int) -> torch.Tensor:
    """Full rows, leading gaps, an inner gap, one step, none at all."""
    valid = torch.ones(n, length, dtype=torch.bool)
    valid[1, : length // 2] = False
    if length > 4:
        valid[2, 1:3] = False
    valid[3, :-1] = False
    valid[4] = False
    return valid


def both_paths(fn):
    """fn() in inference mode with the kernels and with the composed operators."""
    with torch.inference_mode():
        fused = fn()
        previous = native.set_native(False)
        try:
            composed = fn()
        finally:
            native.set_native(previous)
    return fused, composed


def kernel_and_composed(br: TemporalBranch, tokens: torch.Tensor, valid: torch.Tensor):
    with torch.inference_mode():
        assert native.stack_eligible(br, tokens)
    return both_paths(lambda: br(tokens, valid))


def off_symmetric_start(blocks, mode: str) -> None:
    """Move the gates and mixes of `blocks` off their symmetric initialisation."""
    with torch.no_grad():
        for block in blocks:
            if mode == "selective":
                block.attn.gate_out.weight.normal_(std=0.7)
                block.attn.gate_out.bias.normal_(std=0.5)
            if mode == "weighted":
                block.attn.mix_logits.copy_(torch.tensor([0.4, -0.3]))


def scene_masks(agents: int) -> torch.Tensor:
    """[3, agents]: a full scene, one with padding, the target alone."""
    agent_mask = torch.ones(3, agents, dtype=torch.bool)
    agent_mask[1, agents // 2 + 1:] = False
    agent_mask[2, 1:] = False
    return agent_mask


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(("length", "layers"), [(1, 1), (10, 2), (20, 2), (20, 1), (33, 3)])
def test_the_kernel_equals_the_masked_stack(mode, length, layers) -> None:
    """Every agent's summary state, for agents with gaps, a single step or no step observed,
    sequences below, at and across whole 16-lane vectors, one to three blocks."""
    br = branch(mode, length, layers, seed=length + layers)
    tokens = torch.randn(7, length, 64)
    fused, composed = kernel_and_composed(br, tokens, observed(7, length))
    torch.testing.assert_close(fused, composed, atol=2e-5, rtol=1e-5)


@pytest.mark.parametrize(("dim", "heads", "gate_hidden"), [(32, 2, 32), (128, 4, 16), (96, 2, 48)])
def test_other_widths_and_strided_tokens(dim, heads, gate_hidden) -> None:
    """Head widths of 16, 32 and 48 lanes; tokens as a strided view (unit stride along D)."""
    br = branch("selective", 12, 2, dim=dim, heads=heads, gate_hidden=gate_hidden, seed=3)
    tokens = torch.randn(6, 12, dim + 16)[..., 8:8 + dim]
    fused, composed = kernel_and_composed(br, tokens, observed(6, 12))
    torch.testing.assert_close(fused, composed, atol=3e-5, rtol=1e-5)


def test_wide_heads_through_the_whole_network(scene) -> None:
    """A network of width 128 with 4 heads (32 lanes each) through the network's kernel call
    (tests/model/test_trunk_kernel.py) and through the encoder call alone."""
    torch.manual_seed(5)
    net = MFPNet(t_h=20, t_f=30, hidden=128, heads=4).eval()
    off_symmetric_start(net.modes.blocks, "selective")  # (the social stack is dense)
    batch = collate_scenes([scene(7, 20, 30, seed=3, missing=5), scene(3, 20, 30, seed=4)])
    with torch.inference_mode():
        assert native.encoder_eligible(net, batch.hist.flatten(0, 1))
        assert native.stack_eligible(net.social, batch.hist)
    fused, composed = both_paths(lambda: net(batch))
    for key in composed:
        torch.testing.assert_close(fused[key], composed[key], atol=2e-4, rtol=1e-5)
    feats, valid = batch.hist.flatten(0, 1), batch.hist_mask.flatten(0, 1)
    fused, composed = both_paths(lambda: net.encode_agents(feats, valid))
    torch.testing.assert_close(fused, composed, atol=2e-4, rtol=1e-5)


def test_widths_outside_whole_vectors_keep_the_composed_path() -> None:
    br = branch("selective", 8, 2, dim=24, heads=2, gate_hidden=5)
    with torch.inference_mode():
        assert not native.stack_eligible(br, torch.randn(2, 8, 24))


def test_it_runs_only_in_eager_inference(monkeypatch) -> None:
    calls = []
    real = native.temporal_branch
    monkeypatch.setattr(native, "temporal_branch",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    br = branch("selective", 10, 2)
    tokens, valid = torch.randn(3, 10, 64), torch.ones(3, 10, dtype=torch.bool)
    br(tokens, valid)  # autograd records
    with torch.no_grad():
        br.train()
        br(tokens, valid)  # dropout active
        br.eval()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            br(tokens, valid)
    assert calls == []
    with torch.no_grad():
        br(tokens, valid)
    assert calls == [1]


def test_changed_weights_are_read_on_the_next_call() -> None:
    """Weight averaging swaps parameters through `.data` (no version counter sees it): the
    kernel packs the weights on every call and reads each parameter from its module, so the
    next call computes with the new ones, whichever way they changed."""
    br = branch("selective", 10, 2)
    tokens, valid = torch.randn(5, 10, 64), observed(5, 10)
    with torch.inference_mode():
        before = br(tokens, valid)
    for p in br.parameters():
        p.data.copy_(p.data * 0.9 + 0.01)
    fused, composed = kernel_and_composed(br, tokens, valid)
    assert (fused - before).abs().max() > 1e-3
    torch.testing.assert_close(fused, composed, atol=2e-5, rtol=1e-5)
    # a parameter replaced by another object (load_state_dict(assign=True) does this), and
    # one given new storage
    out = br.blocks[0].attn.out
    out.weight = torch.nn.Parameter(out.weight.detach() * 1.5)
    br.blocks[1].ffn[0].bias.data = br.blocks[1].ffn[0].bias.data + 0.3
    fused_again, composed_again = kernel_and_composed(br, tokens, valid)
    assert (fused_again - fused).abs().max() > 1e-3
    torch.testing.assert_close(fused_again, composed_again, atol=2e-5, rtol=1e-5)


def test_the_thread_count_does_not_change_the_result() -> None:
    br = branch("selective", 20, 2)
    tokens, valid = torch.randn(37, 20, 64), observed(37, 20)
    previous = torch.get_num_threads()
    outs = []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            with torch.inference_mode():
                outs.append(br(tokens, valid))
    finally:
        torch.set_num_threads(previous)
    assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], outs[2])


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("agents", [1, 5, 17, 40])
def test_the_social_stack_equals_the_composed_blocks(mode, agents) -> None:
    """SocialEncoder in one call: every agent's row (padding agents too, which attend to the
    real ones) equals the composed blocks', for scene sizes below, at and across whole
    vectors."""
    torch.manual_seed(agents)
    encoder = SocialEncoder(64, 4, 2, mode, dropout=0.1).eval()
    off_symmetric_start(encoder.blocks, mode)
    nodes, agent_mask = torch.randn(3, agents, 64), scene_masks(agents)
    with torch.inference_mode():
        assert native.stack_eligible(encoder, nodes)
    fused, composed = both_paths(lambda: encoder(nodes, agent_mask))
    torch.testing.assert_close(fused, composed, atol=2e-5, rtol=1e-5)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(("modes", "agents"), [(6, 1), (6, 17), (10, 40), (1, 5)])
def test_the_mode_query_stack_equals_the_composed_blocks(mode, modes, agents) -> None:
    """ModeQueryDecoder in one call: the queries attend to the real agents of their scene
    (padding masked) through each block's own context LayerNorm."""
    torch.manual_seed(modes + agents)
    decoder = ModeQueryDecoder(64, modes, 4, 2, mode, dropout=0.1).eval()
    off_symmetric_start(decoder.blocks, mode)
    with torch.no_grad():
        for block in decoder.blocks:
            block.norm_kv.weight.normal_(1.0, 0.2)
            block.norm_kv.bias.normal_(std=0.2)
    nodes, agent_mask = torch.randn(3, agents, 64), scene_masks(agents)
    with torch.inference_mode():
        assert native.stack_eligible(decoder, nodes)
    fused, composed = both_paths(lambda: decoder(nodes, agent_mask, anchor=nodes[:, 0]))
    torch.testing.assert_close(fused, composed, atol=2e-5, rtol=1e-5)


@pytest.mark.parametrize(("t_h", "patch", "stride", "experts"),
                         [(20, 4, 2, 3), (5, 2, 1, 3), (8, 2, 1, 2), (30, 6, 3, 4)])
@pytest.mark.parametrize(("filt", "trend"), [("moe", True), ("none", True), ("moe", False)])
def test_the_encoder_equals_the_composed_modules(t_h, patch, stride, experts, filt,
                                                 trend) -> None:
    """MFPNet.encode_agents in one call (fill, embedding, MoE filter, both branches, fusion)
    for the presets' history lengths, with and without the filter and the trend branch, for
    agents observed fully, from a later step, with gaps, at one step and never."""
    torch.manual_seed(t_h + experts)
    net = MFPNet(t_h=t_h, t_f=12, patch_len=patch, patch_stride=stride, experts=experts,
                 filter=filt, trend=trend).eval()
    with torch.no_grad():
        if filt == "moe":
            net.filter.gate.weight.normal_(std=2.0)  # gates away from uniform
        for p in net.temporal.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    feats = torch.randn(9, t_h, 4) * 3
    valid = observed(9, t_h)
    with torch.inference_mode():
        assert native.encoder_eligible(net, feats)
    fused, composed = both_paths(lambda: net.encode_agents(feats, valid))
    torch.testing.assert_close(fused, composed, atol=3e-5, rtol=1e-5)


def test_the_packed_weight_cache_sees_every_change() -> None:
    """The packed weights are kept between calls behind a hash of the weights' contents: one
    changed element of one packed matrix, a copied network (its own parameters, a copy of the
    cache) and an in-place swap of two rows are each computed with the weights of the call."""
    import copy

    net = MFPNet(t_h=20, t_f=12).eval()
    feats, valid = torch.randn(6, 20, 4), observed(6, 20)

    def check(model) -> torch.Tensor:
        fused, composed = both_paths(lambda: model.encode_agents(feats, valid))
        torch.testing.assert_close(fused, composed, atol=3e-5, rtol=1e-5)
        return fused

    first = check(net)
    with torch.no_grad():
        net.temporal.points.blocks[0].ffn[3].weight.data[5, 7] += 0.5  # one element, via .data
    second = check(net)
    assert not torch.equal(first, second)
    twin = copy.deepcopy(net)
    with torch.no_grad():
        up = twin.temporal.trends.blocks[1].ffn[0].weight
        up.data[[0, 1]] = up.data[[1, 0]].clone()  # two rows swapped: the same multiset of words
    assert not torch.equal(check(twin), second)
    torch.testing.assert_close(check(net), second)  # the original keeps its own weights
