"""The eager network side by side with an earlier revision of `mfp/model`: operators per forward,
inference latency and training steps, in one process.

    python benchmarks/forward_ops.py                          # synthetic scenes, 17 agents
    python benchmarks/forward_ops.py --argoverse ../shared/data/argoverse1_dev/argoverse1_dev.tar.xz
    python benchmarks/forward_ops.py --rounds 5 --threads 1 --train

The earlier revision (`--old-rev`, default 979cd74) is read
with `git show` into a temporary package, so both networks run in the same interpreter with the
same weights: the new network loads the old one's state_dict strictly (checkpoint
compatibility) and the outputs are compared before timing. Both are built with
`mfp.model.MFPNet(...)` defaults and random weights (the gates are moved off their symmetric
initialisation so every branch computes something).

Reported:
- aten operators per eager inference forward (counted below autograd with a TorchDispatchMode;
  "compute" leaves out the ops that only re-describe memory), batch 1 and 32;
- inference latency (inference_mode, eval; wall clock, or with one thread the thread's CPU
  time, `--clock cpu`, which waiting for a busy machine's cores does not inflate): after a
  warm-up, `--iters` pairs of calls per round, old and new back to back (order swapped every
  pair); per round the median of each and of the paired ratios new / old, then the median
  over rounds;
- with `--train`: one forward + backward at `--train-batch` (train mode, dropout on) the same
  way, and the bytes autograd saves for backward in one step (saved_tensors_hooks).
The machine's load (`os.getloadavg`) is printed before and after: on a shared machine only the
ratios from one run are meaningful.
"""

from __future__ import annotations

import argparse
import collections
import importlib
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mfp.data.batch import Scene, SceneBatch, collate_scenes  # noqa: E402

OLD_REV = "979cd74"
# ops that only re-describe memory (no kernel); reshape counts as a copy when it makes one
VIEW_OPS = {"view", "_unsafe_view", "unsqueeze", "squeeze", "expand", "transpose", "permute",
            "select", "slice", "t", "unbind", "as_strided", "alias", "split", "split_with_sizes",
            "chunk", "unfold", "detach", "unflatten", "movedim", "flatten", "_reshape_alias"}


def old_model(rev: str, into: Path):
    """`mfp/model` at `rev` as the importable package `mfp_model_<rev>`, with its C kernel
    sources (which it compiles on first use)."""
    name = f"mfp_model_{re.sub(r'[^0-9A-Za-z]', '_', rev)}"
    files = subprocess.run(["git", "-C", str(ROOT), "ls-tree", "--name-only", rev, "mfp/model/"],
                           check=True, capture_output=True, text=True).stdout.split()
    package = into / name
    package.mkdir(parents=True, exist_ok=True)
    for path in files:
        if not path.endswith((".py", ".c", ".h")):
            continue
        text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{path}"], check=True,
                              capture_output=True, text=True).stdout
        if path.endswith(".py"):
            text = re.sub(r"\bmfp\.model\b", name, text)
        (package / Path(path).name).write_text(text)
    sys.path.insert(0, str(into))
    return importlib.import_module(name)


def synthetic_scenes(n: int, agents: int, t_h: int = 20, t_f: int = 30, seed: int = 0) -> list:
    """Noisy constant-velocity agents; neighbours miss a few leading steps (as real data does)."""
    rng = np.random.default_rng(seed)
    scenes = []
    for i in range(n):
        start = rng.normal(scale=15.0, size=(agents, 1, 2))
        vel = rng.normal(scale=4.0, size=(agents, 1, 2))
        steps = np.arange(-t_h + 1, t_f + 1)[None, :, None] * 0.1
        xy = start + vel * steps + rng.normal(scale=0.05, size=(agents, t_h + t_f, 2))
        xy -= xy[:1, t_h - 1: t_h]
        hist = np.concatenate([xy[:, :t_h], np.broadcast_to(vel, (agents, t_h, 2))], -1)
        mask = np.ones((agents, t_h), bool)
        mask[1:, : rng.integers(0, 6)] = False
        scenes.append(Scene(hist=hist.astype(np.float32), hist_mask=mask,
                            agent_type=rng.integers(0, 5, size=agents), origin=np.zeros(2),
                            heading=0.0, scene_id=f"synthetic-{i}",
                            fut=xy[:, t_h:].astype(np.float32),
                            fut_mask=np.ones((agents, t_f), bool)).validate())
    return scenes


def argoverse_scenes(root: str, n: int, agents: int) -> list:
    """Argoverse 1 val scenes with at least `agents` agents, cut to the target and its nearest
    neighbours at the current step."""
    from mfp.data.sources.argoverse import ArgoverseSource

    src = ArgoverseSource(root=root, split_file="av1_real", unlabeled_splits=[],
                          extract_dir=os.path.join(tempfile.gettempdir(), "mfp-av1-extract"))
    out: list = []
    for unit in src.work_units("val"):
        for s in src.load_unit("val", unit):
            if s.num_agents < agents:
                continue
            dist = np.where(s.hist_mask[:, -1], np.linalg.norm(s.hist[:, -1, :2], axis=-1),
                            np.inf)
            dist[0] = -1.0
            rows = np.sort(np.argsort(dist, kind="stable")[:agents])
            out.append(Scene(hist=s.hist[rows], hist_mask=s.hist_mask[rows],
                             agent_type=s.agent_type[rows], origin=s.origin,
                             heading=s.heading, scene_id=s.scene_id, fut=s.fut[rows],
                             fut_mask=s.fut_mask[rows]))
        if len(out) >= n:
            break
    return out[:n]


class OpCounter(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.counts: collections.Counter = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.counts[func.overloadpacket.__name__] += 1
        return func(*args, **(kwargs or {}))

    def compute(self) -> int:
        return sum(v for k, v in self.counts.items() if k not in VIEW_OPS)


def count_ops(net, batch: SceneBatch) -> tuple[int, int]:
    with torch.inference_mode():
        net(batch)  # first call builds the cached packed weights
        with OpCounter() as counter:
            net(batch)
    return sum(counter.counts.values()), counter.compute()


CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time}


def side_by_side(calls: dict, rounds: int, iters: int, warmup: int, clock) -> dict:
    """{"old": fn, "new": fn} -> per round the median ms of each and the median of the paired
    ratios new / old, the two calls of a pair back to back (order swapped every call), so
    both see the same state of a busy machine."""
    for fn in calls.values():
        for _ in range(warmup):
            fn()
    out: dict = {"old": [], "new": [], "ratio": []}
    for _ in range(rounds):
        ms: dict = {"old": [], "new": []}
        for i in range(iters):
            for name in (("old", "new") if i % 2 == 0 else ("new", "old")):
                start = clock()
                calls[name]()
                ms[name].append((clock() - start) * 1e3)
        out["old"].append(statistics.median(ms["old"]))
        out["new"].append(statistics.median(ms["new"]))
        out["ratio"].append(statistics.median(n / o for n, o in zip(ms["new"], ms["old"],
                                                                  strict=True)))
    return out


def report(label: str, ms: dict) -> None:
    print(f"{label}: old {statistics.median(ms['old']):.2f} ms, new "
          f"{statistics.median(ms['new']):.2f} ms, paired new/old "
          f"{statistics.median(ms['ratio']):.3f} (rounds "
          f"{', '.join(f'{x:.3f}' for x in ms['ratio'])})")


def training_step(net, batch: SceneBatch):
    def step():
        out = net(batch)
        loss = out["traj"].abs().mean() + out["vel"].square().mean() + out["logits"].logsumexp(
            -1).mean()
        loss.backward()
        net.zero_grad(set_to_none=True)
    return step


def saved_bytes(net, batch: SceneBatch) -> int:
    total = 0

    def pack(t):
        nonlocal total
        total += t.numel() * t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = net(batch)
    (out["traj"].sum() + out["logits"].sum()).backward()
    net.zero_grad(set_to_none=True)
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--old-rev", default=OLD_REV)
    parser.add_argument("--argoverse", default=None, help="argoverse1_dev.tar.xz (or folder)")
    parser.add_argument("--agents", type=int, default=17)
    parser.add_argument("--batch-sizes", default="1,32")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--clock", choices=sorted(CLOCKS), default=None,
                        help="cpu: this thread's CPU time, which a busy machine's waits do not "
                             "inflate (1 thread only); default cpu with 1 thread, else wall")
    parser.add_argument("--train", action="store_true")
    parser.add_argument("--train-batch", type=int, default=64)
    args = parser.parse_args()

    from mfp.runtime import tune_malloc

    print(f"malloc: {tune_malloc()}")  # as the bench does: freed buffers reused, no re-faulting
    torch.set_num_threads(args.threads)
    clock_name = args.clock or ("cpu" if args.threads == 1 else "wall")
    if clock_name == "cpu" and args.threads != 1:
        parser.error("--clock cpu counts one thread's CPU time: use it with --threads 1")
    clock = CLOCKS[clock_name]
    print(f"load average at start: {os.getloadavg()}; threads {args.threads}, "
          f"{clock_name} clock")
    with tempfile.TemporaryDirectory() as tmp:
        old_pkg = old_model(args.old_rev, Path(tmp))
        new_pkg = importlib.import_module("mfp.model")
        torch.manual_seed(0)
        old = old_pkg.MFPNet()
        with torch.no_grad():  # gates and mix weights off their symmetric start
            for name, p in old.named_parameters():
                if "gate_out" in name or "mix_logits" in name:
                    p.normal_(0.0, 0.5)
        new = new_pkg.MFPNet()
        new.load_state_dict(old.state_dict(), strict=True)
        sizes = [int(s) for s in args.batch_sizes.split(",")]
        need = max(sizes + ([args.train_batch] if args.train else []))
        scenes = (argoverse_scenes(args.argoverse, need, args.agents) if args.argoverse
                  else synthetic_scenes(need, args.agents))
        print(f"{len(scenes)} {'Argoverse' if args.argoverse else 'synthetic'} scenes, "
              f"{args.agents} agents; old = mfp/model at {args.old_rev}")
        old.eval(), new.eval()
        for size in sizes:
            batch = collate_scenes(scenes[:size])
            with torch.inference_mode():
                a, b = old(batch), new(batch)
            diff = max((a[k] - b[k]).abs().max().item() for k in a)
            ops_old, ops_new = count_ops(old, batch), count_ops(new, batch)
            print(f"batch {size}: aten ops per forward old {ops_old[0]} ({ops_old[1]} compute), "
                  f"new {ops_new[0]} ({ops_new[1]} compute); max |new - old| {diff:.2e}")
        for size in sizes:
            batch = collate_scenes(scenes[:size])

            def infer(net, batch=batch):
                def call():
                    with torch.inference_mode():
                        net(batch)
                return call
            report(f"inference batch {size}", side_by_side(
                {"old": infer(old), "new": infer(new)}, args.rounds, args.iters, args.warmup, clock))
        if args.train:
            batch = collate_scenes(scenes[: args.train_batch])
            old.train(), new.train()
            print(f"saved for backward, batch {args.train_batch}: "
                  f"old {saved_bytes(old, batch) / 2**20:.1f} MiB, "
                  f"new {saved_bytes(new, batch) / 2**20:.1f} MiB")
            report(f"train step batch {args.train_batch}", side_by_side(
                {"old": training_step(old, batch), "new": training_step(new, batch)},
                args.rounds, max(3, args.iters // 6), 2, clock))
    print(f"load average at end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
