"""Latency / throughput protocol (`task=bench`, config group `bench`): the paper's Table 3 made
measurable on the user's own hardware.

Protocol (fixed; its knobs are conf/bench/default.yaml, passed in as composed by Hydra):
- `torch.set_num_threads(threads)`, everything under `torch.inference_mode()`.
- Batches are built from real scenes of the configured data set with `collate_scenes` (padded,
  masks as in training). With `agents: N` only scenes with >= N agents are used, each cut to
  its target and N - 1 nearest neighbours at the current step, so a batch of 32 is 32 x N
  agents with no padding (`scenes`); `agents: null` takes scenes as they come.
- Per batch size: `warmup` untimed forwards, then `iters` timed forwards, each timed on its
  own; median and p90 latency, scenes/s = B / median (`timing`). Models passed in `others`
  (variants, baselines) are timed in the same loop, in `rounds` alternating rounds of
  consecutive calls per model, so machine load hits every model alike and the reported ratios
  are side by side, while no model pays for the previous one's footprint.
- Backends (`backends`): eager, torch.compile (each batch size compiles on its first call,
  reported as `compile_s`, never as latency), onnxruntime (an ONNX export run in a session),
  aoti (an AOTInductor package compiled once for every shape, its compile time reported apart);
  `bf16: true` adds eager (and compiled) runs under CPU bf16 autocast. A backend that fails is
  reported in bench.json and eager still runs.
- Per batch size and model (`probes`): forward FLOPs, achieved GFLOP/s against the CPU's fp32
  peak (`hardware`), and the operators dispatched per eager forward (torch.profiler). Peak
  memory: the process's peak resident set after each stage.
- Allocator: `mfp.run` tunes glibc malloc first (`mfp.runtime.tune_malloc`), so freed tensors
  are reused instead of page-faulted in again each forward; bench.json says which (`malloc`).
- `sweep_agents`: batch-1 latency against the number of agents per scene, plotted to
  `sweep.png` (`report`); `train: true` adds forward + backward throughput at `train_batch`;
  `bf16: true` also the minADE / minFDE of both precisions on the scenes.

`run_bench(net, scenes, cfg, out_dir, others, meta)` prints the table and writes `bench.json`.
It takes a built network and scenes; building them from a config is `mfp.tasks.bench`'s job.
"""

from mfp.bench.protocol import run_bench

__all__ = ["run_bench"]
