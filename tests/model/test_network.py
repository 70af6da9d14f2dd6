import pytest
import torch

from mfp.data.batch import collate_scenes
from mfp.model import native
from mfp.model.network import MFPNet

PRESETS = {
    "10hz": dict(t_h=20, t_f=30, patch_len=4, patch_stride=2),
    "2hz": dict(t_h=5, t_f=12, patch_len=2, patch_stride=1),
}
SMALL = dict(hidden=16, heads=2, gate_hidden=8, ffn_mult=2, dropout=0.0)
ABLATIONS = {
    "no_filter": dict(filter="none"),
    "no_trend": dict(trend=False),
    "no_tsam": dict(temporal_attention="dense"),
    "no_ssam": dict(spatial_attention="dense"),
    "dense": dict(temporal_attention="dense", spatial_attention="dense"),
    "sparse": dict(temporal_attention="sparse", spatial_attention="sparse"),
    "weighted": dict(temporal_attention="weighted", spatial_attention="weighted"),
}


def _net(preset: str = "10hz", **kw) -> MFPNet:
    torch.manual_seed(0)
    return MFPNet(**{**PRESETS[preset], **SMALL, **kw}).eval()


def _steps(preset: str) -> tuple[int, int]:
    return PRESETS[preset]["t_h"], PRESETS[preset]["t_f"]


def _count(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def _close(a: dict, b: dict, atol: float = 1e-5) -> None:
    for key in ("traj", "vel", "logits"):
        torch.testing.assert_close(a[key], b[key], atol=atol, rtol=1e-5)


@pytest.mark.parametrize("k", [1, 5, 6, 10])
@pytest.mark.parametrize("preset", list(PRESETS))
def test_output_shapes(preset: str, k: int, scene) -> None:
    t_h, t_f = _steps(preset)
    batch = collate_scenes([scene(a, t_h, t_f, seed=a) for a in (3, 8)])
    out = _net(preset, num_modes=k)(batch)
    assert out["traj"].shape == (2, k, t_f, 2)
    assert out["vel"].shape == (2, k, t_f, 2)
    assert out["logits"].shape == (2, k)
    assert all(torch.isfinite(v).all() for v in out.values())


@pytest.mark.parametrize(("preset", "k"), [("10hz", 6), ("2hz", 5)])
def test_default_width_runs(preset: str, k: int, scene) -> None:
    t_h, t_f = _steps(preset)
    model = MFPNet(**PRESETS[preset], num_modes=k).eval()
    out = model(collate_scenes([scene(17, t_h, t_f)]))
    assert out["traj"].shape == (1, k, t_f, 2)


@pytest.mark.parametrize("preset", list(PRESETS))
def test_padded_agents_change_nothing(preset: str, scene) -> None:
    t_h, t_f = _steps(preset)
    model = _net(preset)
    small = scene(4, t_h, t_f, seed=1)
    alone = model(collate_scenes([small]))
    padded = collate_scenes([small, scene(11, t_h, t_f, seed=2)])
    # padding agents hold garbage too: masks alone must keep them out
    garbage = padded.hist.clone()
    garbage[0, 4:] = torch.randn_like(garbage[0, 4:]) * 100
    batched = model(padded.replace(hist=garbage))
    _close({k: v[:1] for k, v in batched.items()}, alone)


@pytest.mark.parametrize("preset", list(PRESETS))
def test_padded_steps_change_nothing(preset: str, scene) -> None:
    t_h, t_f = _steps(preset)
    model = _net(preset)
    batch = collate_scenes([scene(6, t_h, t_f, seed=3, missing=3)])
    assert not batch.hist_mask.all()
    noisy = torch.where(batch.hist_mask[..., None], batch.hist, torch.randn_like(batch.hist) * 100)
    _close(model(batch.replace(hist=noisy)), model(batch))


@pytest.mark.parametrize("num_agents", [1, 60])
def test_single_agent_and_crowded_scenes(num_agents: int, scene) -> None:
    model = _net()
    out = model(collate_scenes([scene(num_agents, 20, 30), scene(5, 20, 30, seed=4)]))
    assert out["traj"].shape == (2, 6, 30, 2)
    assert all(torch.isfinite(v).all() for v in out.values())


@pytest.mark.parametrize("preset", list(PRESETS))
def test_neighbour_permutation_leaves_prediction_unchanged(preset: str, scene) -> None:
    t_h, t_f = _steps(preset)
    model = _net(preset)
    batch = collate_scenes([scene(9, t_h, t_f, seed=5)])
    perm = torch.cat([torch.zeros(1, dtype=torch.long), 1 + torch.randperm(8)])
    assert not torch.equal(perm, torch.arange(9))
    shuffled = batch.replace(
        hist=batch.hist[:, perm], hist_mask=batch.hist_mask[:, perm],
        agent_mask=batch.agent_mask[:, perm], agent_type=batch.agent_type[:, perm],
    )
    _close(model(shuffled), model(batch))


def test_target_is_not_interchangeable_with_a_neighbour(scene) -> None:
    model = _net()
    batch = collate_scenes([scene(5, 20, 30, seed=6, missing=0)])
    swap = torch.tensor([1, 0, 2, 3, 4])
    swapped = batch.replace(hist=batch.hist[:, swap], agent_type=batch.agent_type[:, swap])
    assert not torch.allclose(model(swapped)["traj"], model(batch)["traj"], atol=1e-4)


def _trained_gates(model: torch.nn.Module) -> torch.nn.Module:
    """Give zero-initialised gate outputs random weights, as after some training (at init the
    selective gate is exactly 0.5, the same mix as `weighted`'s initial scalars)."""
    for module in model.modules():
        if hasattr(module, "gate_out"):
            torch.nn.init.normal_(module.gate_out.weight)
    return model


def _shared_weights(src: torch.nn.Module, dst: torch.nn.Module) -> None:
    """Copy every parameter whose name and shape both models share."""
    own = dst.state_dict()
    dst.load_state_dict(
        {k: v for k, v in src.state_dict().items() if k in own and own[k].shape == v.shape},
        strict=False,
    )


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_each_ablation_changes_the_computation(name: str, scene) -> None:
    full = _trained_gates(_net())
    ablated = _net(**ABLATIONS[name])
    _shared_weights(full, ablated)
    if name != "sparse":  # the sparse variant keeps every parameter; it differs in output only
        assert _count(ablated) != _count(full)
    batch = collate_scenes([scene(5, 20, 30, seed=7), scene(3, 20, 30, seed=8)])
    out_full, out_ablated = full(batch), ablated(batch)
    assert not torch.allclose(out_full["traj"], out_ablated["traj"], atol=1e-5)
    ablated.train()
    loss = sum(v.square().mean() for v in ablated(batch).values())
    loss.backward()
    assert torch.isfinite(loss)
    assert all(torch.isfinite(p.grad).all() for p in ablated.parameters())


def test_gradients_reach_every_parameter(scene) -> None:
    # zero-initialised gate outputs pass no gradient to the gate's first layer at step 0
    model = _trained_gates(_net()).train()
    scenes = [scene(6, 20, 30, seed=s) for s in range(3)]
    for i, s in enumerate(scenes):
        s.agent_type[:] = (i * 2 + torch.arange(6).numpy()) % 5  # every agent class occurs
    out = model(collate_scenes(scenes))
    loss = out["traj"].abs().mean() + out["vel"].abs().mean() + out["logits"].logsumexp(-1).mean()
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []


def test_bad_configuration_is_rejected(scene) -> None:
    with pytest.raises(ValueError, match="filter"):
        MFPNet(filter="fft")
    with pytest.raises(ValueError, match="temporal_attention"):
        MFPNet(temporal_attention="softmax")
    with pytest.raises(ValueError, match="t_h"):
        _net("10hz")(collate_scenes([scene(3, 5, 12)]))


def test_forward_has_no_data_dependent_control_flow(scene) -> None:
    """torch.export refuses `.item()` and branches on tensor values (host-device syncs on a
    GPU); tracing with symbolic batch and agent axes proves the forward has neither."""
    from mfp.export import TensorInputs  # the wrapper task=export traces

    wrapped = TensorInputs(_net())
    batch = collate_scenes([scene(5, 20, 30), scene(3, 20, 30, seed=1)])
    args = (batch.hist, batch.hist_mask, batch.agent_mask, batch.agent_type)
    dims = {0: torch.export.Dim("B", min=1, max=1024), 1: torch.export.Dim("A", min=1, max=512)}
    exported = torch.export.export(wrapped, args, dynamic_shapes=(dims,) * 4, strict=False)
    other = collate_scenes([scene(9, 20, 30, seed=s) for s in range(3)])
    other_args = (other.hist, other.hist_mask, other.agent_mask, other.agent_type)
    for got, want in zip(exported.module()(*other_args), wrapped(*other_args), strict=True):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_input_scale_reparameterises_the_embedding_first_layer(scene) -> None:
    """Dividing the history features by `input_scale` is the same network as the unscaled one
    whose first embedding layer has its input columns divided by the scales; the CV anchor
    still reads the raw velocities, and the scales are config, not checkpoint state."""
    scale = [20.0, 20.0, 5.0, 5.0]
    batch = collate_scenes([scene(a, 20, 30, seed=a) for a in (3, 8)])
    scaled, plain = _net(input_scale=scale), _net()
    assert scaled.state_dict().keys() == plain.state_dict().keys()
    with torch.no_grad():
        plain.embed.mlp[0].weight.div_(torch.tensor(scale))
    _close(scaled(batch), plain(batch), atol=1e-4)
    assert not torch.allclose(_net(input_scale=scale)(batch)["traj"], _net()(batch)["traj"])


@pytest.mark.parametrize("bad", [[20.0, 20.0, 5.0], [20.0, 0.0, 5.0, 5.0], [1, 1, 1, -1]])
def test_input_scale_needs_one_positive_divisor_per_feature(bad) -> None:
    with pytest.raises(ValueError, match="input_scale must hold 4 positive divisors"):
        _net(input_scale=bad)


def test_offset_speed_floor_scales_the_offsets_by_the_anchor_speed(scene) -> None:
    """With `offset_speed_floor`, each mode's offset from the constant-velocity anchor (positions
    and velocities) is the unscaled network's offset times |v| + floor, v the anchor velocity;
    the parameters are the same, and a standing target keeps offsets of `floor` times the
    unscaled ones."""
    from mfp.model.baselines import recent_velocity

    batch = collate_scenes([scene(a, 20, 30, seed=a) for a in (3, 8)])
    scaled, plain = _net(offset_speed_floor=0.5), _net()
    assert scaled.state_dict().keys() == plain.state_dict().keys()
    v = recent_velocity(batch.hist, batch.hist_mask, plain.cv_window).view(-1, 1, 1, 2)
    assert bool((v.norm(dim=-1) > 0.5).all())  # moving targets: the scaling is visible
    horizon = plain.horizon.view(1, 1, -1, 1)
    with torch.no_grad():
        got, want = scaled(batch), plain(batch)
    speed = v.norm(dim=-1, keepdim=True) + 0.5
    torch.testing.assert_close(got["traj"] - horizon * v, (want["traj"] - horizon * v) * speed,
                               atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(got["vel"] - v, (want["vel"] - v) * speed, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(got["logits"], want["logits"])


@pytest.mark.parametrize("kw", [dict(offset_speed_floor=0.0), dict(offset_speed_floor=-1.0),
                                dict(offset_speed_floor=0.5, cv_anchor=False)])
def test_offset_speed_floor_needs_the_anchor_and_a_positive_floor(kw) -> None:
    with pytest.raises(ValueError, match="offset_speed_floor scales the offsets"):
        _net(**kw)


def test_shared_offset_adds_one_scene_dependent_offset_to_every_mode(scene) -> None:
    """With `shared_offset`, every mode's positions are the plain network's (same weights) plus
    one offset per scene, the same for each mode and different between scenes; velocities and
    logits are the plain network's. A loss on a single mode trains the shared head."""
    batch = collate_scenes([scene(a, 20, 30, seed=a) for a in (3, 8)])
    plain, shared = _net(), _net(shared_offset=True)
    missing = shared.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("shared_offset.") for k in missing)
    with torch.no_grad():
        got, want = shared(batch), plain(batch)
    delta = got["traj"] - want["traj"]  # [B, K, T_f, 2]
    torch.testing.assert_close(delta, delta[:, :1].expand_as(delta), atol=1e-5, rtol=0)
    assert float((delta[0, 0] - delta[1, 0]).abs().max()) > 1e-3  # it depends on the scene
    torch.testing.assert_close(got["vel"], want["vel"])
    torch.testing.assert_close(got["logits"], want["logits"])
    shared.train()
    shared(batch)["traj"][:, 2].square().mean().backward()  # one mode, as winner-takes-all does
    assert all(p.grad is not None and float(p.grad.abs().sum()) > 0
               for p in shared.shared_offset.parameters())


def _values_and_grads(net: MFPNet, batch) -> tuple[dict, dict]:
    net.zero_grad()
    out = net(batch)
    (out["traj"].square().mean() + out["vel"].abs().mean() + out["logits"].logsumexp(-1).mean()
     ).backward()
    grads = {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}
    return {k: v.detach() for k, v in out.items()}, grads


def test_checkpointed_agent_encoders_give_the_same_values_and_gradients(scene, saved_for_backward) -> None:
    """Above `chunk_rows` agent rows the per-agent encoders run in checkpointed chunks in
    training: the same function and the same gradients, with less kept for backward."""
    batch = collate_scenes([scene(a, 20, 30, seed=a) for a in (3, 8, 5)])  # 3 x 8 = 24 rows
    plain, chunked = _net().train(), _net(chunk_rows=5).train()  # dropout 0: no masks
    out_p, grad_p = _values_and_grads(plain, batch)
    out_c, grad_c = _values_and_grads(chunked, batch)
    _close(out_c, out_p)
    assert grad_c.keys() == grad_p.keys() and len(grad_p) > 20
    for name in grad_p:
        torch.testing.assert_close(grad_c[name], grad_p[name], atol=1e-5, rtol=1e-4)
    # the chunks are recomputed in backward: autograd keeps little more than their inputs
    assert saved_for_backward(lambda: chunked(batch)) < 0.5 * saved_for_backward(lambda: plain(batch))


def test_chunk_rows_leaves_batches_up_to_the_threshold_alone(scene, saved_for_backward) -> None:
    batch = collate_scenes([scene(a, 20, 30, seed=a) for a in (3, 8)])  # 2 x 8 = 16 rows
    def saved(**kw) -> int:
        net = _net(**kw).train()
        return saved_for_backward(lambda: net(batch))

    plain = saved()
    assert saved(chunk_rows=16) == plain
    assert saved(chunk_rows=15) < 0.5 * plain
    with pytest.raises(ValueError, match="chunk_rows"):
        _net(chunk_rows=0)


def test_chunked_evaluation_gives_the_same_outputs(scene, monkeypatch) -> None:
    """In evaluation through the composed modules (the kernel call runs agent by agent and
    never chunks) the chunks run one after the other without checkpointing, each through the
    same encoders, and the outputs are those of one pass."""
    monkeypatch.setattr(native, "_enabled", False)
    batch = collate_scenes([scene(a, 20, 30, seed=a) for a in (3, 8, 5)])  # 24 rows
    chunked = _net(chunk_rows=7)
    rows = []
    original = chunked.encode_agents
    monkeypatch.setattr(chunked, "encode_agents",
                        lambda x, v: rows.append(x.shape[0]) or original(x, v))
    with torch.no_grad():
        got = chunked(batch)
    assert rows == [6, 6, 6, 6]  # ceil(24 / 7) = 4 chunks of at most 7 rows
    with torch.no_grad():
        _close(got, _net()(batch))


def test_weight_averaging_of_unchanged_weights_keeps_the_outputs(scene) -> None:
    """EMA / SWA average the buffers too (Lightning's EMAWeightAveraging does): every buffer
    must survive averaging with itself, which an integer one would not (truncation)."""
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    torch.manual_seed(0)
    net = MFPNet(hidden=16, heads=2, gate_hidden=4, ffn_mult=2, num_modes=2).eval()
    averaged = AveragedModel(net, multi_avg_fn=get_ema_multi_avg_fn(0.9), use_buffers=True)
    for _ in range(3):
        averaged.update_parameters(net)
    batch = collate_scenes([scene(4, 20, 30), scene(3, 20, 30, seed=1)])
    with torch.inference_mode():
        want, got = net(batch), averaged.module.eval()(batch)
    for key in want:
        torch.testing.assert_close(got[key], want[key])
