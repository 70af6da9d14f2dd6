"""Process-level settings that decide CPU speed more than any kernel: the C allocator.

PyTorch's CPU tensors come straight from `malloc`. glibc serves large requests (128 KiB at
first, growing adaptively) with a fresh `mmap`, and gives freed memory back to the kernel once
the heap top holds more than the trim threshold. Either way, the next forward pass asks for the
same buffers again and touches fresh pages: one page fault per 4 KiB on first write. For this
model that is most of what the profiler books as `aten::copy_` (the bias broadcast a Linear
writes into its new output first) and the first add into the selective gate's
`[B, L_q, L_k, H]` hidden tensor. How often that happens depends on the allocation history
(glibc adapts its thresholds to the chunks freed so far): a process that runs batch-32 forwards
in a loop may re-fault thousands of pages in every forward, and runs markedly faster once
tuned; after other batch sizes ran first it may fault none, and tuning is neutral
(`python benchmarks/allocator.py --batch-sizes 32` and `--batch-sizes 1,32,64` show both,
side by side with page-fault counts; README.md quotes the figures).

`tune_malloc()` raises glibc's mmap threshold to 256 MiB (32 MiB where an older glibc caps it)
and disables trimming, so buffers are recycled inside the heap: the steady state of a training
or inference loop then allocates without syscalls or page faults. The cost is that the process
keeps its peak heap (the resident set no longer shrinks between batches), which is what a
long-running job wants. Allocations above the threshold still use mmap. jemalloc or tcmalloc via
`LD_PRELOAD` do the same job and need no call; this is the zero-dependency version. Not glibc
(macOS, musl): a no-op that says so.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import platform

log = logging.getLogger(__name__)

# mallopt parameters of glibc's <malloc.h>
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
# 256 MiB covers the largest per-forward buffer we make at the batch sizes we run (the selective
# gate's hidden tensor is 61 MiB at eval batch 128); glibc before 2.35 caps the threshold at
# 32 MiB on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX) and refuses more, so that is the fallback
MMAP_THRESHOLD = 256 * 1024 * 1024
MMAP_THRESHOLD_FALLBACK = 32 * 1024 * 1024
TRIM_NEVER = 2**31 - 1  # mallopt takes an int; larger than any heap top we keep

_state: dict = {}


def _mallopt(param: int, value: int) -> bool:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    return libc.mallopt(param, int(value)) == 1


def tune_malloc(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_NEVER) -> dict:
    """Keep freed memory in glibc's heap for reuse (see the module docstring).

    Idempotent; returns what was done, for logs and reports:
    `{'allocator': 'glibc', 'tuned': True, 'mmap_threshold': ..., 'trim_threshold': ...}` or
    `{'allocator': ..., 'tuned': False, 'reason': ...}`.
    """
    if _state.get("tuned"):
        return dict(_state)
    libc_name, _ = platform.libc_ver()
    if platform.system() != "Linux" or libc_name != "glibc":
        return {"allocator": libc_name or platform.system(), "tuned": False,
                "reason": "mallopt tuning is glibc-only"}
    threshold = int(mmap_threshold)
    ok_mmap = _mallopt(M_MMAP_THRESHOLD, threshold)
    if not ok_mmap and threshold > MMAP_THRESHOLD_FALLBACK:  # an older glibc's cap
        threshold = MMAP_THRESHOLD_FALLBACK
        ok_mmap = _mallopt(M_MMAP_THRESHOLD, threshold)
    ok_trim = ok_mmap and _mallopt(M_TRIM_THRESHOLD, trim_threshold)
    if not (ok_mmap and ok_trim):
        return {"allocator": "glibc", "tuned": False,
                "reason": f"mallopt refused mmap_threshold={threshold} (ok={ok_mmap}) or "
                          f"trim_threshold={trim_threshold} (ok={ok_trim})"}
    _state.update(allocator="glibc", tuned=True, mmap_threshold=threshold,
                  trim_threshold=int(trim_threshold))
    log.info("glibc malloc tuned: mmap threshold %d B, trim threshold %d B (freed tensors are "
             "reused without page faults)", threshold, trim_threshold)
    return dict(_state)


def malloc_state() -> dict:
    """What `tune_malloc` did in this process (`{'tuned': False}` if it was not called)."""
    return dict(_state) if _state else {"tuned": False}
