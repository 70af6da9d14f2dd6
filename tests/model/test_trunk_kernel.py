"""MFPNet's eager CPU inference in one kernel call (mfp/model/native.py `trunk`, branch_kernel.c
`mfp_trunk_forward`): the same function as the composed modules for the options that change
the forward (attention modes, filter, trend branch, shared offset, speed-scaled offsets, no
anchor, input scaling, mode counts, nuScenes timing), on padded batches with gaps; never stale
when the weights change or move; safe to call from several threads."""

from __future__ import annotations

import copy
import threading

import pytest
import torch

from mfp.data.batch import collate_scenes
from mfp.model import MFPNet, native

pytestmark = pytest.mark.skipif(native.unavailable() is not None,
                                reason=f"the kernel cannot be built here: {native.unavailable()}")


def perturbed(**kw) -> MFPNet:
    """A network in eval mode whose every weight is moved off its initialisation (the gates
    and mixes start symmetric, the shared offset and the type embedding start at zero)."""
    net = MFPNet(**kw).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return net


def padded_batch(scene, t_h: int = 20, t_f: int = 30):
    """Three scenes of 9, 1 and 4 agents (padding up to 9), neighbours with leading gaps, and a
    target whose last steps are unobserved (its anchor averages fewer steps)."""
    batch = collate_scenes([scene(9, t_h, t_f, seed=1, missing=4), scene(1, t_h, t_f, seed=2),
                            scene(4, t_h, t_f, seed=3, missing=2)])
    batch.hist_mask[2, 0, -2:] = False
    return batch


def assert_same(fused: dict, composed: dict, atol: float = 2e-5) -> None:
    assert fused.keys() == composed.keys()
    for key in composed:
        torch.testing.assert_close(fused[key], composed[key], atol=atol, rtol=1e-5)


def both(net: MFPNet, batch) -> tuple[dict, dict]:
    """net(batch) in inference mode through the kernel and through the composed modules."""
    with torch.inference_mode():
        assert native.trunk_eligible(net, batch.hist)
        fused = net(batch)
        previous = native.set_native(False)
        try:
            composed = net(batch)
        finally:
            native.set_native(previous)
    return fused, composed


def test_an_inference_forward_is_one_kernel_call(monkeypatch, scene) -> None:
    calls = []
    for name in ("trunk", "encode_agents", "temporal_branch", "social_stack", "mode_stack"):
        real = getattr(native, name)
        monkeypatch.setattr(native, name,
                            lambda *a, name=name, real=real, **k: calls.append(name)
                            or real(*a, **k))
    net = perturbed(t_h=20, t_f=30)
    fused, composed = both(net, padded_batch(scene))
    assert calls == ["trunk"]
    assert_same(fused, composed)


@pytest.mark.parametrize("options", [
    {},
    {"shared_offset": True},
    {"offset_speed_floor": 0.5},
    {"cv_anchor": False},
    {"input_scale": [20.0, 20.0, 5.0, 5.0]},
    {"num_modes": 1},
    {"num_modes": 10, "mode_layers": 1},
    {"temporal_attention": "weighted", "social_attention": "dense",
     "spatial_attention": "sparse"},
    {"temporal_attention": "sparse", "social_attention": "weighted",
     "spatial_attention": "dense", "social_layers": 1},
    {"filter": "none", "trend": False},
    {"hidden": 128, "heads": 4, "gate_hidden": 32},
], ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "default")
def test_the_kernel_equals_the_composed_network(options, scene) -> None:
    torch.manual_seed(7)
    net = perturbed(t_h=20, t_f=30, **options)
    assert_same(*both(net, padded_batch(scene)), atol=1e-4 if options.get("hidden") else 2e-5)


def test_the_nuscenes_timing(scene) -> None:
    """T_h = 5 (nuScenes at 2 Hz: the filter's bins fall to 2) and T_f = 12."""
    net = perturbed(t_h=5, t_f=12, num_modes=10, patch_len=2, patch_stride=1)
    assert_same(*both(net, padded_batch(scene, t_h=5, t_f=12)))


def test_the_thread_count_does_not_change_the_output(scene) -> None:
    net, batch = perturbed(t_h=20, t_f=30), padded_batch(scene)
    previous, outs = torch.get_num_threads(), []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            with torch.inference_mode():
                outs.append(net(batch))
    finally:
        torch.set_num_threads(previous)
    for out in outs[1:]:
        assert all(torch.equal(out[k], outs[0][k]) for k in out)


def test_every_kind_of_weight_change_is_seen(scene) -> None:
    """The kept plan follows the weights: contents changed in place (through `.data`, which no
    version counter sees: weight averaging), a `.data` swap, a replaced parameter, a
    checkpoint loaded into the network, and a deep copy (its own weights)."""
    net, batch = perturbed(t_h=20, t_f=30, shared_offset=True), padded_batch(scene)
    first, _ = both(net, batch)
    changes = [
        lambda: net.head.traj[2].weight.data.mul_(1.5),                    # read in place
        lambda: net.social.blocks[0].ffn[0].weight.data.add_(0.1),         # a packed matrix
        lambda: setattr(net.modes.queries, "data", net.modes.queries.data + 0.5),
        lambda: setattr(net.type_embed, "weight",
                        torch.nn.Parameter(net.type_embed.weight.detach() * 2.0)),
        lambda: net.load_state_dict(perturbed(t_h=20, t_f=30, shared_offset=True).state_dict()),
    ]
    previous = first
    for change in changes:
        with torch.no_grad():
            change()
        fused, composed = both(net, batch)
        assert_same(fused, composed)
        assert not torch.equal(fused["traj"], previous["traj"])
        previous = fused
    twin = copy.deepcopy(net)
    with torch.no_grad():
        twin.shared_offset[0].bias.add_(0.3)
    fused, composed = both(twin, batch)
    assert_same(fused, composed)
    assert not torch.equal(fused["traj"], previous["traj"])
    assert_same(both(net, batch)[0], previous)  # the original keeps its own weights


def test_replaced_submodules_are_followed(scene) -> None:
    """A submodule replaced after the first call is what the next call computes with, on both
    paths: a new head MLP and a new query projection (layers the composed path packs into one
    GEMM), a gate key projection without bias, an output projection, a closing norm."""
    from mfp.model.layers import MLP

    net, batch = perturbed(t_h=20, t_f=30), padded_batch(scene)
    previous = both(net, batch)[0]
    replacements = [
        lambda: setattr(net.head, "traj", MLP(64, 64, 60)),
        lambda: setattr(net.social.blocks[0].attn, "q", torch.nn.Linear(64, 64)),
        lambda: setattr(net.temporal.points.blocks[1].attn, "gate_k",
                        torch.nn.Linear(64, 16, bias=False)),
        lambda: setattr(net.social.blocks[0].attn, "out", torch.nn.Linear(64, 64)),
        lambda: setattr(net.modes, "norm", torch.nn.LayerNorm(64, elementwise_affine=True)),
    ]
    for replace in replacements:
        replace()
        with torch.no_grad():
            for p in net.parameters():
                p.add_(0.01 * torch.randn_like(p))
        fused, composed = both(net, batch)
        assert_same(fused, composed)
        assert not torch.equal(fused["traj"], previous["traj"])
        previous = fused


def test_an_agent_type_outside_the_embedding_is_refused(scene) -> None:
    net, batch = perturbed(t_h=20, t_f=30), padded_batch(scene)
    batch.agent_type[1, 0] = net.type_embed.num_embeddings
    with torch.inference_mode(), pytest.raises(IndexError, match="agent_type holds a value"):
        net(batch)


def test_weights_of_another_dtype_are_refused_with_the_fix(scene) -> None:
    """Converted after the first call (eligibility is cached per module): the network call and
    a stack called alone both refuse, naming the fix."""
    net, batch = perturbed(t_h=20, t_f=30), padded_batch(scene)
    nodes = torch.randn(3, 9, 64)
    with torch.inference_mode():
        net(batch)
        net.social(nodes, batch.agent_mask)
        net.head.vel[2].weight.data = net.head.vel[2].weight.data.double()
        with pytest.raises(TypeError, match=r"net\.float\(\)"):
            net(batch)
        up = net.social.blocks[1].ffn[0]
        up.weight.data = up.weight.data.double()
        with pytest.raises(TypeError, match=r"net\.float\(\)"):
            net.social(nodes, batch.agent_mask)


def test_a_graph_call_follows_tensors_that_moved(scene) -> None:
    """The operator's plan is kept per setting and re-pointed where a graph passes a tensor
    at a new address (AOTInductor materialises small constants afresh on every call): every
    pointer of the plan's structures is the address of the tensor now passed, and the outputs
    are those of the network with the new values."""
    net, batch = perturbed(t_h=20, t_f=30), padded_batch(scene)
    tensors, ints, floats = native._trunk_inputs(net)
    inputs = (batch.hist, batch.hist, batch.hist_mask, batch.agent_mask, batch.agent_type)
    with torch.inference_mode():
        want = net(batch)
        got = native._trunk_call(*inputs, tensors, ints, floats)
        plan = native._PLANS[(*ints, *floats)]
        small = [t is not None and t.numel() < 4 for t in tensors]  # gate biases, the filter's
        moved = [t + 0.25 if is_small else t for t, is_small in zip(tensors, small, strict=True)]
        again = native._trunk_call(*inputs, moved, ints, floats)
    assert native._PLANS[(*ints, *floats)] is plan and sum(small) >= 4
    for (holder, key), t in zip(plan.slots, moved, strict=True):
        pointer = holder[key] if isinstance(key, int) else getattr(holder, key)
        assert (pointer or 0) == (0 if t is None else t.data_ptr())
    assert_same(dict(zip(("traj", "vel", "logits"), got)), want, atol=0.0)
    with torch.no_grad():
        for t, is_small in zip(tensors, small, strict=True):
            if is_small:
                t.add_(0.25)
    fused, composed = both(net, batch)
    assert_same(dict(zip(("traj", "vel", "logits"), again)), composed)
    assert not torch.equal(again[0], got[0])


def test_concurrent_calls_give_the_serial_results(scene) -> None:
    """Threads share the network's plan (a call writes only its own batch structure)."""
    net = perturbed(t_h=20, t_f=30)
    batches = [padded_batch(scene), collate_scenes([scene(17, 20, 30, seed=s) for s in range(5)])]
    with torch.inference_mode():
        serial = [net(b) for b in batches]
    errors, results = [], {}

    def work(i: int) -> None:
        try:
            with torch.inference_mode():
                for _ in range(20):
                    out = net(batches[i % 2])
                    if not all(torch.equal(out[k], serial[i % 2][k]) for k in out):
                        results[i] = False
                        return
            results[i] = True
        except Exception as err:  # noqa: BLE001 (reported below)
            errors.append(err)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and results == {0: True, 1: True, 2: True, 3: True}
