"""mfp/bench/hardware.py: the fp32 peak is what its stated assumption says."""

from __future__ import annotations

import pytest

from mfp.bench.hardware import cpu_info


def test_cpu_peak_is_cores_times_lanes_times_clock() -> None:
    info = cpu_info()
    expect = (info["physical_cores"] * info["fma_units_per_core"] * info["fp32_lanes"] * 2
              * info["mhz"] / 1e3)
    assert info["fp32_peak_gflops"] == pytest.approx(expect, abs=0.1)
    assert str(info["fp32_lanes"]) in info["peak_assumption"]
