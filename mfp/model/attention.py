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

Speed (each is the same function, pinned by the tests and the frozen reference outputs):
- Masks are built once per batch and shared by every layer of a stack (`build_attention_mask`):
  the additive `-inf` bias, its per-head copy for the explicit modes and the rows to zero. The
  explicit modes get the masked, scaled scores from one `torch.baddbmm` (bias + scale * Q K^T)
  and derive both branches from them (softmax(-inf) = 0, ReLU(-inf)^2 = 0).
- Projections that read the same tensor are one GEMM (`mfp.model.packed.PackedLinear`):
  self-attention computes Q, K, V and both halves of the gate's first layer at once;
  cross-attention (and the last-query-only block) one GEMM per side. The parameters stay the
  separate `q`, `kv`, `gate_q`, `gate_k` Linears, so checkpoints and gradients are unchanged;
  they are views of one stacked weight and bias in the order gate_q | q | kv | gate_k, so at
  inference self-attention's GEMM reads that whole tensor and cross-attention its query and
  context halves, in place (no stacking copy per call).
- Heads are split with one copy per side (`[B, L, parts, h, d_k] -> [parts, B h, L, d_k]`) and
  merged with one; `dense` hands strided views straight to `F.scaled_dot_product_attention`.
- The mixes are one `torch.lerp` each: `lerp(SA, DA, G) = G DA + (1 - G) SA`, and for
  `weighted` `lerp(SA, DA, w_1)` (w_1 + w_2 = 1).
- The gate's `[B, L_q, L_k, H]` hidden tensor is allocated once (ReLU and sigmoid in place).
  On the composed path in training, the mix and the gate are autograd Functions that save
  their inputs and recompute the score-sized intermediates (and the hidden tensor) in backward
  (`mfp.model.scores`): about 30 % less saved for backward, the same gradients.
- In eager CPU inference and training the explicit modes (selective, weighted, sparse) hand
  the packed projections and the mask to one call of a fused C kernel (`mfp.model.native`):
  scores, softmax, ReLU^2, the pair gate, the mix (and in training the attention dropout) and
  the value product per scene in cache, heads merged on output, instead of ~15 operators over
  score-sized tensors; in training its backward recomputes those from the inputs instead of
  saving them. Without a C compiler, under autocast, and wherever a graph is traced, compiled
  or exported, the composed operators below run (the same function; tests compare the two,
  values and gradients).
- Linear calls go through `mfp.model.fused`: one oneDNN call with the bias (and the FFN's GELU)
  fused in for GEMMs from ~2.5 M multiply-adds in eager inference (at batch 1 the token-wide
  projections of the temporal encoder), `F.linear` everywhere else.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mfp.model import native
from mfp.model.dropout import Dropout
from mfp.model.fused import linear, weight_and_bias
from mfp.model.packed import PackedLinear
from mfp.model.scores import mix_scores, pair_gate, softmax_lastdim

__all__ = ["ATTENTION_MODES", "AttentionMask", "SelectiveAttention", "build_attention_mask",
           "cached_constant", "lower_triangle", "softmax_lastdim"]

ATTENTION_MODES: tuple[str, ...] = ("selective", "dense", "sparse", "weighted")


class AttentionMask(NamedTuple):
    """Masks for one attention stack, built once per forward and shared by every layer.

    allowed: [B, 1, L_q or 1, L_k] bool, True where a query may attend to a key; rows with no
        allowed key are opened to every key (their output is zeroed via `empty`).
    bias: [B, 1, L_q or 1, L_k] float, 0 where allowed and -inf elsewhere: added to the scores,
        it masks the softmax and (through ReLU) the sparse branch alike, and it is the float
        mask handed to `F.scaled_dot_product_attention`.
    empty: [B, L_q or 1, 1] bool, True for query rows with no allowed key (the layer output is
        zeroed there); None when no row needs zeroing (`build_attention_mask(nonempty=True)`
        or `zero_empty=False`), so the layers skip that op.
    head_bias: [B * h, L_q or 1, L_k], `bias` repeated per head in the layout of the explicit
        modes' batched matmul; None when built without `heads` (the layer then expands
        `bias` itself).
    rows: `~empty` (None with it), for analysis and tests; no layer reads it.
    """

    allowed: Tensor
    bias: Tensor
    empty: Tensor | None
    head_bias: Tensor | None = None

    @property
    def rows(self) -> Tensor | None:
        return None if self.empty is None else ~self.empty

    def last_query(self) -> AttentionMask:
        """The mask of the last query row alone (`L_q = 1`), as views."""
        return AttentionMask(
            allowed=self.allowed[:, :, -1:], bias=self.bias[:, :, -1:],
            empty=None if self.empty is None else self.empty[:, -1:],
            head_bias=None if self.head_bias is None else self.head_bias[:, -1:])


_CONSTANTS: dict[tuple, Tensor] = {}


def cached_constant(key: tuple, build: Callable[[], Tensor]) -> Tensor:
    """`build()`, kept per `key` (include the device) and reused: masks and index tensors that
    depend only on shapes. Built outside inference mode, so usable in and outside it. A
    compiler, exporter or tracer gets a fresh build, so its graph holds the ops, not a guard
    on a Python dict. Kept here rather than as buffers: weight averaging (EMA, SWA) averages
    buffers too, and would truncate an averaged integer index (19 * 0.9 + 19 * 0.1 -> 18)."""
    if torch.compiler.is_compiling() or torch.compiler.is_exporting() or torch.jit.is_tracing():
        return build()
    tensor = _CONSTANTS.get(key)
    if tensor is None:
        with torch.inference_mode(False):
            tensor = build()
        _CONSTANTS[key] = tensor
    return tensor


def lower_triangle(length: int, device: torch.device) -> Tensor:
    """[length, length] bool, True at [a, b] for b <= a; one tensor per length and device."""
    def build() -> Tensor:
        return torch.ones(length, length, dtype=torch.bool, device=device).tril()

    if not isinstance(length, int):  # a symbolic length (torch.export): no cache key
        return build()
    return cached_constant(("tril", length, device), build)


def build_attention_mask(key_valid: Tensor, causal: bool = False,
                         dtype: torch.dtype = torch.float32, *,
                         nonempty: bool = False, zero_empty: bool = True,
                         heads: int | None = None) -> AttentionMask:
    """Key padding (and optionally causal) mask.

    Args:
        key_valid: [B, L_k] bool, True for real keys.
        causal: self-attention over a time-ordered sequence (L_q = L_k): query a sees keys b <= a.
        dtype: dtype of the additive `bias`.
        nonempty: the caller guarantees every query row has an allowed key (for example an
            always-valid summary key): the row checks are skipped and `rows` / `empty` are None.
        zero_empty: zero the output of rows with no allowed key. False where nothing reads those
            outputs: under a causal mask a row without a key sits at a masked key position, so
            in a stack whose every layer masks the same keys its state never reaches a valid
            one. The rows are still opened to every key (finite values, no NaN).
        heads: also build `head_bias` for attention layers with this many heads.
    """
    b, length = key_valid.shape
    allowed = key_valid.view(b, 1, 1, length)
    if causal:
        allowed = allowed & lower_triangle(length, key_valid.device)
    empty = None
    if not nonempty:
        no_key = allowed.any(dim=-1, keepdim=True).logical_not()  # [B, 1, L_q or 1, 1]
        allowed = allowed | no_key
        if zero_empty:
            empty = no_key.view(b, -1, 1)
    bias = torch.where(allowed, 0.0, float("-inf"))
    if bias.dtype != dtype:
        bias = bias.to(dtype)
    head_bias = None if heads is None else _per_head(bias, heads)
    return AttentionMask(allowed=allowed, bias=bias, empty=empty, head_bias=head_bias)


def _per_head(bias: Tensor, heads: int) -> Tensor:
    """[B, 1, L_q, L_k] -> [B * h, L_q, L_k]."""
    b, _, l_q, l_k = bias.shape
    return bias.expand(b, heads, l_q, l_k).reshape(b * heads, l_q, l_k)


class SelectiveAttention(nn.Module):
    """Multi-head attention with a dense / sparse / weighted / selective score map.

    forward(query [B, L_q, D], context [B, L_k, D], mask) -> [B, L_q, D]. For self-attention
    pass the same tensor twice (its projections are then one GEMM). Inputs are expected already
    layer-normalised (pre-norm block).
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
        self.gate_hidden = gate_hidden
        self.head_dim = dim // heads
        self.scale = scale if scale is not None else 1.0 / math.sqrt(self.head_dim)
        self.dropout = dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)
        self.attn_drop = Dropout(dropout)
        if mode == "selective":
            self.gate_q = nn.Linear(dim, gate_hidden)  # W_a and the first-layer bias c
            self.gate_k = nn.Linear(dim, gate_hidden, bias=False)  # W_b
            self.gate_out = nn.Linear(gate_hidden, 1)
            nn.init.zeros_(self.gate_out.weight)
            nn.init.zeros_(self.gate_out.bias)
        if mode == "weighted":
            self.mix_logits = nn.Parameter(torch.ones(2))
        self._pack_projections()

    def projection_layers(self) -> tuple[list[nn.Linear], list[nn.Linear]]:
        """The query side [gate_q, q] and the context side [kv, gate_k] of the projection
        (without the gate's layers outside the selective mode), as the module holds them now."""
        if self.mode == "selective":
            return [self.gate_q, self.q], [self.kv, self.gate_k]
        return [self.q], [self.kv]

    def _pack_projections(self) -> None:
        # one GEMM per input tensor: [gate_q | q] from the queries, [k v | gate_k] from the
        # context, all of [gate_q | q | k v | gate_k] when both are the same tensor (this order
        # keeps each side, and q k v, contiguous in the packed output)
        query_side, context_side = self.projection_layers()
        sides = len(query_side)
        self.self_proj = PackedLinear(*query_side, *context_side)
        self.query_proj = self.self_proj.part(0, sides)
        self.context_proj = self.self_proj.part(sides, sides + len(context_side))

    def _follow_projection_layers(self) -> None:
        """Pack again where a projection layer was replaced (`attn.q = nn.Linear(...)`): a
        `PackedLinear` computes with the layers it was built from."""
        query_side, context_side = self.projection_layers()
        if not self.self_proj.packs(query_side + context_side):
            self._pack_projections()

    def gate(self, query: Tensor, context: Tensor) -> Tensor:
        """G = sigmoid(MLP([s_a ; s_b])) without the concatenation: [B, 1, L_q, L_k]."""
        return self._gate(linear(query, self.gate_q), linear(context, self.gate_k))

    def _gate(self, u: Tensor, v: Tensor) -> Tensor:
        """u [B, L_q, H] (W_a s_a + c), v [B, L_k, H] (W_b s_b) -> G [B, 1, L_q, L_k]."""
        b, l_q, _ = u.shape
        gate = pair_gate(u, v, *weight_and_bias(self.gate_out))
        return gate.view(b, 1, l_q, v.shape[1])

    def _heads(self, query: Tensor, context: Tensor) -> tuple[Tensor, Tensor, Tensor,
                                                                Tensor | None, Tensor | None]:
        """Projections split into heads, one copy per input tensor.

        -> q [B h, L_q, d_k], k, v [B h, L_k, d_k], gate halves u [B, L_q, H], v [B, L_k, H]
        (None without a gate). For `dense` q, k, v are strided views [B, h, L, d_k] instead.
        """
        b, l_q, _ = query.shape
        l_k = context.shape[1]
        h, d, dim = self.heads, self.head_dim, self.dim
        dense = self.mode == "dense"
        gated = self.mode == "selective"
        gate_u = gate_v = None
        # one split per projection (its backward is one cat; slices would each zero-fill a
        # gradient of the whole projection)
        # (the C methods split_with_sizes and view: Tensor.split and .unflatten are Python
        # wrappers, a few microseconds per call at batch 1)
        self._follow_projection_layers()
        if context is query:
            proj = self.self_proj(query)  # [B, L, (H +) 3D (+ H)]: gate_q | q k v | gate_k
            if gated:
                gate_u, proj, gate_v = proj.split_with_sizes(
                    [self.gate_hidden, 3 * dim, self.gate_hidden], dim=-1)
            qkv = proj.view(b, l_q, 3, h, d).permute(2, 0, 3, 1, 4)
            q, k, v = (qkv if dense else qkv.reshape(3, b * h, l_q, d)).unbind(0)
        else:
            proj_q = self.query_proj(query)  # [B, L_q, (H +) D]: gate_q | q
            proj_c = self.context_proj(context)  # [B, L_k, 2D (+ H)]: k v | gate_k
            if gated:
                gate_u, proj_q = proj_q.split_with_sizes([self.gate_hidden, dim], dim=-1)
                proj_c, gate_v = proj_c.split_with_sizes([2 * dim, self.gate_hidden], dim=-1)
            q = proj_q.view(b, l_q, h, d).transpose(1, 2)
            kv = proj_c.view(b, l_k, 2, h, d).permute(2, 0, 3, 1, 4)
            if not dense:
                q, kv = q.reshape(b * h, l_q, d), kv.reshape(2, b * h, l_k, d)
            k, v = kv.unbind(0)
        return q, k, v, gate_u, gate_v

    def forward(self, query: Tensor, context: Tensor, mask: AttentionMask) -> Tensor:
        b, l_q, _ = query.shape
        l_k = context.shape[1]
        h, d = self.heads, self.head_dim
        dropout = self.dropout if self.training else 0.0
        # (dropout outside autograd, a train-mode forward under no_grad, stays composed)
        if (self.mode != "dense" and (dropout == 0.0 or torch.is_grad_enabled())
                and native.eligible(query)):
            return self._merge(self._fused_score_map(query, context, mask, dropout), mask)
        q, k, v, gate_u, gate_v = self._heads(query, context)
        if self.mode == "dense":
            # strided head views; the fused kernel reads them in place
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask.bias,
                                                 dropout_p=dropout, scale=self.scale)
            return self._merge(out.transpose(1, 2), mask)
        head_bias = mask.head_bias if mask.head_bias is not None else _per_head(mask.bias, h)
        # bias + scale * Q K^T in one call; the -inf bias masks both branches: softmax gives 0
        # and ReLU(-inf)^2 = 0
        scores = torch.baddbmm(head_bias, q, k.transpose(1, 2), alpha=self.scale).view(
            b, h, l_q, l_k)
        if self.mode == "weighted":  # w_1 dense + w_2 sparse with w_1 + w_2 = 1
            attn = mix_scores(scores, self.mix_logits.softmax(dim=0)[0])
        elif self.mode == "selective":
            attn = mix_scores(scores, self._gate(gate_u, gate_v))
        else:
            attn = torch.relu(scores)  # ReLU keeps its output for autograd
            attn = attn.square() if torch.is_grad_enabled() else attn.square_()
        if dropout > 0.0:
            attn = self.attn_drop(attn)
        out = torch.bmm(attn.view(b * h, l_q, l_k), v).view(b, h, l_q, d).transpose(1, 2)
        return self._merge(out, mask)

    def _fused_score_map(self, query: Tensor, context: Tensor, mask: AttentionMask,
                         dropout: float) -> Tensor:
        """The heads' merged values [B, L_q, D] from one call of the fused kernel
        (`mfp.model.native`), read in place from the packed projections; in training an
        autograd node whose backward is the kernel's, with dropout p on the weights."""
        gated = self.mode == "selective"
        hidden, dim = (self.gate_hidden if gated else 0), self.dim
        self._follow_projection_layers()
        if context is query:  # [gate_q | q | k | v | gate_k]
            q_src = c_src = self.self_proj(query)
            q_col, k_col = hidden, hidden + dim
        else:  # [gate_q | q] and [k v | gate_k]
            q_src, c_src = self.query_proj(query), self.context_proj(context)
            q_col, k_col = hidden, 0
        gate_w, gate_b = weight_and_bias(self.gate_out) if gated else (None, None)
        mix = self.mix_logits.softmax(dim=0) if self.mode == "weighted" else None  # [w_1, w_2]
        return native.score_map(
            q_src, q_col, 0, c_src, k_col, k_col + dim, k_col + 2 * dim, mask.bias,
            heads=self.heads, head_dim=self.head_dim, gate_hidden=hidden, mode=self.mode,
            scale=self.scale, gate_weight=gate_w, gate_bias=gate_b, mix=mix, dropout=dropout)

    def _merge(self, heads: Tensor, mask: AttentionMask) -> Tensor:
        """[B, L_q, h, d_k] (or [B, L_q, D]) -> output projection [B, L_q, D], rows without a
        key zeroed."""
        b, l_q = heads.shape[:2]
        out = linear(heads.reshape(b, l_q, self.dim), self.out)
        return out if mask.empty is None else out.masked_fill(mask.empty, 0.0)
