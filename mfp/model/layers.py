"""Building blocks shared by the temporal and spatial parts: a two-layer MLP and the pre-norm
transformer block around `SelectiveAttention`.

The paper says only "stacked selective attention layers"; the block layout is the standard
pre-norm one used by AST and most trajectory transformers (HiVT, QCNet):

    x = x + Dropout(Attn(LN(x), LN(context)))        # context = x for self-attention
    x = x + Dropout(FFN(LN(x)))                       # FFN: Linear(D, m*D) -> GELU -> Linear(m*D, D)

Open choices resolved here: FFN expansion `ffn_mult` (default 4, as in HiVT/QCNet; the paper gives
none) and GELU in the FFN. Cross-attention normalises queries and context with separate
LayerNorms so each side keeps its own statistics.

Speed: the block calls its LayerNorms' and Linears' functions with their parameters (no module
call per norm or layer; `mfp.model.fused.linear` fuses bias and GELU into large GEMMs at
inference), applies the FFN's GELU and each residual add in the pass of the dropout next to
them in training (`gelu_dropout`, `add_dropout`) and, in eval mode or without dropout, makes no
dropout calls.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mfp.model.attention import AttentionMask, SelectiveAttention
from mfp.model.dropout import Dropout, add_dropout, gelu_dropout
from mfp.model.fused import linear, weight_and_bias


def layer_norm(x: Tensor, norm: nn.LayerNorm) -> Tensor:
    """`norm(x)` without the module call and functional wrapper (a few microseconds each, and
    a forward runs 22 of them)."""
    weight, bias = weight_and_bias(norm)
    return torch.layer_norm(x, norm.normalized_shape, weight, bias, norm.eps)


class MLP(nn.Sequential):
    """Linear(in, hidden) -> ReLU -> Linear(hidden, out), applied over the last axis."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))

    def forward(self, x: Tensor) -> Tensor:
        # Linear + ReLU as one fused call at inference (mfp.model.fused); the Sequential keeps
        # the checkpoint names 0. / 2. (unpacked by iterating, cheaper than indexing)
        first, _, second = self
        return linear(linear(x, first, "relu"), second)


class AttentionBlock(nn.Module):
    """Pre-norm attention + feed-forward block.

    forward(x [B, L_q, D], mask, context [B, L_k, D] or None) -> [B, L_q, D]
    """

    def __init__(
        self,
        dim: int,
        heads: int,
        mode: str = "selective",
        *,
        cross: bool = False,
        ffn_mult: int = 4,
        gate_hidden: int = 16,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim) if cross else None
        self.attn = SelectiveAttention(dim, heads, mode, gate_hidden=gate_hidden, dropout=dropout)
        self.norm_ff = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            nn.Linear(dim, ffn_mult * dim),
            nn.GELU(),
            Dropout(dropout),
            nn.Linear(ffn_mult * dim, dim),
        )
        self.drop = Dropout(dropout)

    def forward(self, x: Tensor, mask: AttentionMask, context: Tensor | None = None, *,
                last_only: bool = False) -> Tensor:
        """`last_only` (self-attention): keys and values from every token of `x`, but only the
        last token is updated and returned ([B, 1, D]); `mask` must then be that row's mask.
        It is exactly the last row of the full block, at 1 / L_q of the query-side cost."""
        q = layer_norm(x, self.norm_q)
        if context is None:
            kv = q
            if last_only:
                x, q = x[:, -1:], q[:, -1:]
        else:
            assert self.norm_kv is not None, "built without cross=True"
            kv = layer_norm(context, self.norm_kv)
        up, _, ffn_drop, down = self.ffn  # the Sequential keeps the checkpoint names ffn.0 / ffn.3
        # eval mode (or p = 0) makes no dropout calls: identities that still cost a dispatch
        dropping = self.training and (self.drop.p > 0 or ffn_drop.p > 0)
        out = self.attn(q, kv, mask)
        x = add_dropout(x, out, self.drop.p) if dropping else x + out
        h = layer_norm(x, self.norm_ff)
        h = gelu_dropout(linear(h, up), ffn_drop.p) if dropping else linear(h, up, "gelu")
        out = linear(h, down)
        return add_dropout(x, out, self.drop.p) if dropping else x + out
