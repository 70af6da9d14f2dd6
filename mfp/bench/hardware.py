"""The machine the bench runs on: CPU model, vector width, the fp32 peak, peak memory.

The fp32 peak is physical cores x FMA units x fp32 lanes x 2 flops x clock, read from
/proc/cpuinfo: lanes 16 with avx512f, 8 with avx2 + fma, 4 otherwise. Two FMA units per core
is an assumption (true of Xeon Skylake-SP and later server cores) and is stated in the report;
the clock is the nominal `cpu MHz`, not turbo, so a turbo-boosted core can exceed "100 %".
"""

from __future__ import annotations

import os
import platform
import resource
from pathlib import Path

FMA_UNITS_PER_CORE = 2  # assumed, see the module docstring


def cpu_info() -> dict:
    """CPU model, usable physical cores, vector width, bf16 units and the fp32 peak."""
    text = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    fields: dict[str, str] = {}
    cores_seen: set[tuple[str, str]] = set()
    physical = "0"
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key, value = key.strip(), value.strip()
        if key == "physical id":
            physical = value
        elif key == "core id":
            cores_seen.add((physical, value))
        fields.setdefault(key, value)
    flags = set(fields.get("flags", "").split())
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    # hyper-threads share their core's FMA units: count cores, but no more than we may use
    cores = min(len(cores_seen) or usable or 1, usable or 1)
    lanes = 16 if "avx512f" in flags else 8 if {"avx2", "fma"} <= flags else 4
    mhz = float(fields.get("cpu MHz", 0.0) or 0.0)
    peak = cores * FMA_UNITS_PER_CORE * lanes * 2 * mhz / 1e3
    return {
        "model": fields.get("model name", platform.processor() or "unknown"),
        "physical_cores": cores,
        "fp32_lanes": lanes,
        "fma_units_per_core": FMA_UNITS_PER_CORE,
        "mhz": mhz,
        "amx_bf16": "amx_bf16" in flags,
        "avx512_bf16": "avx512_bf16" in flags,
        "fp32_peak_gflops": round(peak, 1),
        "peak_assumption": (f"{cores} cores x {FMA_UNITS_PER_CORE} FMA units (assumed) x {lanes} "
                            f"fp32 lanes x 2 flops x {mhz / 1e3:.2f} GHz (nominal cpu MHz, "
                            "no turbo)"),
    }


def peak_rss_mb() -> float:
    """The process's peak resident set so far (`ru_maxrss`, KiB on Linux), in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
