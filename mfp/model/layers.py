"""Building blocks shared by the temporal and spatial parts: a two-layer MLP and the pre-norm
transformer block around `SelectiveAttention`.

The paper says only "stacked selective attention layers"; the block layout is the standard
pre-norm one used by AST and most trajectory transformers (HiVT, QCNet):

    x = x + Dropout(Attn(LN(x), LN(context)))        # context = x for self-attention
    x = x + Dropout(FFN(LN(x)))                       # FFN: Linear(D, m*D) -> GELU -> Linear(m*D, D)

Open choices resolved here: FFN expansion `ffn_mult` (default 4, as in HiVT/QCNet; the paper gives
none) and GELU in the FFN. Cross-attention normalises queries and context with separate
LayerNorms so each side keeps its own statistics.
"""

from __future__ import annotations

from torch import Tensor, nn

from mfp.model.attention import AttentionMask, SelectiveAttention
from mfp.model.fused import linear


class MLP(nn.Sequential):
    """Linear(in, hidden) -> ReLU -> Linear(hidden, out), applied over the last axis."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int) -> None:
        super().__init__(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))

    def forward(self, x: Tensor) -> Tensor:
        # Linear + ReLU as one fused call at inference (mfp.model.fused); the Sequential keeps
        # the checkpoint names 0. / 2.
        return linear(linear(x, self[0], "relu"), self[2])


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
            nn.Dropout(dropout),
            nn.Linear(ffn_mult * dim, dim),
        )
        self.drop = nn.Dropout(dropout)

    def _drop(self, x: Tensor, drop: nn.Module) -> Tensor:
        # eval mode (or p = 0): skip the call, an identity that still costs a dispatch
        return drop(x) if self.training and drop.p > 0 else x

    def forward(self, x: Tensor, mask: AttentionMask, context: Tensor | None = None, *,
                last_only: bool = False) -> Tensor:
        """`last_only` (self-attention): keys and values from every token of `x`, but only the
        last token is updated and returned ([B, 1, D]); `mask` must then be that row's mask.
        It is exactly the last row of the full block, at 1 / L_q of the query-side cost."""
        q = self.norm_q(x)
        if context is None:
            kv = q
            if last_only:
                x, q = x[:, -1:], q[:, -1:]
        else:
            assert self.norm_kv is not None, "built without cross=True"
            kv = self.norm_kv(context)
        x = x + self._drop(self.attn(q, kv, mask), self.drop)
        up, _, drop, down = self.ffn  # the Sequential keeps the checkpoint names ffn.0 / ffn.3
        h = self._drop(linear(self.norm_ff(x), up, "gelu"), drop)
        return x + self._drop(linear(h, down), self.drop)
