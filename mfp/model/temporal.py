"""Trend-aware temporal selective attention, TSAM (paper section III-C).

Two branches per agent, each a `TemporalBranch`:
- points: one token per history step, the filtered embedding E_out `[B', T_h, D]`;
- trends: one token per sliding window, from `TrendPatcher` `[B', N_p, D]`.
Each branch adds learnable position embeddings, appends a learnable summary token
(`S_i` of shape `[B', P_i + 1, D]`), and runs a stack of causal attention blocks
(`AttentionBlock`: pre-norm, residual, feed-forward). The summary tokens of both branches are
fused by an MLP into one node per agent, E_h `[B', D]`.

Open choices resolved:
- The "+1" token is a summary token placed last: under the causal mask it is the only position
  that sees every step, and its final state is the branch's "last state" the paper aggregates.
  It is always a valid key/query; padded steps and invalid windows are masked keys.
- Position embeddings are per branch (the paper assigns "different learnable position tokens"
  to the two sequences), initialised N(0, 0.02^2); the summary token likewise.
- Fusion: `MLP(concat(z_point, z_trend))`, Linear(2D, D) -> ReLU -> Linear(D, D); without the
  trend branch (`trend=False`, the "w/o temporal trends" ablation) the MLP takes z_point alone.
- A final LayerNorm closes each branch (pre-norm stacks leave the residual stream
  unnormalised).
- Trend width D_p equals the model width D.

Speed: `forward` reads only the summary token, so the last block of each branch is run for
that one query (keys and values from every token; `AttentionBlock(last_only=True)`), which is
exactly the last row of the full block at 1 / L of its query-side cost (attention rows, gate,
output projection, FFN). One causal mask per branch serves every block (the last one reads its
last row). `encode` keeps the full stack for analysis; tests check `forward == encode[:, -1]`.
In eager CPU inference a branch is one call of a C kernel (`mfp.model.native.temporal_branch`,
and MFPNet runs both branches inside its one kernel call): it keeps only the observed
steps and the summary token of each agent, the same function (the masked steps never reach the
summary), with the agent's tokens in cache through every block. Elsewhere (training, compile,
export) the composed ops below run, their token-wide GEMMs as fused oneDNN calls at inference
(`mfp.model.fused`). The two branches run one after the other: their weights differ, so one
grouped computation of both (branch as a batch axis, trends padded to the points' length) would
need batched matmuls (MKL's, ~1.9x the time of the two oneDNN calls per GEMM at batch 1 on the
AMD CPU measured) over twice the trend rows, more than the operator calls it saves.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mfp.model import native
from mfp.model.attention import AttentionMask, build_attention_mask
from mfp.model.layers import MLP, AttentionBlock, layer_norm
from mfp.model.trend import TrendPatcher


class TemporalBranch(nn.Module):
    """Position embeddings + appended summary token + causal attention stack.

    encode(tokens [B', L, D], valid [B', L]) -> every token's state [B', L + 1, D]
    forward(tokens, valid) -> the summary state [B', D]
    """

    def __init__(
        self,
        dim: int,
        length: int,
        heads: int,
        layers: int,
        mode: str,
        *,
        ffn_mult: int = 4,
        gate_hidden: int = 16,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.pos = nn.Parameter(torch.randn(length, dim) * 0.02)
        self.summary = nn.Parameter(torch.randn(dim) * 0.02)
        self.blocks = nn.ModuleList(
            AttentionBlock(dim, heads, mode, ffn_mult=ffn_mult, gate_hidden=gate_hidden,
                           dropout=dropout)
            for _ in range(layers)
        )
        self.norm = nn.LayerNorm(dim)
        self.mask_heads = heads if layers else None  # the per-head mask the blocks read

    def _inputs(self, tokens: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        n = tokens.shape[0]
        x = torch.cat([tokens + self.pos, self.summary.expand(n, 1, -1)], dim=1)
        return x, F.pad(valid, (0, 1), value=True)  # the summary key is always valid

    def _mask(self, key_valid: Tensor, zero_empty: bool, tokens: Tensor) -> AttentionMask:
        # the per-head copy only where the composed score map will read it
        heads = None if native.eligible(tokens) else self.mask_heads
        return build_attention_mask(key_valid, causal=True, zero_empty=zero_empty, heads=heads)

    def encode(self, tokens: Tensor, valid: Tensor) -> Tensor:
        x, key_valid = self._inputs(tokens, valid)
        mask = self._mask(key_valid, zero_empty=True, tokens=x)
        for block in self.blocks:
            x = block(x, mask)
        return self.norm(x)

    def forward(self, tokens: Tensor, valid: Tensor) -> Tensor:
        # Equal to encode(...)[:, -1]. Rows without a key (steps before the first observation)
        # are left unzeroed: they sit at masked key positions, so no layer reads them. The last
        # block only updates the summary token (the only state read afterwards); its causal row
        # sees every valid key and is never empty.
        if native.stack_eligible(self, tokens):  # eager CPU inference: one kernel call
            return native.temporal_branch(self, tokens, valid)
        x, key_valid = self._inputs(tokens, valid)
        if len(self.blocks) == 0:
            return self.norm(x[:, -1])
        mask = self._mask(key_valid, zero_empty=False, tokens=x)
        *blocks, last = self.blocks  # (iterating: a ModuleList slice builds a new ModuleList)
        for block in blocks:
            x = block(x, mask)
        x = last(x, mask.last_query(), last_only=True)
        return layer_norm(x[:, 0], self.norm)


class TemporalEncoder(nn.Module):
    """Point and trend branches fused into one node per agent.

    forward(e [B', T_h, D] filtered embedding, valid [B', T_h] observed steps) -> E_h [B', D]
    """

    def __init__(
        self,
        dim: int,
        seq_len: int,
        heads: int = 4,
        layers: int = 2,
        mode: str = "selective",
        *,
        trend: bool = True,
        patch_len: int = 4,
        patch_stride: int = 2,
        ffn_mult: int = 4,
        gate_hidden: int = 16,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        branch = dict(ffn_mult=ffn_mult, gate_hidden=gate_hidden, dropout=dropout)
        self.points = TemporalBranch(dim, seq_len, heads, layers, mode, **branch)
        self.patcher: TrendPatcher | None = None
        self.trends: TemporalBranch | None = None
        if trend:
            self.patcher = TrendPatcher(dim, dim, seq_len, patch_len, patch_stride)
            self.trends = TemporalBranch(dim, self.patcher.num_patches, heads, layers, mode,
                                         **branch)
        self.fuse = MLP(dim * (2 if trend else 1), dim, dim)

    def forward(self, e: Tensor, valid: Tensor) -> Tensor:
        z = self.points(e, valid)
        if self.patcher is not None and self.trends is not None:
            patches, patch_valid = self.patcher(e, valid)
            z = torch.cat([z, self.trends(patches, patch_valid)], dim=-1)
        return self.fuse(z)
