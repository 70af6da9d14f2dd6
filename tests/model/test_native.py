"""The fused selective-attention kernel (mfp/model/native.py, selective_kernel.c): the same
function as the composed tensor operators, wherever a layer can call it, and only where it
may run."""

from __future__ import annotations

import threading

import pytest
import torch
import torch.nn.functional as F

from mfp.model import native
from mfp.model.attention import SelectiveAttention, build_attention_mask
from mfp.model.dropout import add_dropout, dropout, gelu_dropout

pytestmark = pytest.mark.skipif(native.unavailable() is not None,
                                reason=f"the kernel cannot be built here: {native.unavailable()}")


def layer(mode: str, dim: int, heads: int, gate_hidden: int) -> SelectiveAttention:
    """A layer with its gate and mix moved off their symmetric initialisation."""
    attn = SelectiveAttention(dim, heads, mode, gate_hidden=gate_hidden).eval()
    if mode == "selective":
        torch.nn.init.normal_(attn.gate_out.weight, std=0.7)
        torch.nn.init.normal_(attn.gate_out.bias, std=0.5)
    if mode == "weighted":
        attn.mix_logits.data = torch.tensor([0.4, -0.3])
    return attn


def both_paths(fn):
    """fn() in inference mode with the kernel and with the composed operators."""
    with torch.inference_mode():
        previous = native.set_native(False)
        try:
            composed = fn()
            native.set_native(True)
            fused = fn()
        finally:
            native.set_native(previous)
    return fused, composed


def valid_keys(n: int, length: int) -> torch.Tensor:
    valid = torch.ones(n, length, dtype=torch.bool)
    valid[0, : min(3, length - 1)] = False  # leading unobserved steps: empty causal rows
    if n > 1 and length > 4:
        valid[1, 2:4] = False  # an inner gap
    return valid


@pytest.mark.parametrize("mode", ["selective", "weighted", "sparse"])
@pytest.mark.parametrize(("dim", "heads", "gate_hidden"), [(64, 4, 16), (24, 2, 5), (64, 2, 20)])
@pytest.mark.parametrize("length", [1, 5, 16, 22, 37])
def test_self_attention_equals_the_composed_operators(mode, dim, heads, gate_hidden,
                                                      length) -> None:
    """Causal self-attention (the temporal branches) with empty, gapped and full rows, key
    counts below, at and across whole vectors, head widths other than 16."""
    torch.manual_seed(length)
    attn = layer(mode, dim, heads, gate_hidden)
    x = torch.randn(3, length, dim)
    mask = build_attention_mask(valid_keys(3, length), causal=True, heads=heads)
    fused, composed = both_paths(lambda: attn(x, x, mask))
    torch.testing.assert_close(fused, composed, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("mode", ["selective", "weighted", "sparse"])
@pytest.mark.parametrize(("queries", "keys"), [(6, 17), (1, 22), (6, 300)])
def test_cross_attention_and_broadcast_masks(mode, queries, keys) -> None:
    """Mode queries against agents (one key-padding row for every query) and the last-query
    block's strided views of a causal mask."""
    torch.manual_seed(keys)
    attn = layer(mode, 64, 4, 16)
    q, ctx = torch.randn(4, queries, 64), torch.randn(4, keys, 64)
    padding = build_attention_mask(valid_keys(4, keys), heads=4)
    fused, composed = both_paths(lambda: attn(q, ctx, padding))
    torch.testing.assert_close(fused, composed, atol=1e-5, rtol=1e-5)
    causal = build_attention_mask(valid_keys(4, keys), causal=True, heads=4).last_query()
    x = torch.randn(4, keys, 64)
    fused, composed = both_paths(lambda: attn(x[:, -1:], x, causal))
    torch.testing.assert_close(fused, composed, atol=1e-5, rtol=1e-5)


def test_the_thread_count_does_not_change_the_result() -> None:
    attn = layer("selective", 64, 4, 16)
    x = torch.randn(40, 22, 64)
    mask = build_attention_mask(valid_keys(40, 22), causal=True, heads=4)
    previous = torch.get_num_threads()
    try:
        outs = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            with torch.inference_mode():
                outs.append(attn(x, x, mask))
    finally:
        torch.set_num_threads(previous)
    assert torch.equal(outs[0], outs[1])


def test_it_runs_only_in_eager_mode(monkeypatch) -> None:
    calls = []
    real = native.score_map
    monkeypatch.setattr(native, "score_map", lambda *a, **k: calls.append(1) or real(*a, **k))
    attn = layer("selective", 64, 4, 16)
    x = torch.randn(2, 9, 64, requires_grad=True)
    mask = build_attention_mask(torch.ones(2, 9, dtype=torch.bool), causal=True, heads=4)
    with torch.no_grad():
        attn.train()
        attn.dropout = 0.1
        attn(x, x, mask)  # dropout active: composed
        attn.eval()
    with torch.autocast("cpu", dtype=torch.bfloat16), torch.no_grad():
        attn(x, x, mask)  # autocast: composed
    with torch.no_grad(), pytest.MonkeyPatch.context() as exporting:
        # an exporter's graph (torch.export, AOTInductor) keeps the composed operators; the
        # traced formats are checked against eager in tests/test_export.py
        exporting.setattr(torch.compiler, "is_exporting", lambda: True)
        attn(x, x, mask)
    assert calls == []
    with torch.inference_mode():
        attn(x, x, mask)
    attn(x, x, mask).sum().backward()  # autograd records: the kernel's node
    assert calls == [1, 1]


def test_without_a_compiler_the_composed_path_runs(monkeypatch, tmp_path, caplog) -> None:
    monkeypatch.setattr(native, "_library", None)
    monkeypatch.setattr(native, "_failure", None)
    monkeypatch.setenv("MFP_KERNEL_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "_compiler", lambda: None)
    with caplog.at_level("WARNING", logger="mfp.model.native"):
        reason = native.unavailable()
    assert "no C compiler" in reason and "CC" in reason
    assert "composed tensor operators run instead" in caplog.text
    attn = layer("selective", 64, 4, 16)
    x = torch.randn(2, 9, 64)
    with torch.inference_mode():
        assert not native.eligible(x)
        out = attn(x, x, build_attention_mask(torch.ones(2, 9, dtype=torch.bool), heads=4))
    # training's dropouts take their composed path too
    y = torch.randn(5, 7, requires_grad=True)
    torch.manual_seed(0)
    dropped = add_dropout(y, gelu_dropout(y, 0.5), 0.5)
    dropped.sum().backward()
    torch.manual_seed(0)
    torch.testing.assert_close(dropped, y + dropout(dropout(F.gelu(y), 0.5), 0.5))
    assert torch.isfinite(out).all() and not list(tmp_path.iterdir())


def test_concurrent_builds_leave_one_whole_library(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("MFP_KERNEL_CACHE", str(tmp_path))
    compiler = native._compiler()
    target = native.library_path(compiler)
    assert target.parent == tmp_path
    errors = []

    def build() -> None:
        try:
            native._build(compiler, target)
        except Exception as err:  # noqa: BLE001 - collected for the assertion
            errors.append(err)

    threads = [threading.Thread(target=build) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert [p.name for p in tmp_path.iterdir()] == [target.name]  # no temporary left behind
    import ctypes

    library = ctypes.CDLL(str(target))
    for symbol in ("mfp_selective_attention_forward", "mfp_selective_attention_backward",
                   "mfp_dropout", "mfp_gelu_dropout", "mfp_gelu_dropout_backward"):
        assert hasattr(library, symbol), symbol


def gradients(attn: SelectiveAttention, q: torch.Tensor | None, x: torch.Tensor, mask,
              weights: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The layer's output and the gradients of <output, weights> for its parameters and
    input leaves (q None: self-attention)."""
    attn.zero_grad()
    inputs = [t for t in ([x] if q is None else [q, x]) if t.is_leaf]
    for t in inputs:
        t.grad = None
    out = attn(x if q is None else q, x, mask)
    (out * weights).sum().backward()
    grads = {n: p.grad.clone() for n, p in attn.named_parameters() if p.grad is not None}
    grads.update({f"input{i}": t.grad.clone() for i, t in enumerate(inputs)})
    return out.detach(), grads


@pytest.mark.parametrize("mode", ["selective", "weighted", "sparse"])
@pytest.mark.parametrize("case", ["self", "cross", "last query"])
@pytest.mark.parametrize(("dim", "heads", "gate_hidden"), [(64, 4, 16), (24, 2, 5), (64, 2, 20)])
def test_training_gradients_equal_the_composed_operators(mode, case, dim, heads,
                                                         gate_hidden) -> None:
    """Without dropout the kernel's autograd node has the composed path's output and
    gradients: every parameter (the gate's and the mix logits' included) and both inputs,
    also for head and gate widths that are not whole vectors."""
    torch.manual_seed(3)
    attn = layer(mode, dim, heads, gate_hidden)
    length = 6 if case == "cross" else 22
    x = torch.randn(5, 17 if case == "cross" else 22, dim, requires_grad=True)
    valid = valid_keys(5, x.shape[1])
    q = torch.randn(5, length, dim, requires_grad=True) if case == "cross" else None
    if case == "cross":
        mask = build_attention_mask(valid, heads=heads)
    else:
        mask = build_attention_mask(valid, causal=True, heads=heads)
    if case == "last query":
        q, mask = x[:, -1:], mask.last_query()
    weights = torch.randn(5, 1 if case == "last query" else length, dim)
    previous = native.set_native(False)
    try:
        want, want_grads = gradients(attn, q, x, mask, weights)
        native.set_native(True)
        got, got_grads = gradients(attn, q, x, mask, weights)
    finally:
        native.set_native(previous)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    assert set(got_grads) == set(want_grads)
    for name, grad in want_grads.items():
        torch.testing.assert_close(got_grads[name], grad, atol=1e-5, rtol=1e-4, msg=name)


D, GATE = 16, 8  # one head of 16 channels, a gate of 8 (the direct kernel tests below)


def packed_inputs(seed: int, keys: int = 12, one_hot_values: bool = False):
    """Packed projections for one head: query side [u | q] [3, 9, GATE + D], context side
    [k | v | g] [3, keys, 2 D + GATE]; with `one_hot_values` v_k = e_k, so that output channel
    k of a query row is that row's attention weight on key k."""
    g = torch.Generator().manual_seed(seed)
    q_src = torch.randn(3, 9, GATE + D, generator=g)
    c_src = torch.randn(3, keys, 2 * D + GATE, generator=g)
    if one_hot_values:
        c_src[..., D:2 * D] = 0.0
        c_src[:, torch.arange(keys), D + torch.arange(keys)] = 1.0
    params = torch.randn(1, GATE, generator=g), torch.randn(1, generator=g)
    if not one_hot_values:  # the gate's hidden units well inside ReLU's linear part: the
        q_src[..., :GATE] += 4.0  # central differences below then never straddle a kink
    return q_src, c_src, params


def kernel(mode: str, q_src, c_src, params, dropout: float, mask_seed: int):
    """The kernel's (autograd) forward; the dropout mask's seed is drawn from torch's
    generator, seeded here, so equal `mask_seed`s give equal masks."""
    torch.manual_seed(mask_seed)
    return native.score_map(
        q_src, GATE, 0, c_src, 0, D, 2 * D, torch.zeros(3, 1, 9, c_src.shape[1]), heads=1,
        head_dim=D, gate_hidden=GATE if mode == "selective" else 0, mode=mode, scale=0.25,
        gate_weight=params[0], gate_bias=params[1], mix=torch.tensor([0.3, 0.7]),
        dropout=dropout)


@pytest.mark.parametrize("mode", ["selective", "weighted", "sparse"])
def test_dropout_drops_weights_at_its_rate_and_scales_the_rest(mode) -> None:
    q_src, c_src, params = packed_inputs(0, one_hot_values=True)
    with torch.enable_grad():  # the training forward
        full = kernel(mode, q_src, c_src, params, 0.0, 0)[..., :12].detach()
        dropped = kernel(mode, q_src, c_src, params, 0.3, 0)[..., :12].detach()
        again = kernel(mode, q_src, c_src, params, 0.3, 0)[..., :12].detach()
        other = kernel(mode, q_src, c_src, params, 0.3, 1)[..., :12].detach()
    kept = dropped != 0
    torch.testing.assert_close(dropped[kept], full[kept] / 0.7, atol=1e-5, rtol=1e-5)
    rate = 1.0 - kept[full != 0].float().mean().item()
    assert 0.2 < rate < 0.4  # ~320 nonzero weights: about 4 standard deviations of 0.3
    assert torch.equal(again, dropped)  # the mask replays from torch's generator
    assert not torch.equal(other != 0, kept)


@pytest.mark.parametrize("mode", ["selective", "weighted", "sparse"])
def test_dropout_gradients_agree_with_finite_differences(mode) -> None:
    """With the mask fixed (the same seed for every call) the backward is the forward's
    derivative: central differences along random directions of both inputs."""
    q_src, c_src, params = packed_inputs(5)
    q_src.requires_grad_(True)
    c_src.requires_grad_(True)
    cotangent = torch.randn(3, 9, D)
    (kernel(mode, q_src, c_src, params, 0.3, 7) * cotangent).sum().backward()
    g = torch.Generator().manual_seed(6)
    dq, dc = torch.randn(q_src.shape, generator=g), torch.randn(c_src.shape, generator=g)
    analytic = float((q_src.grad * dq).sum() + (c_src.grad * dc).sum())
    eps = 1e-2

    def loss(sign: float) -> float:
        with torch.enable_grad():
            out = kernel(mode, (q_src + sign * eps * dq).detach(),
                         (c_src + sign * eps * dc).detach(), params, 0.3, 7)
        return float((out * cotangent).sum().double())

    numeric = (loss(1.0) - loss(-1.0)) / (2 * eps)
    assert numeric == pytest.approx(analytic, rel=2e-2, abs=1e-2)


def test_training_through_the_network_uses_the_kernel(monkeypatch) -> None:
    """A training step of MFPNet runs its selective layers through the kernel's node."""
    from mfp.model import MFPNet

    calls = []
    real = native._ScoreMap.apply
    monkeypatch.setattr(native._ScoreMap, "apply",
                        lambda *a: calls.append(1) or real(*a))
    torch.manual_seed(0)
    net = MFPNet(t_h=8, t_f=6, hidden=32, heads=2).train()
    from tests.model.test_peers import scenes

    batch = scenes([4, 3], t_h=8)
    out = net(batch)
    (out["traj"].square().mean() + out["vel"].square().mean()
     + out["logits"].logsumexp(-1).mean()).backward()
    assert calls and all(p.grad is not None for p in net.parameters() if p.requires_grad)
