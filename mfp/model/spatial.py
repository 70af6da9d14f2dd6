"""Spatial part (paper section III-D): social attention among agents, then the spatial selective
attention of K learnable mode queries over the agent nodes (SSAM).

`SocialEncoder`: nodes `[B, A, D]` -> `[B, A, D]`, a stack of attention blocks among the agents of
each scene with a key padding mask (no causal mask).
`ModeQueryDecoder`: nodes `[B, A, D]` -> E_a `[B, K, D]`, K learnable queries refined by stacked
cross-attention blocks (queries against agent nodes, agent padding masked).

Open choices resolved:
- The social layers default to dense attention: the paper calls them "social attention layers"
  and states the selective mechanism for the mode-query module. `SocialEncoder(mode=...)` takes
  any mode; `MFPNet` applies `spatial_attention` to the mode-query decoder (the SSAM ablation).
- No distance mask or relative-position features: every agent's node already encodes its own
  history in the target-centric frame.
- Queries are anchored on the target: query_k = q_k + n_target (the target's node after social
  attention), so the K modes are modes of *this* target's future; q_k ~ N(0, 1) so modes
  start distinct.
- The selective gate pairs query and key features, R[m, j] = [q_m ; n_j], decomposed as in
  `SelectiveAttention`. No mode-to-mode self-attention (the paper describes none).
- A final LayerNorm closes both stacks.

Both stacks mask the same keys (agent padding), so `MFPNet` builds that mask once per batch and
hands it to both (its rows broadcast over any number of queries). In eager CPU inference each
stack is a C kernel instead, scene by scene, which masks the padding itself: part of MFPNet's
one kernel call, or one call of its own for a stack run alone (`mfp.model.native.social_stack`,
`mode_stack`: the same function, tests/model/test_branch_kernel.py).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mfp.model import native
from mfp.model.attention import AttentionMask, build_attention_mask
from mfp.model.layers import AttentionBlock, layer_norm


def _heads(blocks: nn.ModuleList) -> int | None:
    return blocks[0].attn.heads if len(blocks) else None


class SocialEncoder(nn.Module):
    """forward(nodes [B, A, D], agent_mask [B, A]) -> [B, A, D]"""

    def __init__(
        self,
        dim: int,
        heads: int = 4,
        layers: int = 2,
        mode: str = "dense",
        *,
        ffn_mult: int = 4,
        gate_hidden: int = 16,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            AttentionBlock(dim, heads, mode, ffn_mult=ffn_mult, gate_hidden=gate_hidden,
                           dropout=dropout)
            for _ in range(layers)
        )
        self.norm = nn.LayerNorm(dim)

    def forward(self, nodes: Tensor, agent_mask: Tensor,
                mask: AttentionMask | None = None) -> Tensor:
        """`mask`: `build_attention_mask(agent_mask)`, when the caller shares one."""
        if native.stack_eligible(self, nodes):  # eager CPU inference: one kernel call
            return native.social_stack(self, nodes, agent_mask)
        if mask is None:
            mask = build_attention_mask(agent_mask, heads=_heads(self.blocks))
        for block in self.blocks:
            nodes = block(nodes, mask)
        return layer_norm(nodes, self.norm)


class ModeQueryDecoder(nn.Module):
    """forward(nodes [B, A, D], agent_mask [B, A], anchor [B, D]) -> E_a [B, K, D]"""

    def __init__(
        self,
        dim: int,
        num_modes: int,
        heads: int = 4,
        layers: int = 2,
        mode: str = "selective",
        *,
        ffn_mult: int = 4,
        gate_hidden: int = 16,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_modes, dim))
        self.blocks = nn.ModuleList(
            AttentionBlock(dim, heads, mode, cross=True, ffn_mult=ffn_mult,
                           gate_hidden=gate_hidden, dropout=dropout)
            for _ in range(layers)
        )
        self.norm = nn.LayerNorm(dim)

    def forward(self, nodes: Tensor, agent_mask: Tensor, anchor: Tensor,
                mask: AttentionMask | None = None) -> Tensor:
        """`mask`: `build_attention_mask(agent_mask)`, when the caller shares one."""
        q = self.queries + anchor.unsqueeze(1)
        if native.stack_eligible(self, q):  # eager CPU inference: one kernel call
            return native.mode_stack(self, q, nodes, agent_mask)
        if mask is None:
            mask = build_attention_mask(agent_mask, heads=_heads(self.blocks))
        for block in self.blocks:
            q = block(q, mask, context=nodes)
        return layer_norm(q, self.norm)
