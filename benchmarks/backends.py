"""Eager, torch.compile and the AOTInductor package side by side in one process.

    python benchmarks/backends.py data=av1_real data.root=../shared/data/argoverse1_dev/argoverse1_dev.tar.xz
    python benchmarks/backends.py ckpt_path=path/to/last.ckpt --rounds 5 --batch-sizes 1 32
    python benchmarks/backends.py --backends eager aoti aoti:frozen --batch-sizes 1 32 64

Positional arguments are Hydra overrides of `python -m mfp.run task=bench` (network, weights and
scenes are built from them by mfp.tasks.bench, as task=bench builds them; bench.* options such
as threads, agents and the compile_* inductor options apply). `task=bench` times one backend
beside eager; this times several on the same batches (by default eager, compile and aoti): per batch size, `--rounds` rounds of
the bench's timing loop (`mfp.bench.timing.time_runners`: warm-up, then timed forwards in runs
of consecutive calls, alternating between the runners), so machine load hits every backend
alike. `--backends` picks the runners (eager is always timed, as the reference); suffixes set
bench options for that runner alone, so settings of one backend run side by side: `:frozen` /
`:unfrozen` the inductor freezing (`bench.compile_freezing`), `:autotune` the
max-autotune-no-cudagraphs mode (`bench.compile_mode`), e.g. `aoti:frozen:autotune`.
Reported per batch size and backend: the median over rounds of each round's median, and of
the per-round ratios to eager; compile times (the AOTI package once, torch.compile per batch
size) apart; the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

# runner suffixes: the bench options they set for that runner alone
VARIANTS = {"frozen": {"compile_freezing": True}, "unfrozen": {"compile_freezing": False},
            "autotune": {"compile_mode": "max-autotune-no-cudagraphs"}}


def runner_options(name: str, bench_cfg: dict) -> tuple[str, dict]:
    """`backend:suffix:...` -> (backend, the bench options with the suffixes' settings)."""
    backend, *variants = name.split(":")
    options = dict(bench_cfg)
    for variant in variants:
        if variant not in VARIANTS:
            raise SystemExit(f"--backends {name}: a suffix must be one of "
                             f"{', '.join(':' + v for v in VARIANTS)}")
        options.update(VARIANTS[variant])
    return backend, options


def main(args: argparse.Namespace) -> dict:
    import torch

    from mfp.bench.backends import first_calls, make_runner
    from mfp.bench.scenes import make_batch, scenes_with_agents
    from mfp.bench.timing import time_runners
    from mfp.build import compose_config
    from mfp.record import RunRecord
    from mfp.runtime import tune_malloc
    from mfp.tasks.bench import bench_scenes, build_for_bench

    tune_malloc()  # as every mfp.run task does
    cfg = compose_config(["task=bench", *args.overrides])
    torch.set_num_threads(int(cfg.bench.threads))
    datamodule, net = build_for_bench(cfg, Path(tempfile.gettempdir()), RunRecord(task="bench"))
    scenes = scenes_with_agents(bench_scenes(cfg, datamodule), int(cfg.bench.agents))
    bench_cfg = dict(cfg.bench)  # bench.aoti_path=... reuses a package
    out: dict = {"load_avg_start": os.getloadavg()[0], "threads": torch.get_num_threads(),
                 "agents": int(cfg.bench.agents), "backends": {}, "ms": {}, "ratio": {}}
    runners = {}
    with tempfile.TemporaryDirectory() as tmp:
        compiled = []  # torch.compile runners: each compiles per batch size, timed apart
        for name in ["eager", *(b for b in args.backends if b != "eager")]:
            backend, variant_cfg = runner_options(name, bench_cfg)
            out_dir = Path(tmp) / name.replace(":", "_")
            out_dir.mkdir()
            runners[f"model[{name}]"], facts = make_runner(net, backend, variant_cfg, scenes,
                                                           out_dir)
            out["backends"][name] = facts
            if backend == "compile":
                compiled.append(name)
        for size in args.batch_sizes:
            batch = make_batch(scenes, size)
            for name in compiled:
                entry: dict = {}
                first_calls(runners, batch, entry, out["backends"][name],
                            compiled=[(f"model[{name}]", "compile_s", "error")])
                out["backends"][name][f"compile_s[{size}]"] = entry.get("compile_s")
            rounds = [time_runners(runners, batch, args.warmup, args.iters)
                      for _ in range(args.rounds)]
            for name in runners:
                ms = [r[name]["median_ms"] for r in rounds]
                ratio = [r[name]["median_ms"] / r["model[eager]"]["median_ms"] for r in rounds]
                out["ms"][f"{size}/{name}"] = round(statistics.median(ms), 3)
                out["ratio"][f"{size}/{name}"] = round(statistics.median(ratio), 3)
    out["load_avg_end"] = os.getloadavg()[0]
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*")
    parser.add_argument("--backends", nargs="+", default=["eager", "compile", "aoti"],
                        help="runners beside eager: compile, aoti, onnxruntime, with optional "
                             "suffixes :frozen / :unfrozen (inductor freezing), :autotune")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 32])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--iters", type=int, default=50)
    t0 = time.perf_counter()
    result = main(parser.parse_args())
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result, indent=2))
