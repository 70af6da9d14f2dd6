"""What one forward costs besides its time: FLOPs, operator calls, the bf16 effect, training.

- `forward_flops`: matmul / attention FLOPs from `torch.utils.flop_counter.FlopCounterMode`
  (element-wise work is not counted), for GFLOP/s and the fraction of the CPU's fp32 peak.
- `operator_calls`: operators dispatched per forward, from `torch.profiler`. At small batches
  the forward is bound by these launches (each costs microseconds of dispatch whatever its
  size), not by arithmetic, so the count is the number to bring down there. `top_level` counts
  the operators called from Python (an `aten::linear` once, not again for the `aten::addmm`
  it runs inside), `nested` every dispatcher call.
- `bf16_effect`: minADE / minFDE (Argoverse convention, K = all modes) of fp32 and of CPU bf16
  autocast predictions on every scene with a future, and their largest trajectory difference.
- `train_throughput`: forward + backward (+ zero_grad) per batch with the training loss.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence

import torch
from torch import nn
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from mfp.bench.timing import Runner, latency_stats
from mfp.data.batch import Scene, SceneBatch, collate_scenes
from mfp.losses import TrajectoryLoss
from mfp.metrics.functional import min_ade, min_fde
from mfp.model.fused import set_fused
from mfp.model.native import set_native


def forward_flops(net: nn.Module, batch: SceneBatch) -> int:
    """Matmul / attention FLOPs of one forward. Counted on the plain Linear path and the
    composed score map: the flop counter knows aten ops only, not the fused oneDNN call
    (mfp.model.fused) or the fused attention kernel (mfp.model.native), which compute the same
    matmuls."""
    counter = FlopCounterMode(display=False)
    previous, previous_native = set_fused(False), set_native(False)
    try:
        with torch.inference_mode(), counter:
            net(batch)
    finally:
        set_fused(previous)
        set_native(previous_native)
    return int(counter.get_total_flops())


def _is_operator(event) -> bool:
    # dispatcher operators are namespaced (aten::, mkldnn::, quantized::); profiler ranges of
    # torch.compile or record_function carry plain names
    return "::" in event.name


def _inside_operator(event) -> bool:
    parent = event.cpu_parent
    while parent is not None:
        if _is_operator(parent):
            return True
        parent = parent.cpu_parent
    return False


def operator_calls(runner: Runner, batch: SceneBatch, most_called: int = 8) -> dict:
    """Operators dispatched by one call of `runner` on `batch` (after one unprofiled call, so
    lazy initialisation is not counted): `top_level`, `nested` and the `most_called` names."""
    with torch.inference_mode():
        runner(batch)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            runner(batch)
    ops = [e for e in prof.events() if _is_operator(e)]
    top = [e for e in ops if not _inside_operator(e)]
    return {"top_level": len(top), "nested": len(ops),
            "most_called": Counter(e.name for e in top).most_common(most_called)}


def _metrics(out: dict, batch: SceneBatch) -> dict:
    fut, valid = batch.fut[:, 0], batch.fut_mask[:, 0]
    k = out["traj"].shape[1]
    probs = out["logits"].float().softmax(-1)
    traj = out["traj"].float()
    return {f"minADE_{k}": float(min_ade(traj, fut, k, probs, best_by="fde", valid=valid)),
            f"minFDE_{k}": float(min_fde(traj, fut, k, probs, valid=valid))}


def bf16_effect(net: nn.Module, scenes: Sequence[Scene], batch_size: int = 64) -> dict:
    """minADE / minFDE of fp32 and bf16-autocast predictions on every scene with a future."""
    labelled = [s for s in scenes if s.fut is not None and s.fut_mask[0].any()]
    if not labelled:
        return {"skipped": "no scene with a future"}
    outs: dict[str, list] = {"fp32": [], "bf16": []}
    diff = 0.0
    with torch.inference_mode():
        for i in range(0, len(labelled), batch_size):
            b = collate_scenes(labelled[i:i + batch_size])
            f32 = net(b)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                b16 = net(b)
            diff = max(diff, float((f32["traj"] - b16["traj"].float()).abs().max()))
            outs["fp32"].append(f32)
            outs["bf16"].append(b16)

    def merged(name: str) -> dict:
        return {k: torch.cat([o[k].float() for o in outs[name]]) for k in ("traj", "logits")}

    whole = collate_scenes(labelled)
    res = {name: _metrics(merged(name), whole) for name in outs}
    res["scenes"] = len(labelled)
    res["max_abs_traj_diff_m"] = round(diff, 5)
    return res


def train_throughput(net: nn.Module, batch: SceneBatch, iters: int, dt: float,
                     warmup: int = 3) -> dict:
    """Latency stats of one training step: zero_grad, forward, the training loss where the
    batch has futures (`dt`: seconds per future step, for its velocity term; a squared-output
    stand-in otherwise), backward."""
    loss_fn = TrajectoryLoss(dt=dt)
    was_training = net.training
    net.train()

    def step() -> None:
        net.zero_grad(set_to_none=True)
        out = net(batch)
        if batch.fut is not None:
            loss = loss_fn(out, batch.fut, batch.fut_mask)["loss"]
        else:
            loss = sum(v.square().mean() for v in out.values())
        loss.backward()

    try:
        for _ in range(warmup):
            step()
        times = []
        for _ in range(iters):
            t0 = time.perf_counter()
            step()
            times.append(time.perf_counter() - t0)
    finally:
        net.train(was_training)
    return latency_stats(times, batch.batch_size)
