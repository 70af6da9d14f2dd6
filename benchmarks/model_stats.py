"""Parameter count and forward FLOPs of the default MFPNet for both timing presets.

Usage: python benchmarks/model_stats.py [--agents 17] [--batch 1]

FLOPs are counted by `torch.utils.flop_counter.FlopCounterMode` (matmuls, convolutions and
attention kernels; element-wise ops such as softmax, GELU or the gate's ReLU are not counted)
on a synthetic batch in the target-centric frame, one scene of `--agents` agents by default
(about the number observed at the current step in an Argoverse 1 scene).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from mfp.data.batch import Scene, collate_scenes
from mfp.model import MFPNet

PRESETS = {
    "10 Hz (Argoverse 1: T_h=20, T_f=30, K=6)": dict(t_h=20, t_f=30, num_modes=6, patch_len=4,
                                                     patch_stride=2),
    "2 Hz (nuScenes: T_h=5, T_f=12, K=5)": dict(t_h=5, t_f=12, num_modes=5, patch_len=2,
                                                patch_stride=1),
}


def synthetic_scene(num_agents: int, t_h: int, rng: np.random.Generator) -> Scene:
    hist = rng.normal(size=(num_agents, t_h, 4)).astype(np.float32)
    hist_mask = np.ones((num_agents, t_h), bool)
    hist_mask[1:, : t_h // 4] = False  # neighbours often enter the scene late
    return Scene(hist=hist, hist_mask=hist_mask, agent_type=rng.integers(0, 5, num_agents),
                 origin=np.zeros(2), heading=0.0, scene_id="synthetic")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=17)
    parser.add_argument("--batch", type=int, default=1)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"| preset | parameters | forward GFLOPs (batch {args.batch}, {args.agents} agents) |")
    print("|---|---|---|")
    for name, preset in PRESETS.items():
        model = MFPNet(**preset).eval()
        batch = collate_scenes([synthetic_scene(args.agents, preset["t_h"], rng)
                                for _ in range(args.batch)])
        counter = FlopCounterMode(display=False)
        with torch.inference_mode(), counter:
            model(batch)
        params = sum(p.numel() for p in model.parameters())
        print(f"| {name} | {params:,} | {counter.get_total_flops() / 1e9:.4f} |")


if __name__ == "__main__":
    main()
