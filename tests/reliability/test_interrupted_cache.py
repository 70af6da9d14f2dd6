"""A cache build killed with SIGKILL at a random point leaves nothing loadable; the
rerun reuses the finished shards (does not redo them) and is byte-identical to a clean build."""

from __future__ import annotations

import textwrap
from pathlib import Path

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
    # the killed builder's pool workers may still finish the unit in hand (they inherit the lock,
    # so the rerun waits for them): count the shards once they are gone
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
