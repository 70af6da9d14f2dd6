import pytest
import torch

from mfp.model.attention import ATTENTION_MODES, SelectiveAttention, build_attention_mask

D, H = 16, 4


def _pair(mode_a: str, mode_b: str) -> tuple[SelectiveAttention, SelectiveAttention]:
    a = SelectiveAttention(D, H, mode_a, gate_hidden=8).eval()
    b = SelectiveAttention(D, H, mode_b, gate_hidden=8).eval()
    b.load_state_dict(a.state_dict(), strict=False)  # share q/kv/out weights
    return a, b


def _inputs(n: int = 3, length: int = 7) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.randn(n, length, D)
    valid = torch.ones(n, length, dtype=torch.bool)
    valid[0, :3] = False  # leading unobserved steps
    valid[1, 4] = False  # an inner gap
    return x, valid


@pytest.mark.parametrize("mode", ATTENTION_MODES)
def test_shapes_self_and_cross(mode: str) -> None:
    attn = SelectiveAttention(D, H, mode, gate_hidden=8)
    x, valid = _inputs()
    assert attn(x, x, build_attention_mask(valid, causal=True)).shape == x.shape
    queries = torch.randn(3, 5, D)
    assert attn(queries, x, build_attention_mask(valid)).shape == (3, 5, D)


def test_gate_is_one_half_at_initialisation() -> None:
    attn = SelectiveAttention(D, H, "selective", gate_hidden=8)
    x = torch.randn(2, 6, D)
    g = attn.gate(x, torch.randn(2, 9, D))
    assert g.shape == (2, 1, 6, 9)
    assert torch.equal(g, torch.full_like(g, 0.5))


def test_decomposed_gate_equals_concatenation_mlp() -> None:
    attn = SelectiveAttention(D, H, "selective", gate_hidden=8)
    torch.nn.init.normal_(attn.gate_out.weight)
    torch.nn.init.normal_(attn.gate_out.bias)
    sq, sk = torch.randn(2, 6, D), torch.randn(2, 9, D)
    pairs = torch.cat([sq[:, :, None].expand(-1, -1, 9, -1), sk[:, None].expand(-1, 6, -1, -1)], -1)
    first = torch.nn.Linear(2 * D, 8)
    with torch.no_grad():
        first.weight.copy_(torch.cat([attn.gate_q.weight, attn.gate_k.weight], 1))
        first.bias.copy_(attn.gate_q.bias)
    naive = torch.sigmoid(attn.gate_out(torch.relu(first(pairs)))).squeeze(-1)
    torch.testing.assert_close(attn.gate(sq, sk)[:, 0], naive, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize(("bias", "reference"), [(1e4, "dense"), (-1e4, "sparse")])
@pytest.mark.parametrize("causal", [True, False])
def test_saturated_gate_recovers_dense_or_sparse(bias: float, reference: str, causal: bool) -> None:
    selective, ref = _pair("selective", reference)
    torch.nn.init.normal_(selective.gate_q.weight)
    with torch.no_grad():
        selective.gate_out.bias.fill_(bias)
    x, valid = _inputs()
    mask = build_attention_mask(valid, causal=causal)
    assert torch.all(selective.gate(x, x) == (1.0 if bias > 0 else 0.0))
    torch.testing.assert_close(selective(x, x, mask), ref(x, x, mask), atol=1e-6, rtol=1e-5)


def test_weighted_starts_as_even_mix_of_dense_and_sparse() -> None:
    weighted, dense = _pair("weighted", "dense")
    sparse = SelectiveAttention(D, H, "sparse").eval()
    sparse.load_state_dict(dense.state_dict())
    x, valid = _inputs()
    mask = build_attention_mask(valid, causal=True)
    # the output projection is affine: subtract its bias before averaging
    bias = dense.out.bias
    expected = 0.5 * (dense(x, x, mask) - bias) + 0.5 * (sparse(x, x, mask) - bias) + bias
    expected = expected.masked_fill(~mask.rows, 0.0)
    torch.testing.assert_close(weighted(x, x, mask), expected, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("mode", ATTENTION_MODES)
def test_modes_differ(mode: str) -> None:
    other = "dense" if mode != "dense" else "sparse"
    a, b = _pair(mode, other)
    x, valid = _inputs()
    mask = build_attention_mask(valid, causal=True)
    assert not torch.allclose(a(x, x, mask), b(x, x, mask), atol=1e-4)


@pytest.mark.parametrize("mode", ATTENTION_MODES)
def test_causal_mask_hides_later_tokens(mode: str) -> None:
    attn = SelectiveAttention(D, H, mode, gate_hidden=8).eval()
    x = torch.randn(2, 8, D)
    mask = build_attention_mask(torch.ones(2, 8, dtype=torch.bool), causal=True)
    t = 5
    changed = x.clone()
    changed[:, t] += torch.randn(2, D)
    before, after = attn(x, x, mask), attn(changed, changed, mask)
    torch.testing.assert_close(before[:, :t], after[:, :t], atol=1e-6, rtol=0)
    assert (before[:, t:] - after[:, t:]).abs().amax() > 1e-3


@pytest.mark.parametrize("mode", ATTENTION_MODES)
def test_padded_keys_are_ignored(mode: str) -> None:
    attn = SelectiveAttention(D, H, mode, gate_hidden=8).eval()
    x, valid = _inputs()
    queries = torch.randn(3, 4, D)
    noisy = torch.where(valid[..., None], x, torch.randn_like(x) * 50)
    mask = build_attention_mask(valid)
    torch.testing.assert_close(attn(queries, x, mask), attn(queries, noisy, mask))


@pytest.mark.parametrize("mode", ATTENTION_MODES)
def test_fully_masked_rows_give_zeros_not_nan(mode: str) -> None:
    attn = SelectiveAttention(D, H, mode, gate_hidden=8)
    x = torch.randn(3, 6, D, requires_grad=True)
    valid = torch.ones(3, 6, dtype=torch.bool)
    valid[0, :2] = False  # under the causal mask, rows 0 and 1 of sequence 0 see no key
    valid[2] = False  # a sequence with no valid key at all
    out = attn(x, x, build_attention_mask(valid, causal=True))
    assert torch.isfinite(out).all()
    assert torch.equal(out[0, :2], torch.zeros(2, D))
    assert torch.equal(out[2], torch.zeros(6, D))
    assert out[0, 2:].abs().amax() > 0
    out.square().sum().backward()
    assert torch.isfinite(x.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in attn.parameters() if p.grad is not None)


def test_bad_mode_is_rejected() -> None:
    with pytest.raises(ValueError, match="attention mode"):
        SelectiveAttention(D, H, "softmax")


def _plain_attention(attn: SelectiveAttention, query: torch.Tensor, context: torch.Tensor,
                     key_valid: torch.Tensor, causal: bool) -> torch.Tensor:
    """The layer's maths written out: separate q / kv / gate Linears, the gate MLP on the
    concatenated pairs, explicit masks, rows without a key zeroed."""
    b, l_q, dim = query.shape
    l_k = context.shape[1]
    h = attn.heads
    q = attn.q(query).view(b, l_q, h, -1).transpose(1, 2)
    k, v = attn.kv(context).view(b, l_k, 2, h, -1).permute(2, 0, 3, 1, 4)
    scores = q @ k.transpose(-1, -2) * attn.scale  # [B, h, L_q, L_k]
    allowed = key_valid[:, None, None, :].expand(b, 1, l_q, l_k)
    if causal:
        allowed = allowed & torch.ones(l_q, l_k, dtype=torch.bool).tril()
    rows = allowed.any(-1, keepdim=True)  # [B, 1, L_q, 1]
    allowed = allowed | ~rows  # rows without a key see every key, then output 0
    dense = scores.masked_fill(~allowed, torch.finfo(scores.dtype).min).softmax(-1)
    dense = dense.masked_fill(~allowed, 0.0)
    sparse = torch.relu(scores).square().masked_fill(~allowed, 0.0)
    if attn.mode == "dense":
        mix = dense
    elif attn.mode == "sparse":
        mix = sparse
    elif attn.mode == "weighted":
        w = attn.mix_logits.softmax(0)
        mix = w[0] * dense + w[1] * sparse
    else:
        pairs = torch.cat([query[:, :, None].expand(-1, -1, l_k, -1),
                           context[:, None].expand(-1, l_q, -1, -1)], dim=-1)
        first = torch.cat([attn.gate_q.weight, attn.gate_k.weight], dim=1)
        hidden = torch.relu(pairs @ first.T + attn.gate_q.bias)
        gate = torch.sigmoid(attn.gate_out(hidden)).squeeze(-1)[:, None]  # [B, 1, L_q, L_k]
        mix = gate * dense + (1 - gate) * sparse
    out = attn.out((mix @ v).transpose(1, 2).reshape(b, l_q, dim))
    return out * rows[:, 0]


@pytest.mark.parametrize("mode", ATTENTION_MODES)
@pytest.mark.parametrize("kind", ["self-causal", "self", "cross"])
@pytest.mark.parametrize("batch", [1, 3])
def test_fused_paths_equal_the_plain_maths(mode: str, kind: str, batch: int) -> None:
    """Packed projections, per-head bias, baddbmm scores, SDPA and the in-place mixes against
    the formulas, with padded keys, a leading gap, and (batch > 1) a sequence with no key, in
    inference and in training (input and parameter gradients)."""
    attn = SelectiveAttention(D, H, mode, gate_hidden=8)
    with torch.no_grad():  # every branch away from its symmetric start
        for name, p in attn.named_parameters():
            if "gate_out" in name or "mix_logits" in name:
                p.normal_(0.0, 1.0)
    x, valid = _inputs(n=3)
    x, valid = x[:batch], valid[:batch].clone()
    if batch > 1:
        valid[2] = False
    causal = kind == "self-causal"
    query = x if kind != "cross" else torch.randn(batch, 5, D)
    mask = build_attention_mask(valid, causal=causal, heads=H)
    attn.eval()
    with torch.inference_mode():
        got = attn(query, x, mask)
    with torch.no_grad():
        want = _plain_attention(attn, query, x, valid, causal)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)

    attn.train()  # dropout 0: the training graph, same function
    grads = []
    for fn in (lambda q, c: attn(q, c, mask), lambda q, c: _plain_attention(attn, q, c, valid,
                                                                            causal)):
        attn.zero_grad()
        c = x.clone().requires_grad_()
        q = c if kind != "cross" else query.clone().requires_grad_()
        fn(q, c).square().sum().backward()
        grads.append([c.grad, q.grad] + [p.grad for p in attn.parameters()])
    for got_grad, want_grad in zip(*grads, strict=True):
        torch.testing.assert_close(got_grad, want_grad, atol=1e-5, rtol=1e-4)


def test_shared_mask_rows_and_last_query_are_views_of_one_build() -> None:
    _, valid = _inputs()
    causal = build_attention_mask(valid, causal=True, heads=H)
    last = causal.last_query()
    plain = build_attention_mask(valid, nonempty=False, heads=H)  # the last causal row: all keys
    assert torch.equal(last.allowed, plain.allowed)
    assert torch.equal(last.bias, plain.bias)
    assert torch.equal(last.head_bias, plain.head_bias)
    assert causal.head_bias.shape == (3 * H, 7, 7)
    assert torch.equal(causal.head_bias.view(3, H, 7, 7), causal.bias.expand(3, H, 7, 7))


def test_unzeroed_rows_stay_finite_and_change_nothing_else() -> None:
    """`zero_empty=False`: rows without a key keep finite values; the other rows are those of
    the zeroing mask."""
    attn = SelectiveAttention(D, H, "selective", gate_hidden=8).eval()
    x, valid = _inputs()
    zeroed = attn(x, x, build_attention_mask(valid, causal=True))
    kept = attn(x, x, build_attention_mask(valid, causal=True, zero_empty=False))
    assert torch.isfinite(kept).all()
    assert torch.equal(zeroed[0, :3], torch.zeros(3, D)) and kept[0, :3].abs().amax() > 0
    torch.testing.assert_close(kept[0, 3:], zeroed[0, 3:])
    torch.testing.assert_close(kept[1:], zeroed[1:])
