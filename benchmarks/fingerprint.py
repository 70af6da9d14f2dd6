"""What content-identity cache keys cost: fingerprinting the 2,600 train files of av1_real.

    python benchmarks/fingerprint.py                 # ../shared/data/argoverse1_dev archive
    python benchmarks/fingerprint.py --archive PATH --extract-dir DIR

The source reads the archive as `data=av1_real` does (unpacked once into --extract-dir, outside
the timing). Each round times, in this process, side by side:
- `stat`: what a key of absolute paths, sizes and mtimes cost (one stat per file);
- `first call`: `ArgoverseSource.fingerprint("train")` with the per-process hash memo emptied,
  i.e. the first key a fresh process computes (files read from the page cache, hashed);
- `memoised`: the same call again (every later key of the process: stat and memo lookups).
Reports the medians of 7 alternating rounds, in seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from mfp.data.sources import base
from mfp.data.sources.argoverse import ArgoverseSource

REPO = Path(__file__).resolve().parents[1]
ARCHIVE = REPO.parent / "shared" / "data" / "argoverse1_dev" / "argoverse1_dev.tar.xz"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--archive", type=Path, default=ARCHIVE)
    parser.add_argument("--extract-dir", type=Path,
                        default=Path(tempfile.gettempdir()) / "mfp-bench-extracted")
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    src = ArgoverseSource(root=str(args.archive), split_file="av1_real",
                          extract_dir=str(args.extract_dir))
    files = src.split_files("train")  # unpacks once

    def stat_only():
        return [[str(p), os.stat(p).st_size, os.stat(p).st_mtime_ns] for p in files]

    def first_call():
        base._HASHES.clear()
        return src.fingerprint("train")

    def memoised():
        return src.fingerprint("train")

    timings: dict[str, list[float]] = {"stat": [], "first call": [], "memoised": []}
    for _ in range(args.rounds):
        for name, fn in (("stat", stat_only), ("first call", first_call), ("memoised", memoised)):
            started = time.perf_counter()
            fn()
            timings[name].append(time.perf_counter() - started)
    print(json.dumps({
        "files": len(files), "megabytes": round(sum(p.stat().st_size for p in files) / 1e6, 1),
        **{f"{name} s": round(statistics.median(t), 3) for name, t in timings.items()},
    }, indent=1))


if __name__ == "__main__":
    main()
