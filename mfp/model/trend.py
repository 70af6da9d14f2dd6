"""Temporal trend patches (paper section III-C, "Temporal Trend Modeling"; PatchTST-style).

A sliding window of length `P` and stride `S` runs over the (filtered) history embedding
E_out `[B', T_h, C]`; each window is flattened over time and channels (`P * C`) and projected by an
MLP to the trend width: tokens `[B', N_p, D]`.

Open choices resolved:
- End padding by replication (PatchTST's `padding_patch='end'`): the last step is repeated
  `S` times (more if `T_h < P`), so `N_p = (T_h + pad - P) // S + 1`; 10 patches for T_h=20, P=4,
  S=2 and 5 for T_h=5, P=2, S=1. The last patch always ends on the current step.
- Windows mix channels (`Linear(P * C -> D)` inside the MLP), one token per window per agent,
  rather than PatchTST's channel-independent embedding: x/y/velocity features are coupled.
- A window is valid when it holds at least one observed step; invalid windows are masked as
  keys in the trend branch's attention. Unobserved steps inside a window carry the filled
  values of `HistoryEmbedding`, never padding zeros.

Speed: the windows are one `index_select` of the steps each window covers (the replicated end
steps are the last step's index), the same tensor as padding and unfolding; its backward is an
index_add, ~3.5x faster than unfold's backward at a training batch of 64.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mfp.model.attention import cached_constant
from mfp.model.layers import MLP


class TrendPatcher(nn.Module):
    """forward(e [B', T_h, C], valid [B', T_h]) -> (tokens [B', N_p, D], patch_valid [B', N_p])"""

    def __init__(self, channels: int, dim: int, seq_len: int, patch_len: int, stride: int) -> None:
        super().__init__()
        if patch_len < 1 or stride < 1:
            raise ValueError(f"patch_len ({patch_len}) and stride ({stride}) must be >= 1")
        self.patch_len, self.stride = patch_len, stride
        self.pad = max(stride, patch_len - seq_len)
        self.num_patches = (seq_len + self.pad - patch_len) // stride + 1
        self.seq_len = seq_len
        self.mlp = MLP(patch_len * channels, dim, dim)

    def window_steps(self, device: torch.device) -> Tensor:
        """[N_p * P] int64: the step read at each position of each window; positions past the
        last step (the end padding) read the last step. One tensor per shape and device
        (`cached_constant`, not a buffer)."""
        def build() -> Tensor:
            starts = torch.arange(self.num_patches, device=device) * self.stride
            steps = starts[:, None] + torch.arange(self.patch_len, device=device)
            return steps.clamp(max=self.seq_len - 1).flatten()

        key = ("windows", self.num_patches, self.patch_len, self.stride, self.seq_len, device)
        return cached_constant(key, build)

    def _windows(self, x: Tensor, steps: Tensor) -> Tensor:
        """[B', T_h, ...] -> [B', N_p, P, ...] with end replication padding."""
        windows = x.index_select(1, steps)  # [B', N_p * P, ...]
        return windows.view(x.shape[0], self.num_patches, self.patch_len, *x.shape[2:])

    def patches(self, e: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        """Raw windows [B', N_p, P, C] and their validity [B', N_p]."""
        steps = self.window_steps(e.device)
        return self._windows(e, steps), self._windows(valid, steps).any(dim=2)

    def forward(self, e: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        windows, patch_valid = self.patches(e, valid)
        return self.mlp(windows.flatten(2)), patch_valid
