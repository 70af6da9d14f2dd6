"""Parameter count, forward FLOPs and operator calls of the configured MFPNet at both timings.

Usage: python benchmarks/model_stats.py [HYDRA OVERRIDES ...] [--agents 17] [--batch 1]

The network is built from the composed config (mfp.build, as `python -m mfp.run` builds it),
once at the Argoverse 1 timing of the default data and once with `+experiment=synthetic_nuscenes`
(nuScenes timing); overrides such as `+experiment=attention_dense` or `model.net.hidden=32` apply
to both. FLOPs are counted by `torch.utils.flop_counter.FlopCounterMode` (matmuls and attention
kernels; element-wise ops such as softmax, GELU or the gate's ReLU are not counted), operator
calls by torch.profiler (mfp.bench.probes), on a random batch in the target-centric frame: one
scene of `--agents` agents by default (about the number observed at the current step in an
Argoverse 1 scene).
"""

from __future__ import annotations

import argparse

import numpy as np

from mfp.bench.backends import eager_runner
from mfp.bench.probes import forward_flops, operator_calls
from mfp.build import build_datamodule, build_net, compose_config
from mfp.data.batch import Scene, collate_scenes

TIMINGS = {"Argoverse 1": [], "nuScenes": ["+experiment=synthetic_nuscenes"]}


def random_scene(num_agents: int, t_h: int, rng: np.random.Generator) -> Scene:
    hist = rng.normal(size=(num_agents, t_h, 4)).astype(np.float32)
    hist_mask = np.ones((num_agents, t_h), bool)
    hist_mask[1:, : t_h // 4] = False  # neighbours often enter the scene late
    return Scene(hist=hist, hist_mask=hist_mask, agent_type=rng.integers(0, 5, num_agents),
                 origin=np.zeros(2), heading=0.0, scene_id="random")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the model config")
    parser.add_argument("--agents", type=int, default=17)
    parser.add_argument("--batch", type=int, default=1)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"| timing | parameters | forward GFLOPs | operator calls "
          f"(batch {args.batch}, {args.agents} agents) |")
    print("|---|---|---|---|")
    for name, timing_overrides in TIMINGS.items():
        cfg = compose_config([*timing_overrides, *args.overrides])
        datamodule = build_datamodule(cfg)
        net = build_net(cfg, datamodule).eval()
        tm = datamodule.timing
        batch = collate_scenes([random_scene(args.agents, tm.t_hist, rng)
                                for _ in range(args.batch)])
        params = sum(p.numel() for p in net.parameters())
        ops = operator_calls(eager_runner(net), batch)["top_level"]
        label = (f"{name} ({1 / tm.dt:g} Hz: T_h={tm.t_hist}, T_f={tm.t_fut}, "
                 f"K={datamodule.num_modes})")
        print(f"| {label} | {params:,} | {forward_flops(net, batch) / 1e9:.4f} | {ops} |")


if __name__ == "__main__":
    main()
