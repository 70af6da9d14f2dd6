"""Peak resident memory and wall time of whole `python -m mfp.run` jobs, side by side.

Usage: python benchmarks/peak_memory.py [--variant "NAME=OVERRIDES" ...] [--rounds 1] [COMMON ...]
  e.g. python benchmarks/peak_memory.py --variant "default=" \
         --variant "chunked=model.net.chunk_rows=1024" -- trainer.max_epochs=2

Each variant runs as its own child process (`python -m mfp.run COMMON OVERRIDES`, output in a
temporary run directory), so its peak is that process's alone: `os.wait4` returns the child's
`ru_maxrss`, the high-water mark of its resident set (what `/usr/bin/time -v` reports as
"Maximum resident set size"). Rounds alternate the variants, so drifting machine load falls
on all of them alike; the table gives the median of the rounds. With no variant, the README's
main job (`python -m mfp.run`) alone.
"""

from __future__ import annotations

import argparse
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time


def run_job(overrides: list[str]) -> tuple[float, float, int]:
    """(peak RSS in MB, wall seconds, exit status) of one `python -m mfp.run` child."""
    with tempfile.TemporaryDirectory(prefix="mfp-peak-") as out:
        cmd = [sys.executable, "-m", "mfp.run", *overrides, f"hydra.run.dir={out}/run",
               f"paths.log_dir={out}/logs"]
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        _, status, usage = os.wait4(proc.pid, 0)  # reaps the child: its own rusage, not a sum
        wall = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)  # Popen must not wait for it again
    return usage.ru_maxrss / 1024, wall, proc.returncode  # Linux reports ru_maxrss in KiB


def parse_variant(text: str) -> tuple[str, list[str]]:
    name, sep, overrides = text.partition("=")
    if not sep or not name:
        raise SystemExit(f"--variant {text!r}: write NAME=OVERRIDES (OVERRIDES may be empty)")
    return name, shlex.split(overrides)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("common", nargs="*", help="Hydra overrides of every variant")
    parser.add_argument("--variant", action="append", default=[], type=parse_variant)
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args()
    common = args.common
    variants = args.variant or [("main job", [])]
    results: dict[str, list[tuple[float, float]]] = {name: [] for name, _ in variants}
    for _ in range(args.rounds):
        for name, overrides in variants:
            peak, wall, code = run_job([*common, *overrides])
            if code != 0:
                raise SystemExit(f"variant {name!r} exited with status {code}: run "
                                 f"`python -m mfp.run {shlex.join([*common, *overrides])}` to see why")
            results[name].append((peak, wall))
            print(f"  {name}: peak RSS {peak:,.0f} MB, {wall:.0f} s", flush=True)
    print(f"\n`python -m mfp.run {shlex.join(common)}` plus each variant's overrides; "
          f"median of {args.rounds} round(s):\n")
    print("| variant | overrides | peak RSS (MB) | wall (s) |")
    print("|---|---|---|---|")
    for name, overrides in variants:
        peaks, walls = zip(*results[name], strict=True)
        print(f"| {name} | `{shlex.join(overrides) or '(none)'}` | "
              f"{statistics.median(peaks):,.0f} | {statistics.median(walls):.0f} |")


if __name__ == "__main__":
    main()
