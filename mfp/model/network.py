"""MFPNet: the paper's full network (section III, Fig. 2) assembled from its parts.

    hist [B, A, T_h, F] --HistoryEmbedding--> E [B*A, T_h, D]
        --MoEFrequencyFilter (or identity)--> E_out [B*A, T_h, D]
        --TemporalEncoder (points + trends, TSAM)--> E_h [B, A, D]  (+ agent type, + target flag)
        --SocialEncoder--> nodes [B, A, D]
        --ModeQueryDecoder (SSAM)--> E_a [B, K, D]
        --MultimodalHead--> traj [B, K, T_f, 2], vel [B, K, T_f, 2], logits [B, K]

Predictions are for the target agent (index 0) in the target-centric frame.

Every ablation of the paper's Tables 4 and 5 is a constructor value:
    filter='none'                    w/o frequency filter (identity on the same embedding)
    trend=False                      w/o temporal trends
    temporal_attention='dense'       w/o TSAM
    spatial_attention='dense'        w/o SSAM
    temporal_attention = spatial_attention in {'dense', 'sparse', 'weighted', 'selective'}
                                     Table 5's attention variants

Open choices resolved (beyond those in each part's docstring):
- The decoder's trajectories are offsets from the target's constant-velocity extrapolation
  (mean velocity over its last 5 observed steps; `cv_anchor=False` regresses absolute positions,
  the paper's literal reading). The paper says only "MLPs decode the trajectories"; anchoring
  is a reparameterisation of that output, not another component: without it, the default
  training budget (a few CPU minutes) ends before the model matches constant velocity.
- `input_scale` (off by default; not in the paper) divides the history features by fixed
  per-feature scales before the embedding MLP, so that layer sees inputs of order one whatever
  the data set's units: a reparameterisation of its first layer, which changes how fast the
  optimiser moves it. The constant-velocity anchor reads the raw velocities.
- `offset_speed_floor` (off by default; not in the paper): with the constant-velocity anchor,
  the head's offsets (positions and velocities) are multiplied by `|v| + floor`, the target's
  anchor speed in m/s plus a floor, so the network regresses offsets per unit of speed. How far
  a walker or a car can end up from its constant-velocity extrapolation grows with its speed;
  with this scaling the same learnt spread of modes carries over to a test scene whose agents
  move faster than the training scenes' (ETH/UCY's leave-one-out folds), and the floor keeps a
  standing agent's modes from collapsing onto its position.
- `shared_offset` (off by default; not in the paper): one more MLP, from the target's node after
  social attention, regresses a trajectory offset `[B, T_f, 2]` that is added to every mode's
  positions (before the anchor and its speed scaling). Under winner-takes-all a mode learns
  only from the scenes it wins, and on small real data some modes stay fixed offsets, the
  same in every scene (`benchmarks/mode_coverage.py`: their endpoints vary over scenes no
  more than the anchor's do); the shared part is trained by every scene's winner, so every
  mode inherits what the scene says about its future, and the per-mode outputs become
  deviations from it.
- `chunk_rows` (1280 by default, None for one pass; memory, not modelling): a batch with more
  than that many agent rows (B x A, padding included) runs the per-agent encoders (embedding,
  filter, temporal branches) in chunks of at most that many rows, and in training each chunk
  is checkpointed: it keeps only its input and is recomputed in backward on its own. Only one chunk's
  activations (or, in evaluation, its temporaries) are then alive at a time, so the largest
  batches of a size-bucketed epoch (a few with ~60 agents per scene beside a median of ~15, at
  an evaluation batch of 128) do not set the process's peak memory. The encoders treat every
  agent independently, so without dropout the values and gradients are those of one pass
  (with it, each chunk draws its own masks, which its recompute replays); a chunked training
  batch costs about one more encoder forward, a chunked evaluation batch nothing measurable.
  Compiled, exported and traced graphs never chunk, nor does the kernel call below (it runs
  agent by agent anyway).
- Agent classes enter as a learnable type embedding added to each agent node before social
  attention (the paper speaks of "heterogeneous agents" but gives no mechanism), and the
  target gets a learnable flag embedding so the social layers can tell it apart from
  neighbours without breaking their permutation symmetry.
- Every agent of the padded batch runs through the temporal encoder (no data-dependent gather,
  hence no host-device sync); padded agents are masked as keys in every later attention.
- Speed (not modelling): in eager CPU fp32 inference the whole forward is one call of mfp's C
  kernels (`mfp.model.native.trunk`: the per-agent encoder, the social stack, the mode
  queries, the head, the shared offset and the anchor; the same function as the modules,
  tested against them); graphs traced under `native.graph_kernels()` (the AOTInductor package)
  hold it as one operator. Training, and graphs traced without it, run the modules' own
  operators.
- Defaults: width 64 (C = D = D_p), 4 heads, 2 temporal layers per branch, 2 social and 2
  mode-query layers (the "2 spatial layers"), 3 experts, patch 4 / stride 2 (10 Hz presets;
  use 2 / 1 at 2 Hz), FFN expansion 4, gate hidden width 16, dropout 0.1.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from mfp.data.batch import SceneBatch
from mfp.model import native
from mfp.model.attention import ATTENTION_MODES, build_attention_mask
from mfp.model.baselines import recent_velocity
from mfp.model.decoder import MultimodalHead
from mfp.model.frequency import HistoryEmbedding, MoEFrequencyFilter
from mfp.model.layers import MLP
from mfp.model.spatial import ModeQueryDecoder, SocialEncoder
from mfp.model.temporal import TemporalEncoder

FILTERS: tuple[str, ...] = ("moe", "none")


class MFPNet(nn.Module):
    """forward(batch: SceneBatch) -> {'traj' [B, K, T_f, 2], 'vel' [B, K, T_f, 2], 'logits' [B, K]}"""

    def __init__(
        self,
        *,
        t_h: int = 20,
        t_f: int = 30,
        num_modes: int = 6,
        in_features: int = 4,
        num_agent_types: int = 5,
        hidden: int = 64,
        heads: int = 4,
        temporal_layers: int = 2,
        social_layers: int = 2,
        mode_layers: int = 2,
        experts: int = 3,
        patch_len: int = 4,
        patch_stride: int = 2,
        filter: str = "moe",
        trend: bool = True,
        temporal_attention: str = "selective",
        spatial_attention: str = "selective",
        social_attention: str = "dense",
        ffn_mult: int = 4,
        gate_hidden: int = 16,
        dropout: float = 0.1,
        cv_anchor: bool = True,
        cv_window: int = 5,
        input_scale: Sequence[float] | None = None,
        offset_speed_floor: float | None = None,
        shared_offset: bool = False,
        chunk_rows: int | None = 1280,
        dt: float = 0.1,
    ) -> None:
        super().__init__()
        if input_scale is not None:
            scale = torch.tensor([float(v) for v in input_scale], dtype=torch.float32)
            if scale.shape != (in_features,) or not bool((scale > 0).all()):
                raise ValueError(f"input_scale must hold {in_features} positive divisors (one per "
                                 f"history feature: x, y, vx, vy), got {list(input_scale)}")
            self.register_buffer("input_scale", scale, persistent=False)
        else:
            self.input_scale = None
        self.cv_anchor, self.cv_window = bool(cv_anchor), int(cv_window)
        if offset_speed_floor is not None and (not self.cv_anchor or offset_speed_floor <= 0):
            raise ValueError(f"offset_speed_floor scales the offsets from the constant-velocity "
                             f"anchor: it needs cv_anchor=True and a floor > 0 m/s, got "
                             f"{offset_speed_floor!r} with cv_anchor={cv_anchor}")
        self.offset_speed_floor = None if offset_speed_floor is None else float(offset_speed_floor)
        if chunk_rows is not None and int(chunk_rows) < 1:
            raise ValueError(f"chunk_rows must be a positive agent-row count or None, "
                             f"got {chunk_rows!r}")
        self.chunk_rows = None if chunk_rows is None else int(chunk_rows)
        self.register_buffer("horizon", dt * torch.arange(1, t_f + 1, dtype=torch.float32),
                             persistent=False)
        if filter not in FILTERS:
            raise ValueError(f"filter {filter!r} is not one of {FILTERS}")
        for name, value in [("temporal_attention", temporal_attention),
                            ("spatial_attention", spatial_attention),
                            ("social_attention", social_attention)]:
            if value not in ATTENTION_MODES:
                raise ValueError(f"{name}={value!r} is not one of {ATTENTION_MODES}")
        if min(t_h, t_f, num_modes) < 1:
            raise ValueError(f"t_h ({t_h}), t_f ({t_f}) and num_modes ({num_modes}) must be >= 1")
        self.t_h, self.t_f, self.num_modes, self.in_features = t_h, t_f, num_modes, in_features
        self.heads = heads
        shared = dict(ffn_mult=ffn_mult, gate_hidden=gate_hidden, dropout=dropout)
        self.embed = HistoryEmbedding(in_features, hidden)
        self.filter = MoEFrequencyFilter(t_h, experts) if filter == "moe" else nn.Identity()
        self.temporal = TemporalEncoder(
            hidden, t_h, heads, temporal_layers, temporal_attention,
            trend=trend, patch_len=patch_len, patch_stride=patch_stride, **shared,
        )
        self.type_embed = nn.Embedding(num_agent_types, hidden)
        self.target_embed = nn.Parameter(torch.zeros(hidden))
        self.social = SocialEncoder(hidden, heads, social_layers, social_attention, **shared)
        self.modes = ModeQueryDecoder(hidden, num_modes, heads, mode_layers, spatial_attention,
                                      **shared)
        self.head = MultimodalHead(hidden, t_f)
        self.shared_offset = MLP(hidden, hidden, 2 * t_f) if shared_offset else None

    def encode_agents(self, feats: Tensor, steps_valid: Tensor) -> Tensor:
        """Every agent's history on its own: feats [B*A, T_h, F], steps_valid [B*A, T_h] ->
        temporal nodes [B*A, D] (embedding, frequency filter, temporal encoder); in eager CPU
        inference one kernel call (`mfp.model.native.encode_agents`, the same function)."""
        if native.encoder_eligible(self, feats):
            return native.encode_agents(self, feats, steps_valid)
        return self.temporal(self.filter(self.embed(feats, steps_valid)), steps_valid)

    def _encode_agents_chunked(self, feats: Tensor, steps_valid: Tensor) -> Tensor:
        """`encode_agents` over chunks of at most `chunk_rows` agents (independent here), one
        alive at a time; training recomputes each in backward instead of keeping its
        activations."""
        chunks = -(-feats.shape[0] // self.chunk_rows)
        parts = zip(feats.chunk(chunks), steps_valid.chunk(chunks), strict=True)
        if torch.is_grad_enabled():
            return torch.cat([checkpoint(self.encode_agents, x, v, use_reentrant=False)
                              for x, v in parts])
        return torch.cat([self.encode_agents(x, v) for x, v in parts])

    def forward(self, batch: SceneBatch) -> dict[str, Tensor]:
        hist, hist_mask, agent_mask = batch.hist, batch.hist_mask, batch.agent_mask
        b, a, t_h, f = hist.shape
        if t_h != self.t_h or f != self.in_features:
            raise ValueError(
                f"MFPNet was built for histories [*, *, {self.t_h}, {self.in_features}] "
                f"(t_h, in_features) but got hist {tuple(hist.shape)}; t_h follows the data set "
                "(its timing, conf/data/*.yaml) and in_features is model.net.in_features: "
                "build the network with mfp.build.build_net from the data's config.")
        if native.trunk_eligible(self, hist):  # eager CPU inference: one kernel call
            return native.trunk(self, batch)
        steps_valid = hist_mask.reshape(b * a, t_h)
        feats = hist if self.input_scale is None else hist / self.input_scale
        feats = feats.reshape(b * a, t_h, f)
        if (self.chunk_rows is None or b * a <= self.chunk_rows or torch.compiler.is_compiling()
                or torch.jit.is_tracing()):
            nodes = self.encode_agents(feats, steps_valid)
        else:
            nodes = self._encode_agents_chunked(feats, steps_valid)
        nodes = nodes.view(b, a, -1)
        nodes = nodes + self.type_embed(batch.agent_type)
        nodes.select(1, 0).add_(self.target_embed)  # the target flag (agent 0 only)
        # one padding mask for both spatial stacks (same keys, same heads); every query row has
        # a key, the target (agent 0 of every scene is real), so no row needs zeroing; the
        # per-head copy only where the composed score map will read it; none where both
        # stacks run as kernel calls (which mask the padding themselves)
        mask = None
        if not (native.stack_eligible(self.social, nodes)
                and native.stack_eligible(self.modes, nodes)):
            mask = build_attention_mask(agent_mask, nonempty=True,
                                        heads=None if native.eligible(nodes) else self.heads)
        nodes = self.social(nodes, agent_mask, mask)
        out = self.head(self.modes(nodes, agent_mask, anchor=nodes[:, 0], mask=mask))
        if self.shared_offset is not None:  # one offset for every mode, from the target's node
            shared = self.shared_offset(nodes[:, 0]).view(b, 1, self.t_f, 2)
            out["traj"] = out["traj"] + shared
        if self.cv_anchor:
            # The head regresses offsets from the target's constant-velocity extrapolation (mean
            # velocity of its last cv_window observed steps), so training starts from the
            # kinematic floor instead of from zero; cv_anchor=False regresses positions directly.
            v = recent_velocity(hist, hist_mask, self.cv_window).view(b, 1, 1, 2)
            if self.offset_speed_floor is not None:  # offsets per m/s of the anchor's speed
                speed = v.norm(dim=-1, keepdim=True) + self.offset_speed_floor  # [B, 1, 1, 1]
                out["traj"], out["vel"] = out["traj"] * speed, out["vel"] * speed
            out["traj"] = torch.addcmul(out["traj"], self.horizon.view(1, 1, -1, 1), v)
            out["vel"] = out["vel"] + v
        return out
