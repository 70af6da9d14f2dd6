"""CRAT-Pred (Schmidt et al., ICRA 2022), the fastest map-free peer, rebuilt from its published
architecture so that its latency is measured beside ours on the same machine, in one process
(`python -m mfp.run task=bench bench.compare=[peer_crat_pred]`).

    displacements [N, T_h - 1, 3] --LSTM(3 -> 128), last state--> [N, 128]      (N: every agent)
        --2 x (crystal graph conv over the scene's fully connected graph, ReLU)--> [N, 128]
        --multi-head self-attention (4 heads) per scene--> target row [B, 128]
        --K residual prediction nets--> traj [B, K, T_f, 2]

- Inputs, as its Argoverse extractor builds them in the target-centric frame: per agent and
  step the displacement (x, y) to the previous step and a flag that both steps are observed
  (the displacement is zeroed where it is not); the graph's edge feature is the difference of
  the two agents' current positions (receiver minus sender).
- Crystal graph convolution (Xie & Grossman 2018, as torch_geometric's `CGConv(dim=2,
  batch_norm=True)` computes it): `x_i' = x_i + BN(sum_j sigmoid(z_ij W_f + b_f) *
  softplus(z_ij W_s + b_s))`, `z_ij = [x_i, x_j, e_ij]`, over every other agent j of the scene
  (no self edges).
- Self-attention: `nn.MultiheadAttention(128, 4)`, sequence-first, padded agents masked as keys,
  no residual or norm around it; only the target's row is decoded.
- Prediction net (one per mode): `relu(x + GN(W_2 relu(GN(W_1 x))))` then a linear layer to
  the T_f x 2 positions, GN = GroupNorm(1, 128).
- 514,920 parameters at the defaults, the 515K the paper states.

Differences from the published code, none of which adds work: the LSTM starts from zero states
(the published forward draws random ones on every call); the edge lists are built from the
padded batch with tensor ops (the published code builds them per scene with scipy on every
forward); predictions stay in the target frame (mfp's models too: the global transform is the
caller's). Outputs follow the `MFPNet` contract: `vel` is the finite difference of `traj` over
`dt` and the logits are zeros. CRAT-Pred scores no modes: its first mode is its most probable
prediction, and a tie's argmax is mode 0, so K = 1 metrics read that mode, as its evaluation
does. It trains through mfp's losses like any network here (its own schedule trains mode 0
first and the other five after freezing, which mfp does not replicate); its accuracy figures in
experiments/ come from the published training code.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mfp.data.batch import SceneBatch


class CrystalGraphConv(nn.Module):
    """forward(x [N, D], senders [E], receivers [E], edge_attr [E, dim]) -> [N, D]."""

    def __init__(self, channels: int, dim: int) -> None:
        super().__init__()
        self.lin_f = nn.Linear(2 * channels + dim, channels)
        self.lin_s = nn.Linear(2 * channels + dim, channels)
        self.bn = nn.BatchNorm1d(channels)

    def forward(self, x: Tensor, senders: Tensor, receivers: Tensor, edge_attr: Tensor) -> Tensor:
        z = torch.cat([x.index_select(0, receivers), x.index_select(0, senders), edge_attr], -1)
        messages = torch.sigmoid(self.lin_f(z)) * F.softplus(self.lin_s(z))  # [E, D]
        summed = torch.zeros_like(x).index_add_(0, receivers, messages)
        return x + self.bn(summed)


class PredictionNet(nn.Module):
    """forward(x [B, D]) -> [B, T_f * 2]: a residual block, then the output layer."""

    def __init__(self, channels: int, t_f: int) -> None:
        super().__init__()
        self.weight1 = nn.Linear(channels, channels)
        self.norm1 = nn.GroupNorm(1, channels)
        self.weight2 = nn.Linear(channels, channels)
        self.norm2 = nn.GroupNorm(1, channels)
        self.output_fc = nn.Linear(channels, 2 * t_f)

    def forward(self, x: Tensor) -> Tensor:
        h = self.norm2(self.weight2(F.relu(self.norm1(self.weight1(x)))))
        return self.output_fc(F.relu(h + x))


class CratPred(nn.Module):
    """forward(batch: SceneBatch) -> {'traj' [B, K, T_f, 2], 'vel' [B, K, T_f, 2], 'logits' [B, K]}"""

    def __init__(self, *, t_f: int = 30, num_modes: int = 6, dt: float = 0.1,
                 hidden: int = 128, heads: int = 4, graph_layers: int = 2) -> None:
        super().__init__()
        if min(t_f, num_modes, hidden, heads) < 1 or dt <= 0 or graph_layers < 0:
            raise ValueError(f"CratPred needs t_f, num_modes, hidden, heads >= 1, dt > 0 and "
                             f"graph_layers >= 0; got t_f={t_f}, num_modes={num_modes}, "
                             f"hidden={hidden}, heads={heads}, dt={dt}, graph_layers={graph_layers}")
        self.t_f, self.num_modes, self.dt = t_f, num_modes, dt
        self.lstm = nn.LSTM(input_size=3, hidden_size=hidden, batch_first=True)
        self.graph = nn.ModuleList(CrystalGraphConv(hidden, 2) for _ in range(graph_layers))
        self.attention = nn.MultiheadAttention(hidden, heads)
        self.predictors = nn.ModuleList(PredictionNet(hidden, t_f) for _ in range(num_modes))

    @staticmethod
    def displacements(hist: Tensor, hist_mask: Tensor) -> Tensor:
        """hist [N, T_h, F] (x, y first), hist_mask [N, T_h] -> [N, T_h - 1, 3]: the step's
        displacement and whether both of its ends are observed (zero where not)."""
        both = (hist_mask[:, 1:] & hist_mask[:, :-1]).unsqueeze(-1).to(hist.dtype)
        step = (hist[:, 1:, :2] - hist[:, :-1, :2]) * both
        return torch.cat([step, both], dim=-1)

    @staticmethod
    def scene_edges(agent_mask: Tensor) -> tuple[Tensor, Tensor]:
        """agent_mask [B, A] -> (senders, receivers) [E]: every ordered pair of distinct real
        agents of a scene, as indices into the real agents in batch order."""
        a = agent_mask.shape[1]
        pairs = agent_mask.unsqueeze(2) & agent_mask.unsqueeze(1)
        pairs &= ~torch.eye(a, dtype=torch.bool, device=agent_mask.device)
        b, sender, receiver = pairs.nonzero(as_tuple=True)
        packed = agent_mask.reshape(-1).cumsum(0) - 1  # padded slot -> index among real agents
        return packed[b * a + sender], packed[b * a + receiver]

    def forward(self, batch: SceneBatch) -> dict[str, Tensor]:
        hist, agent_mask = batch.hist, batch.agent_mask
        b, a, t_h, f = hist.shape
        real = agent_mask.reshape(-1).nonzero(as_tuple=True)[0]  # [N]
        agents = hist.reshape(b * a, t_h, f).index_select(0, real)
        observed = batch.hist_mask.reshape(b * a, t_h).index_select(0, real)
        states, _ = self.lstm(self.displacements(agents, observed))
        x = states[:, -1]  # [N, D]
        senders, receivers = self.scene_edges(agent_mask)
        centers = agents[:, -1, :2]
        edge_attr = centers.index_select(0, receivers) - centers.index_select(0, senders)
        for conv in self.graph:
            x = F.relu(conv(x, senders, receivers, edge_attr))
        padded = x.new_zeros(b * a, x.shape[1]).index_copy_(0, real, x).view(b, a, -1)
        seq = padded.transpose(0, 1)  # [A, B, D]: the module is sequence-first
        attended, _ = self.attention(seq, seq, seq, key_padding_mask=~agent_mask,
                                     need_weights=False)
        target = attended[0]  # [B, D]
        traj = torch.stack([p(target) for p in self.predictors], 1).view(
            b, self.num_modes, self.t_f, 2)
        vel = torch.diff(traj, dim=2, prepend=traj.new_zeros(b, self.num_modes, 1, 2)) / self.dt
        return {"traj": traj, "vel": vel, "logits": traj.new_zeros(b, self.num_modes)}
