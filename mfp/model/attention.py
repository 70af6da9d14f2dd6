"""Selective attention (paper section III-C, "Temporal Selective Attention", and III-D, the
spatial selective attention of the mode queries), with the paper's Table 5 variants as modes.

With scores `E = Q K^T * scale` (masked entries excluded):

    dense     A = softmax(E)                                 (standard attention)
    sparse    A = ReLU(E)^2                                  (AST's sparse branch, not renormalised)
    weighted  A = w_1 softmax(E) + w_2 ReLU(E)^2,  (w_1, w_2) = softmax(two learnable logits)  (AST)
    selective A = G * softmax(E) + (1 - G) * ReLU(E)^2,
              G[a, b] = sigmoid(MLP([s_a ; s_b]))            (the paper's pair-wise gate)

then `out = W_o (A V)` with heads merged. Shapes: queries `[B, L_q, D]`, keys/values
`[B, L_k, D]`, scores `[B, h, L_q, L_k]`, gate `[B, 1, L_q, L_k]`.

The gate MLP is `Linear(2D, H) -> ReLU -> Linear(H, 1)`. Its first layer is split as
`W [s_a ; s_b] + c = (W_a s_a + c) + W_b s_b`, so the `[B, L_q, L_k, 2D]` concatenation is never
built: two `[B, L, H]` projections are broadcast-added into the `[B, L_q, L_k, H]` hidden tensor
(exactly the same function, tested against the naive concatenation).

Open choices resolved:
- scale `1/sqrt(d_k)` (the paper writes `/d_k`; AST and the standard use the square root).
- The gate is shared across heads (the paper's `R_i` is built from full-width token features and
  gives one scalar per pair); its input is the layer-normalised layer input, the same tensor that
  feeds Q, K, V (`s_a` from the query side, `s_b` from the key side).
- Gate hidden width `H` defaults to 16 (method.md suggests D/2; the `[B, L_q, L_k, H]` hidden
  tensor is the only part of the gate that grows with L^2, so we keep it small for speed).
- The gate's output layer is zero-initialised, so `G = 0.5` everywhere at the start, matching
  AST's initial `w_1 = w_2 = 0.5`; `weighted` starts from logits (1, 1), also 0.5 / 0.5.
- The sparse branch is not renormalised (as in AST).
- Masked entries are exactly 0 in both branches. A query row with no allowed key (for example an
  unobserved leading step under the causal mask) outputs exactly 0: `build_attention_mask`
  opens such rows to every key so no softmax ever sees an empty row (no NaN in the forward or
  backward pass), and the layer zeroes them after the output projection.
- `dense` runs through `F.scaled_dot_product_attention` (fused kernels); the other modes need
  the explicit score matrix.

Speed (each is the same function, pinned by the tests):
- `build_attention_mask` also builds an additive `-inf` bias once per batch; the explicit modes
  add it to the scores once (in place) and derive both branches from the result
  (softmax(-inf) = 0, ReLU(-inf)^2 = 0), instead of masking each branch separately.
- The scale multiplies the queries `[B, h, L_q, d_k]`, not the larger score map.
- The mixes are one `torch.lerp` each: `lerp(SA, DA, G) = G DA + (1 - G) SA`, and for
  `weighted` `lerp(SA, DA, w_1)` (w_1 + w_2 = 1).
- The gate's `[B, L_q, L_k, H]` hidden tensor is allocated once (ReLU and sigmoid in place).
- Projections go through `mfp.model.fused.linear`: one oneDNN call with the bias fused in at
  large eager inference batches, `F.linear` everywhere else.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mfp.model.fused import linear

ATTENTION_MODES: tuple[str, ...] = ("selective", "dense", "sparse", "weighted")


class AttentionMask(NamedTuple):
    """Masks for one attention call, built once per forward and shared by every layer.

    allowed: [B, 1, L_q or 1, L_k] bool, True where a query may attend to a key; rows with no
        allowed key are opened to every key (their output is zeroed via `empty`).
    bias: [B, 1, L_q or 1, L_k] float, 0 where allowed and -inf elsewhere: added to the scores
        once, it masks the softmax and (through ReLU) the sparse branch alike, and it is the
        float mask handed to `F.scaled_dot_product_attention` (no bool-to-float conversion per
        layer).
    empty: [B, L_q or 1, 1] bool, True for query rows with no allowed key (the layer output is
        zeroed there); None when every row is known to have one
        (`build_attention_mask(nonempty=True)`), so the layers skip that op.
    rows: `~empty` (None with it), for analysis and tests; no layer reads it.
    """

    allowed: Tensor
    bias: Tensor
    empty: Tensor | None

    @property
    def rows(self) -> Tensor | None:
        return None if self.empty is None else ~self.empty


def build_attention_mask(key_valid: Tensor, causal: bool = False,
                         dtype: torch.dtype = torch.float32, *,
                         nonempty: bool = False) -> AttentionMask:
    """Key padding (and optionally causal) mask.

    Args:
        key_valid: [B, L_k] bool, True for real keys.
        causal: self-attention over a time-ordered sequence (L_q = L_k): query a sees keys b <= a.
        dtype: dtype of the additive `bias`.
        nonempty: the caller guarantees every query row has an allowed key (for example an
            always-valid summary key): the row checks are skipped and `rows` / `empty` are None.
    """
    b, length = key_valid.shape
    allowed = key_valid.view(b, 1, 1, length)
    if causal:
        tril = torch.ones(length, length, dtype=torch.bool, device=key_valid.device).tril()
        allowed = allowed & tril
    empty = None
    if not nonempty:
        no_key = allowed.any(dim=-1, keepdim=True).logical_not()  # [B, 1, L_q or 1, 1]
        allowed = allowed | no_key
        empty = no_key.view(b, -1, 1)
    bias = torch.where(allowed, 0.0, float("-inf"))
    if bias.dtype != dtype:
        bias = bias.to(dtype)
    return AttentionMask(allowed=allowed, bias=bias, empty=empty)


# PyTorch's CPU softmax kernel takes a scalar path when the reduced axis is shorter than one
# vector register (16 fp32 lanes with AVX-512), several times slower than exp / sum / div at
# L_k = 11 (the trend branch); at L_k >= 16 the kernel is the faster one. Same function either
# way (within float rounding, ~2e-7).
_SHORT_SOFTMAX = 16


def softmax_lastdim(x: Tensor) -> Tensor:
    """softmax(x, dim=-1), composed by hand for short CPU rows (see `_SHORT_SOFTMAX`)."""
    length = x.shape[-1]
    # compilers and exporters keep the one softmax op (and no guard on a symbolic length)
    if (not isinstance(length, int) or length >= _SHORT_SOFTMAX or x.device.type != "cpu"
            or torch.compiler.is_compiling() or torch.compiler.is_exporting()):
        return x.softmax(dim=-1)
    e = x - x.amax(dim=-1, keepdim=True)
    if torch.is_grad_enabled() and x.requires_grad:  # exp keeps its output for autograd
        e = e.exp()
        return e / e.sum(dim=-1, keepdim=True)
    e = e.exp_()
    return e.div_(e.sum(dim=-1, keepdim=True))


class SelectiveAttention(nn.Module):
    """Multi-head attention with a dense / sparse / weighted / selective score map.

    forward(query [B, L_q, D], context [B, L_k, D], mask) -> [B, L_q, D]. For self-attention
    pass the same tensor twice. Inputs are expected already layer-normalised (pre-norm block).
    """

    def __init__(
        self,
        dim: int,
        heads: int,
        mode: str = "selective",
        *,
        gate_hidden: int = 16,
        dropout: float = 0.0,
        scale: float | None = None,
    ) -> None:
        super().__init__()
        if mode not in ATTENTION_MODES:
            raise ValueError(f"attention mode {mode!r} is not one of {ATTENTION_MODES}")
        if dim % heads != 0:
            raise ValueError(f"width {dim} is not divisible by {heads} heads")
        self.dim, self.heads, self.mode = dim, heads, mode
        self.head_dim = dim // heads
        self.scale = scale if scale is not None else 1.0 / math.sqrt(self.head_dim)
        self.dropout = dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        self.attn_drop = nn.Dropout(dropout)
        if mode == "selective":
            self.gate_q = nn.Linear(dim, gate_hidden)  # W_a and the first-layer bias c
            self.gate_k = nn.Linear(dim, gate_hidden, bias=False)  # W_b
            self.gate_out = nn.Linear(gate_hidden, 1)
            nn.init.zeros_(self.gate_out.weight)
            nn.init.zeros_(self.gate_out.bias)
        if mode == "weighted":
            self.mix_logits = nn.Parameter(torch.ones(2))

    def gate(self, query: Tensor, context: Tensor) -> Tensor:
        """G = sigmoid(MLP([s_a ; s_b])) without the concatenation: [B, 1, L_q, L_k]."""
        b, l_q, _ = query.shape
        u = linear(query, self.gate_q)  # [B, L_q, H]
        v = linear(context, self.gate_k)  # [B, L_k, H]
        # in place: the [B, L_q, L_k, H] tensor is the gate's only L^2 cost, allocate it once
        hidden = (u.unsqueeze(2) + v.unsqueeze(1)).relu_()
        return self.gate_out(hidden).sigmoid_().view(b, 1, l_q, context.shape[1])

    def forward(self, query: Tensor, context: Tensor, mask: AttentionMask) -> Tensor:
        b, l_q, _ = query.shape
        l_k = context.shape[1]
        dropout = self.dropout if self.training else 0.0
        q = linear(query, self.q).view(b, l_q, self.heads, self.head_dim).transpose(1, 2)
        k, v = linear(context, self.kv).view(b, l_k, 2, self.heads, self.head_dim).permute(
            2, 0, 3, 1, 4).unbind(0)
        if self.mode == "dense":
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask.bias,
                                                 dropout_p=dropout, scale=self.scale)
        else:
            # scale the queries ([B, h, L_q, d_k]), not the larger score map; the -inf bias masks
            # both branches: softmax gives 0 and ReLU(-inf)^2 = 0
            scores = torch.matmul(q * self.scale, k.transpose(-1, -2)).add_(mask.bias)
            attn = torch.relu(scores).square()  # [B, h, L_q, L_k]; ReLU keeps its output
            if self.mode == "weighted":
                # w_1 dense + w_2 sparse with w_1 + w_2 = 1
                attn = attn.lerp_(softmax_lastdim(scores), self.mix_logits.softmax(dim=0)[0])
            elif self.mode == "selective":
                attn = attn.lerp_(softmax_lastdim(scores), self.gate(query, context))
            if dropout > 0.0:
                attn = self.attn_drop(attn)
            out = torch.matmul(attn, v)
        return self._merge(out, mask)

    def _merge(self, heads: Tensor, mask: AttentionMask) -> Tensor:
        """[B, h, L_q, d_k] -> output projection [B, L_q, D], rows without a key zeroed."""
        b, _, l_q, _ = heads.shape
        out = linear(heads.transpose(1, 2).reshape(b, l_q, self.dim), self.out)
        return out if mask.empty is None else out.masked_fill(mask.empty, 0.0)
