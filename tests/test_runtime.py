"""mfp.runtime.tune_malloc: after it, a repeated forward pass reuses freed memory instead of
page-faulting fresh pages in (measured in child processes: the setting is process-wide and
glibc cannot go back to its adaptive default)."""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

from mfp.runtime import malloc_state, tune_malloc

glibc_only = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc mallopt")

CHILD = r"""
import json, resource, sys, torch
from mfp.runtime import tune_malloc
state = tune_malloc() if sys.argv[1] == "tuned" else {"tuned": False}
from mfp.bench.scenes import make_batch
from mfp.data.sources.synthetic import SyntheticSource
from mfp.model import MFPNet
torch.set_num_threads(1)
torch.manual_seed(0)
net = MFPNet(dropout=0.0).eval()
batch = make_batch(SyntheticSource(num_scenes={"val": 32}).load_unit("val", 0), 32)
with torch.inference_mode():
    for _ in range(3):
        net(batch)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        net(batch)
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 5
print(json.dumps({"state": state, "faults_per_forward": faults}))
"""


def _child(setting: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", CHILD, setting], check=True,
                          capture_output=True, text=True, timeout=300)
    return json.loads(proc.stdout.strip().splitlines()[-1])


@glibc_only
def test_tuned_forward_passes_do_not_fault_pages_in() -> None:
    tuned, default = _child("tuned"), _child("default")
    assert tuned["state"]["tuned"] is True
    assert tuned["state"]["mmap_threshold"] >= 32 * 1024 * 1024
    # A steady-state forward allocates its tensors (tens of MB here) from the recycled heap. The
    # few faults left are the interpreter's own small-object arenas, which bypass malloc.
    assert tuned["faults_per_forward"] < 1000, (tuned, default)
    if default["faults_per_forward"] > 2000:  # glibc's adaptive default re-faulted the tensors
        assert tuned["faults_per_forward"] < 0.1 * default["faults_per_forward"], (tuned, default)


@glibc_only
def test_tune_malloc_is_idempotent_and_reported() -> None:
    first = tune_malloc()
    assert first["tuned"] is True and first["allocator"] == "glibc"
    assert tune_malloc() == first == malloc_state()


@glibc_only
def test_an_older_glibc_cap_falls_back_and_a_refusal_is_reported(monkeypatch) -> None:
    import mfp.runtime as runtime

    calls = []

    def capped(param: int, value: int) -> bool:  # glibc < 2.35: at most 32 MiB
        calls.append((param, value))
        return not (param == runtime.M_MMAP_THRESHOLD and value > 32 * 1024 * 1024)

    monkeypatch.setattr(runtime, "_state", {})
    monkeypatch.setattr(runtime, "_mallopt", capped)
    got = tune_malloc()
    assert got["tuned"] is True and got["mmap_threshold"] == runtime.MMAP_THRESHOLD_FALLBACK
    assert calls[0] == (runtime.M_MMAP_THRESHOLD, runtime.MMAP_THRESHOLD)

    monkeypatch.setattr(runtime, "_state", {})
    monkeypatch.setattr(runtime, "_mallopt", lambda param, value: False)
    got = tune_malloc()
    assert got["tuned"] is False and "refused" in got["reason"]
    assert runtime.malloc_state() == {"tuned": False}
