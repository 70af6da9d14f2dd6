"""Synthetic generator throughput (scenes/s on one core), both presets.

    python benchmarks/generator.py [--scenes 4096] [--repeats 3]

Runs single-threaded (one core). Reports the median over repeats of scenes per second of this
process's CPU time (robust to other load on the machine) and of wall time; validation of every
scene is included.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

from mfp.data.sources.synthetic import SyntheticConfig, SyntheticGenerator  # noqa: E402


def measure(preset: str, scenes: int, repeats: int) -> dict:
    cfg = SyntheticConfig(preset=preset, num_scenes=scenes, seed=0)
    gen = SyntheticGenerator(cfg, "train")
    gen.chunk(0)  # warm-up
    cpu, wall = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        n = 0
        for i in range(-(-scenes // cfg.chunk_size)):
            for s in gen.chunk(i):
                s.validate()
                n += 1
        wall.append(n / (time.perf_counter() - t))
        cpu.append(n / (time.process_time() - c))
    med = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
    return {"preset": preset, "scenes": scenes, "scenes_per_cpu_s": med(cpu),
            "scenes_per_wall_s": med(wall), "cpu_runs": cpu, "wall_runs": wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=4096)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    out = [measure(p, args.scenes, args.repeats) for p in ("argoverse", "nuscenes")]
    for r in out:
        print(f"{r['preset']:>10}: {r['scenes_per_cpu_s']:8.0f} scenes per CPU-second, "
              f"{r['scenes_per_wall_s']:8.0f} per wall-second (one core, median of {args.repeats})")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
