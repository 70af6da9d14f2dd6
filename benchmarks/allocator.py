"""The two eager speed-ups outside the model's maths, side by side: glibc malloc defaults against
`mfp.runtime.tune_malloc`, and `F.linear` + activation against the fused oneDNN call
(`mfp.model.fused`).

    python benchmarks/allocator.py                                  # synthetic scenes
    python benchmarks/allocator.py data=av1_real data.root=PATH --rounds 6
    python benchmarks/allocator.py +experiment=attention_dense --ckpt path/to/last.ckpt --train

Positional arguments are Hydra overrides of `python -m mfp.run` (the network and the data set's
validation scenes are built from them with mfp.build, as task=bench builds them); the flags say
what to measure.

The allocator is a process-wide setting (and glibc cannot return to its adaptive default once
tuned), so the two settings cannot share a process. Instead each round starts one child process
per setting, in alternating order, and each child times the eager forward at every batch size
with the bench's protocol (`mfp.bench.timing.time_runners`: warm-up, then timed forwards, median),
the fused and the plain Linear path round-robin in the same loop (`mfp.model.fused.set_fused`).
Reported per batch size: the median over rounds of each cell's median, and the ratios to the
plain path under glibc defaults (the code before both changes; below 1 is faster); the median
of the per-round ratios (children that ran back to back); and, per setting, page faults and
kernel CPU time per forward, which do not depend on how busy a shared machine is. With
`--train`, forward + backward of one training step at batch 64 as well
(`mfp.bench.probes.train_throughput`).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys


def child(args: argparse.Namespace) -> dict:
    # torch and mfp load in the children only: the parent just launches and summarises them
    import torch

    from mfp.bench.backends import eager_runner
    from mfp.bench.probes import train_throughput
    from mfp.bench.scenes import make_batch, scenes_with_agents
    from mfp.bench.timing import time_runners
    from mfp.build import build_datamodule, build_net, compose_config, load_weights
    from mfp.model.fused import set_fused
    from mfp.runtime import tune_malloc

    state = tune_malloc() if args.setting == "tuned" else {"tuned": False}
    torch.set_num_threads(args.threads)
    cfg = compose_config(args.overrides)
    torch.manual_seed(int(cfg.seed))
    datamodule = build_datamodule(cfg)
    net = build_net(cfg, datamodule).eval()
    if args.ckpt:
        load_weights(net, args.ckpt)
    val = datamodule.dataset("val")
    scenes = scenes_with_agents([val[i] for i in range(min(len(val), args.num_scenes))],
                                args.agents)
    out: dict = {"setting": args.setting, "malloc": state, "ms": {}, "faults": {}, "sys_ms": {}}

    def runner(fused: bool):
        run = eager_runner(net)

        def call(batch):
            set_fused(fused)
            return run(batch)
        return call

    for size in args.batch_sizes:
        batch = make_batch(scenes, size)
        stats = time_runners({"plain": runner(False), "fused": runner(True)}, batch,
                             args.warmup, args.iters)
        for path, s in stats.items():
            out["ms"][f"{size}/{path}"] = s["median_ms"]
        # what the allocator costs, independent of the machine's speed of the moment: page
        # faults and kernel CPU time per forward (fused path)
        fused = runner(True)
        with torch.inference_mode():
            before = resource.getrusage(resource.RUSAGE_SELF)
            for _ in range(args.iters):
                fused(batch)
            after = resource.getrusage(resource.RUSAGE_SELF)
        out["faults"][str(size)] = (after.ru_minflt - before.ru_minflt) / args.iters
        out["sys_ms"][str(size)] = (after.ru_stime - before.ru_stime) * 1e3 / args.iters
    if args.train:  # training never takes the fused path (autograd records)
        train = train_throughput(net, make_batch(scenes, 64), iters=args.train_iters,
                                 dt=datamodule.timing.dt)
        out["ms"]["train64"] = train["median_ms"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("overrides", nargs="*", help="Hydra overrides of the model and data config")
    ap.add_argument("--ckpt", default=None, help="weights to time (random otherwise)")
    ap.add_argument("--num-scenes", type=int, default=512, help="validation scenes used")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--agents", type=int, default=17)
    ap.add_argument("--batch-sizes", type=lambda s: [int(x) for x in s.split(",")],
                    default=[1, 32, 64])
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--iters", type=int, default=60)
    ap.add_argument("--train", action="store_true")
    ap.add_argument("--train-iters", type=int, default=10)
    ap.add_argument("--setting", choices=["tuned", "default"], help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.setting:  # a child: one setting, JSON on stdout's last line
        print(json.dumps(child(args)))
        return
    argv = sys.argv[1:]
    results: dict[str, list[dict]] = {"tuned": [], "default": []}
    for r in range(args.rounds):
        for setting in (("tuned", "default") if r % 2 == 0 else ("default", "tuned")):
            proc = subprocess.run([sys.executable, __file__, *argv, "--setting", setting],
                                  check=True, capture_output=True, text=True)
            results[setting].append(json.loads(proc.stdout.strip().splitlines()[-1]))
            print(f"round {r} {setting}: {results[setting][-1]['ms']}", flush=True)
    med = {s: {k: statistics.median(x["ms"][k] for x in runs) for k in runs[0]["ms"]}
           for s, runs in results.items()}
    # per-round ratios pair the two children that ran back to back, so slow drifts of a
    # shared machine cancel; their median is the figure to quote
    paired = {k: statistics.median(t["ms"][k] / d["ms"][k]
                                   for t, d in zip(results["tuned"], results["default"]))
              for k in results["tuned"][0]["ms"]}
    print(f"\nmedian over {args.rounds} rounds, ms (x: ratio to plain Linear under glibc defaults)")
    print(f"{'batch':>8} {'default+plain':>14} {'default+fused':>14} {'tuned+plain':>14} "
          f"{'tuned+fused':>14}")
    for size in [str(b) for b in args.batch_sizes]:
        base = med["default"][f"{size}/plain"]
        cells = [med[s][f"{size}/{p}"] for s in ("default", "tuned") for p in ("plain", "fused")]
        print(f"{size:>8} " + " ".join(f"{c:7.2f} {c / base:5.2f}x" for c in cells))
    if args.train:
        d, t = med["default"]["train64"], med["tuned"]["train64"]
        print(f"train64: default {d:.1f} ms, tuned {t:.1f} ms ({t / d:.2f}x)")
    def per_batch(runs: list[dict], key: str, digits: int) -> str:
        return ", ".join(f"b{k} {statistics.median(r[key][k] for r in runs):.{digits}f}"
                         for k in runs[0][key])

    for s, runs in results.items():
        print(f"{s}: page faults / forward {per_batch(runs, 'faults', 0)}; "
              f"kernel CPU ms / forward {per_batch(runs, 'sys_ms', 1)}")
    print("median of per-round ratios tuned / default (same Linear path): "
          + ", ".join(f"{k} {v:.2f}x" for k, v in paired.items()))
    print("malloc:", results["tuned"][0]["malloc"])


if __name__ == "__main__":
    main()
