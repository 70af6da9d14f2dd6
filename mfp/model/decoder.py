"""The multimodal trajectory decoder (paper section III-E): "corresponding MLPs are applied to
decode [E_a] into future trajectories, velocities and multimodal scores".

forward(E_a [B, K, D]) -> {'traj': [B, K, T_f, 2], 'vel': [B, K, T_f, 2], 'logits': [B, K]}

Open choices resolved:
- Three independent two-layer MLPs (Linear(D, D) -> ReLU -> Linear), one per output.
- Positions are regressed directly in the target-centric frame (as HiVT does), not as
  integrated velocities, so the velocity head is a separate, auxiliary prediction.
- Scores are unnormalised logits; softmax belongs to the loss and the metrics.

Speed: the three first layers read the same input and run as one GEMM
(`mfp.model.packed.PackedLinear`, no copy of the weights at inference); each second layer reads
its slice of that GEMM's output in place. The MLPs keep their parameters.
"""

from __future__ import annotations

from torch import Tensor, nn

from mfp.model.fused import linear
from mfp.model.layers import MLP
from mfp.model.packed import PackedLinear


class MultimodalHead(nn.Module):
    """MLPs from mode embeddings to trajectories, velocities and mode logits."""

    def __init__(self, dim: int, t_f: int) -> None:
        super().__init__()
        self.t_f = t_f
        self.traj = MLP(dim, dim, 2 * t_f)
        self.vel = MLP(dim, dim, 2 * t_f)
        self.score = MLP(dim, dim, 1)
        self.hidden = PackedLinear(self.traj[0], self.vel[0], self.score[0])

    def forward(self, modes: Tensor) -> dict[str, Tensor]:
        b, k, _ = modes.shape
        firsts = (self.traj[0], self.vel[0], self.score[0])
        if not self.hidden.packs(firsts):
            self.hidden = PackedLinear(*firsts)  # a first layer was replaced: pack the new one
        hidden = self.hidden.split(self.hidden(modes, "relu"))  # 3 x [B, K, D], strided views
        outputs = (second for _, _, second in (self.traj, self.vel, self.score))  # 2nd layers
        traj, vel, score = (linear(h, out) for h, out in zip(hidden, outputs, strict=True))
        return {
            "traj": traj.reshape(b, k, self.t_f, 2),
            "vel": vel.reshape(b, k, self.t_f, 2),
            "logits": score.squeeze(-1),
        }
