"""Constant-velocity baseline: the sanity floor every learned model must beat.

The target (agent 0) keeps its current velocity: `traj[k, i] = s_k * v * dt * (i + 1)` in the
target-centric frame (the target sits at the origin at t = 0), `vel[k, i] = s_k * v`, and all K
modes get equal logits (uniform probabilities).

Open choices resolved:
- v is the target's velocity feature (`hist[..., 2:4]`, metres per second) averaged over the
  last `window` observed steps (window = 5 is the mean of the last 5 displacements, the usual
  Argoverse constant-velocity baseline; window = 1 is the current velocity, which is noisy on
  real tracks); with position-only histories (F = 2) it is the last displacement over `dt`, or
  zero when the previous step is unobserved.
- Modes: `spread = 0` gives K identical copies; `spread > 0` gives K speed scales evenly spaced in
  [1 - spread, 1 + spread] (a cheap multimodal floor for minADE_K / minFDE_K).
- No trainable parameters; the forward signature and output contract equal `MFPNet`'s.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mfp.data.batch import SceneBatch


def recent_velocity(hist: Tensor, hist_mask: Tensor, window: int) -> Tensor:
    """[B, 2] mean of the target's velocity feature over its last `window` observed steps.

    hist [B, A, T_h, F>=4] (vx, vy at 2:4), hist_mask [B, A, T_h]; unobserved steps are left out
    of the mean (a target observed in none of them gets zero).
    """
    w = min(int(window), hist.shape[-2])
    mask = hist_mask[:, 0, -w:].to(hist.dtype).unsqueeze(-1)  # [B, w, 1]
    return (hist[:, 0, -w:, 2:4] * mask).sum(1) / mask.sum(1).clamp_min(1.0)


class ConstantVelocity(nn.Module):
    """forward(batch: SceneBatch) -> {'traj' [B, K, T_f, 2], 'vel' [B, K, T_f, 2], 'logits' [B, K]}"""

    def __init__(self, t_f: int, num_modes: int = 1, dt: float = 0.1, spread: float = 0.0,
                 window: int = 1) -> None:
        super().__init__()
        if window < 1:
            raise ValueError(f"ConstantVelocity window must be >= 1 step, got {window}")
        self.window = int(window)
        if t_f < 1 or num_modes < 1 or dt <= 0 or not 0.0 <= spread < 1.0:
            raise ValueError(
                f"ConstantVelocity needs t_f >= 1, num_modes >= 1, dt > 0 and 0 <= spread < 1; "
                f"got t_f={t_f}, num_modes={num_modes}, dt={dt}, spread={spread}"
            )
        self.t_f, self.num_modes, self.dt = t_f, num_modes, dt
        scales = torch.linspace(1.0 - spread, 1.0 + spread, num_modes) if num_modes > 1 \
            else torch.ones(1)
        self.register_buffer("scales", scales, persistent=False)
        self.register_buffer("horizon", dt * torch.arange(1, t_f + 1, dtype=torch.float32),
                             persistent=False)

    def target_velocity(self, batch: SceneBatch) -> Tensor:
        """[B, 2] velocity of agent 0 at the current step."""
        hist = batch.hist[:, 0]
        if hist.shape[-1] >= 4:
            return recent_velocity(batch.hist, batch.hist_mask, self.window)
        if hist.shape[-2] < 2:
            return torch.zeros_like(hist[:, -1, :2])
        seen = batch.hist_mask[:, 0, -2].unsqueeze(-1).to(hist.dtype)
        return (hist[:, -1, :2] - hist[:, -2, :2]) / self.dt * seen

    def forward(self, batch: SceneBatch) -> dict[str, Tensor]:
        vel = self.scales[None, :, None] * self.target_velocity(batch)[:, None, :]  # [B, K, 2]
        b = vel.shape[0]
        return {
            "traj": self.horizon[None, None, :, None] * vel.unsqueeze(2),
            "vel": vel.unsqueeze(2).expand(b, self.num_modes, self.t_f, 2),
            "logits": vel.new_zeros(b, self.num_modes),
        }
