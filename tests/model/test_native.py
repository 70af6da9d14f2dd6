"""The fused selective-attention kernel (mfp/model/native.py, selective_kernel.c): the same
function as the composed tensor operators, wherever a layer can call it, and only where it
may run."""

from __future__ import annotations

import threading

import pytest
import torch

from mfp.model import native
from mfp.model.attention import SelectiveAttention, build_attention_mask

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


def test_it_runs_only_in_eager_inference(monkeypatch) -> None:
    calls = []
    real = native.score_map
    monkeypatch.setattr(native, "score_map", lambda *a, **k: calls.append(1) or real(*a, **k))
    attn = layer("selective", 64, 4, 16)
    x = torch.randn(2, 9, 64, requires_grad=True)
    mask = build_attention_mask(torch.ones(2, 9, dtype=torch.bool), causal=True, heads=4)
    attn(x, x, mask).sum().backward()  # autograd records: composed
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
    assert calls == [1]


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
        assert not native.active(x)
        out = attn(x, x, build_attention_mask(torch.ones(2, 9, dtype=torch.bool), heads=4))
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

    assert hasattr(ctypes.CDLL(str(target)), "mfp_selective_attention")
