"""Loader throughput and worker memory on memory-mapped caches.

    python benchmarks/loader.py                      # throughput: 10,000 cached scenes, batch 64
    python benchmarks/loader.py --memory 200000      # + worker memory on a 200,000-scene cache

Throughput iterates a shuffled 10,000-scene synthetic cache through the training DataLoader of
the default data config (mfp.build: the data module `python -m mfp.run` trains with, in the main
process, collate included) and reports the median of 5 epochs in scenes/s.

The memory check builds (once, under --cache) a large synthetic cache, then iterates a sample of
it in 2 DataLoader workers and reports, per worker, its resident set (RSS), the part of it that
is file-backed and shared (memory-mapped cache pages, reclaimable page cache) and its private
memory (USS), beside the cache's size on disk. Private memory is what each worker costs.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import torch

from mfp.build import build_datamodule, compose_config
from mfp.data.cache import CachedScenes, build_cache
from mfp.data.sources.synthetic import SyntheticSource


def throughput(cache_root: Path, scenes: int = 10_000, batch: int = 64, epochs: int = 5) -> dict:
    cfg = compose_config([f"data.source.num_scenes.train={scenes}", f"data.batch_size={batch}",
                          f"paths.cache_dir={cache_root}", "data.num_workers=0",
                          "+data.progress=false",
                          # only the training split is built and read
                          "+data.splits={val: null, test: null, predict: null}"])
    dm = build_datamodule(cfg)
    dm.prepare_data()
    dm.setup("fit")
    rates = []
    for _ in range(epochs):
        t, n = time.perf_counter(), 0
        for b in dm.train_dataloader():
            n += b.batch_size
        rates.append(n / (time.perf_counter() - t))
    rates.sort()
    return {"scenes": scenes, "batch": batch, "scenes_per_s": rates[len(rates) // 2], "runs": rates}


def _worker_memory(_):
    import psutil

    info = torch.utils.data.get_worker_info()
    mem = psutil.Process().memory_full_info()
    return {"worker": info.id if info else -1, "rss": mem.rss, "shared": mem.shared, "uss": mem.uss}


class MemoryProbe(torch.utils.data.Dataset):
    """Wraps a cache: each batch also reports the worker's memory after loading it."""

    def __init__(self, ds: CachedScenes):
        self.ds = ds

    def __len__(self):
        return len(self.ds)

    def __getitems__(self, idx):
        batch = self.ds.__getitems__(idx)
        return batch, _worker_memory(None)


def memory(cache_root: Path, scenes: int, batches: int = 400, batch: int = 64) -> dict:
    src = SyntheticSource(num_scenes={"train": scenes}, seed=0, chunk_size=1024)
    t = time.perf_counter()
    path = build_cache(src, "train", cache_root, num_workers=2, verify="size")
    build_s = time.perf_counter() - t
    ds = CachedScenes(path)
    size = sum(p.stat().st_size for p in path.glob("*.npy"))
    loader = torch.utils.data.DataLoader(MemoryProbe(ds), batch_size=batch, shuffle=True,
                                         num_workers=2, collate_fn=lambda x: x)
    peak: dict[int, dict] = {}
    for i, (_, mem) in enumerate(loader):
        w = mem["worker"]
        if w not in peak or mem["rss"] > peak[w]["rss"]:
            peak[w] = mem
        if i + 1 >= batches:
            break
    return {"scenes": scenes, "cache_bytes": size, "build_s": build_s, "batches": batches,
            "batch": batch, "workers": peak}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=None, help="cache root (default: a temp dir)")
    ap.add_argument("--memory", type=int, default=0, help="scenes in the memory-check cache")
    args = ap.parse_args()
    root = args.cache or Path(tempfile.mkdtemp(prefix="mfp-bench-"))
    torch.set_num_threads(1)
    out = {"throughput": throughput(root)}
    r = out["throughput"]
    print(f"loader: {r['scenes_per_s']:,.0f} scenes/s ({r['scenes']} scenes, batch {r['batch']}, "
          "main process, collate included; median of 5 epochs)")
    if args.memory:
        m = memory(root, args.memory)
        out["memory"] = m
        mb = 1 << 20
        print(f"cache: {m['scenes']:,} scenes, {m['cache_bytes'] / mb:,.0f} MiB on disk "
              f"(built in {m['build_s']:.0f} s with 2 workers)")
        for w, mem in sorted(m["workers"].items()):
            print(f"  worker {w}: RSS {mem['rss'] / mb:,.0f} MiB, of which file-backed/shared "
                  f"{mem['shared'] / mb:,.0f} MiB; private (USS) {mem['uss'] / mb:,.0f} MiB")
    print(json.dumps(out, default=str))
    if not args.cache:
        import shutil

        shutil.rmtree(root, ignore_errors=True)
    os.sys.stdout.flush()


if __name__ == "__main__":
    main()
