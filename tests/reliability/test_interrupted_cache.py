"""A cache build killed with SIGKILL at a random point leaves nothing loadable; the rerun reuses
the finished shards (does not redo them) and is byte-identical to a clean build. A rerun that
cuts the inputs into other work units reuses none of them; an interrupted build leaves no
preprocessing worker behind."""

from __future__ import annotations

import signal
import textwrap
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from mfp.data.cache import (
    CacheError,
    build_cache,
    cache_dir,
    check_cache,
    open_cache,
)
from mfp.data.locks import file_lock
from mfp.data.sources.synthetic import SyntheticSource

from .conftest import kill_when, spawn

KW = dict(num_scenes={"train": 1200}, seed=5, chunk_size=40)  # 30 work units

BUILD = textwrap.dedent("""
    import sys, time
    from mfp.data.cache import build_cache
    from mfp.data.sources.synthetic import SyntheticSource

    slow = SyntheticSource.load_unit
    def load_unit(self, split, unit):  # slow enough to be killed in the middle
        time.sleep(0.03)
        return slow(self, split, unit)
    SyntheticSource.load_unit = load_unit
    open(sys.argv[2], "w").close()  # imports done: the build starts now
    build_cache(SyntheticSource(**{kw}), "train", sys.argv[1], num_workers=int(sys.argv[3]),
                progress=False)
""")


class CountingSource(SyntheticSource):
    """Records the work units it is asked to load (in this process)."""

    loaded: list[int] = []

    def load_unit(self, split, unit):
        CountingSource.loaded.append(unit)
        return super().load_unit(split, unit)


def files_bytes(path: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(path.glob("*.npy"))}


def kill_build(tmp_path: Path, root: Path, workers: int, delay: float) -> bool:
    script = tmp_path / "build.py"
    script.write_text(BUILD.format(kw=repr(KW)))
    started = tmp_path / f"started-{delay}"
    proc = spawn([str(script), str(root), str(started), str(workers)], tmp_path)
    return kill_when(proc, started.exists, delay)


def check_killed_build_then_rerun(tmp_path, reference, root, workers, delay):
    killed = kill_build(tmp_path, root, workers, delay)
    source = CountingSource(**KW)
    final, key = cache_dir(root, source, "train")
    if killed and check_cache(final, key) is not None:  # nothing loadable was left behind
        with pytest.raises(CacheError):
            open_cache(source, "train", root)
        assert not final.exists()
    elif killed:  # killed after the cache was renamed into place: it is whole and exact
        assert files_bytes(final) == files_bytes(reference)
    work = root / (".build-" + final.name)
    # the killed builder's workers die with it (they hold its lock until then): count the shards
    # once the lock is free
    with file_lock(final.with_name(final.name + ".lock")):
        done = {int(p.name[6:12]) for p in work.glob("shard-*.npz")} if work.exists() else set()
    complete = check_cache(final, key) is None
    CountingSource.loaded = []
    path = build_cache(source, "train", root, num_workers=0, progress=False)
    assert files_bytes(path) == files_bytes(reference), f"rerun after a kill at {delay:.2f}s differs"
    redone = set(CountingSource.loaded)
    assert not (redone & done), f"finished shards {sorted(redone & done)} were built again"
    assert redone | done == set(range(30)) or (complete and not redone)
    assert not work.exists() and not list(root.glob("*.tmp-*"))
    return killed, len(done)


@pytest.mark.parametrize("workers", [0, 2])
def test_killed_cache_build_resumes_byte_identically(tmp_path, fault_rng, workers):
    reference = build_cache(SyntheticSource(**KW), "train", tmp_path / "clean", progress=False)
    outcomes = []
    for i in range(1):
        delay = fault_rng.uniform(0.05, 0.8)
        outcomes.append(check_killed_build_then_rerun(tmp_path, reference, tmp_path / f"k{i}",
                                                      workers, delay))
    assert any(killed for killed, _ in outcomes), "no build was killed before it finished"


@pytest.mark.slow
def test_many_random_kills_of_a_cache_build(tmp_path, fault_rng):
    reference = build_cache(SyntheticSource(**KW), "train", tmp_path / "clean", progress=False)
    root = tmp_path / "same-root"  # one root: kills pile up on each other's leftovers
    for _ in range(8):
        delay = fault_rng.uniform(0.0, 1.2)
        if kill_build(tmp_path, root, fault_rng.choice([0, 2]), delay):
            final, key = cache_dir(root, SyntheticSource(**KW), "train")
            assert check_cache(final, key) is not None or files_bytes(final) == files_bytes(reference)
    check_killed_build_then_rerun(tmp_path, reference, root, 2, fault_rng.uniform(0.0, 1.0))


SLOW_AV1_BUILD = textwrap.dedent("""
    import sys, time
    from mfp.data.cache import build_cache
    from mfp.data.sources.argoverse import ArgoverseSource

    load = ArgoverseSource.load_unit
    def load_unit(self, split, unit):  # the second unit takes long enough to be killed in
        if unit[1][0] != "2645.csv":
            time.sleep(30)
        return load(self, split, unit)
    ArgoverseSource.load_unit = load_unit
    build_cache(ArgoverseSource(root=sys.argv[1], splits={"train": "train/data"},
                                files_per_unit=int(sys.argv[3])), "train", sys.argv[2], progress=False)
""")


def test_a_build_killed_at_two_files_per_unit_rerun_at_three_has_every_scene_once(tmp_path):
    from data.conftest import av1_csv_folder

    from mfp.data.cache import CachedScenes
    from mfp.data.sources.argoverse import ArgoverseSource

    root, cache = av1_csv_folder(tmp_path / "av1"), tmp_path / "cache"
    script = tmp_path / "build.py"
    script.write_text(SLOW_AV1_BUILD)
    killed_at_2 = ArgoverseSource(root=root, splits={"train": "train/data"}, files_per_unit=2)
    final, _ = cache_dir(cache, killed_at_2, "train")
    first_shard = cache / f".build-{final.name}" / "shard-000000.npz"
    proc = spawn([str(script), str(root), str(cache), "2"], tmp_path)
    assert kill_when(proc, first_shard.exists, 0.0), "the build ended before it was killed"
    rerun = ArgoverseSource(root=root, splits={"train": "train/data"}, files_per_unit=3)
    path = build_cache(rerun, "train", cache, progress=False)
    ids = sorted(CachedScenes(path).arrays["scene_id"].astype(str))
    assert ids == ["2645", "3700", "3828", "3861", "4791", "9999"]  # all six, each once
    clean = build_cache(rerun, "train", tmp_path / "clean", progress=False)
    assert files_bytes(path) == files_bytes(clean)
    assert np.array_equal(np.load(path / "hist.npy"), np.load(clean / "hist.npy"))


INTERRUPTIBLE_BUILD = textwrap.dedent("""
    import os, sys, time
    from mfp.data.cache import build_cache
    from mfp.data.sources.synthetic import SyntheticSource

    slow = SyntheticSource.load_unit
    def load_unit(self, split, unit):
        open(os.path.join(sys.argv[2], f"worker-{os.getpid()}"), "w").close()
        time.sleep(2)
        return slow(self, split, unit)
    SyntheticSource.load_unit = load_unit
    build_cache(SyntheticSource(num_scenes={"train": 400}, seed=1, chunk_size=20), "train",
                sys.argv[1], num_workers=2, progress=False)
""")


def gone(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL],
                         ids=lambda s: s.name)
def test_no_preprocessing_worker_survives_an_interrupted_build(tmp_path, sig):
    script = tmp_path / "build.py"
    script.write_text(INTERRUPTIBLE_BUILD)
    marks = tmp_path / "marks"
    marks.mkdir()
    proc = spawn([str(script), str(tmp_path / "cache"), str(marks)], tmp_path)
    deadline = time.monotonic() + 120
    while len(list(marks.iterdir())) < 2:  # both workers are inside a unit
        assert proc.poll() is None and time.monotonic() < deadline, "the build never started"
        time.sleep(0.02)
    workers = [int(p.name.split("-")[1]) for p in marks.iterdir()]
    assert all(psutil.Process(w).ppid() == proc.pid for w in workers)
    proc.send_signal(sig)
    proc.wait(timeout=30)
    end = time.monotonic() + 10
    while not all(gone(w) for w in workers) and time.monotonic() < end:
        time.sleep(0.05)
    assert all(gone(w) for w in workers), f"workers {workers} outlived the build ({sig.name})"
