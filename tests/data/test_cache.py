import errno
import json
import logging
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tarfile
import time

import numpy as np
import pytest

from mfp.data.cache import (
    FORMAT_CHANGES,
    FORMAT_VERSION,
    CachedScenes,
    CacheError,
    build_cache,
    cache_dir,
    check_cache,
    open_cache,
)
from mfp.data.sources.synthetic import SyntheticSource


def files_bytes(path):
    return {p.name: p.read_bytes() for p in sorted(path.glob("*.npy"))}


def test_build_twice_gives_same_key_and_bytes(tmp_path, small_source):
    a = build_cache(small_source, "train", tmp_path / "a", progress=False)
    b = build_cache(small_source, "train", tmp_path / "b", num_workers=2, progress=False)
    assert a.name == b.name  # same key
    assert files_bytes(a) == files_bytes(b)  # workers do not change the bytes
    manifest = json.loads((a / "manifest.json").read_text())
    assert manifest["num_scenes"] == 300 and manifest["has_future"]


def test_cached_scenes_equal_the_source_scenes(tmp_path, small_source):
    ds = CachedScenes(build_cache(small_source, "val", tmp_path, progress=False))
    direct = [s for u in small_source.work_units("val") for s in small_source.load_unit("val", u)]
    assert len(ds) == len(direct)
    for i in (0, 17, len(ds) - 1):
        got, ref = ds[i], direct[i]
        assert got.scene_id == ref.scene_id and got.maneuver == ref.maneuver
        assert np.array_equal(got.hist, ref.hist) and np.array_equal(got.fut_mask, ref.fut_mask)
        assert np.allclose(got.origin, ref.origin) and got.heading == ref.heading


def test_changed_config_gives_new_key(tmp_path, small_source, caplog):
    a = build_cache(small_source, "val", tmp_path, progress=False)
    other = SyntheticSource(num_scenes={"train": 300, "val": 64, "test": 64}, seed=7, chunk_size=128,
                            outlier_rate=0.05)
    with caplog.at_level(logging.INFO, logger="mfp.data.cache"):
        b = build_cache(other, "val", tmp_path, progress=False)
    assert a != b and check_cache(a) is None and check_cache(b) is None
    assert "config or inputs changed" in caplog.text


@pytest.mark.parametrize("damage", ["truncate", "flip", "manifest"])
def test_damaged_cache_is_detected_and_rebuilt(tmp_path, small_source, caplog, damage):
    path = build_cache(small_source, "val", tmp_path, progress=False)
    good = files_bytes(path)
    target = path / "hist.npy"
    if damage == "truncate":
        target.write_bytes(target.read_bytes()[:-100])
    elif damage == "flip":
        raw = bytearray(target.read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        target.write_bytes(bytes(raw))
    else:
        (path / "manifest.json").write_text("{not json")
    assert check_cache(path) is not None
    with caplog.at_level(logging.WARNING, logger="mfp.data.cache"):
        again = build_cache(small_source, "val", tmp_path, progress=False)
    assert "rebuilding" in caplog.text
    assert files_bytes(again) == good


def test_truncated_cache_refuses_to_open(tmp_path, small_source):
    path = build_cache(small_source, "val", tmp_path, progress=False)
    (path / "fut.npy").write_bytes((path / "fut.npy").read_bytes()[:1000])
    with pytest.raises(CacheError, match="fut.npy"):
        CachedScenes(path)


class ExplodingSource(SyntheticSource):
    """Fails on its second work unit, like a worker hitting a bad file or being killed."""

    def load_unit(self, split, unit):
        if unit == 1:
            raise RuntimeError("worker died")
        return super().load_unit(split, unit)


@pytest.mark.parametrize("workers", [0, 2])
def test_interrupted_build_leaves_nothing_loadable_and_rerun_reuses_shards(tmp_path, workers, caplog):
    kw = dict(num_scenes={"train": 512}, seed=3, chunk_size=128)
    bad = ExplodingSource(**kw)
    with pytest.raises(CacheError, match="unit 1: RuntimeError: worker died"):
        build_cache(bad, "train", tmp_path, num_workers=workers, progress=False)
    final, _ = cache_dir(tmp_path, bad, "train")
    assert not final.exists()
    with pytest.raises(CacheError):
        open_cache(bad, "train", tmp_path)
    # damage one finished shard: the rerun must notice and redo it
    work = tmp_path / (".build-" + final.name)
    shards = sorted(work.glob("shard-*.npz"))
    if shards:
        shards[0].write_bytes(shards[0].read_bytes()[:200])
    # the same config without the failure finishes, reusing what was done, with identical bytes
    good = SyntheticSource(**kw)
    with caplog.at_level(logging.INFO, logger="mfp.data.cache"):
        path = build_cache(good, "train", tmp_path, num_workers=workers, progress=False)
    assert "reusing" in caplog.text
    fresh = build_cache(good, "train", tmp_path / "fresh", progress=False)
    assert files_bytes(path) == files_bytes(fresh)
    assert not any(p.name.startswith(".build-") for p in tmp_path.iterdir())


def test_getitems_batch_matches_collate_of_items(tmp_path, small_source):
    from mfp.data.batch import collate_scenes

    ds = CachedScenes(build_cache(small_source, "train", tmp_path, progress=False))
    idx = [5, 0, 299, 42]
    fast = ds.__getitems__(idx)
    slow = collate_scenes([ds[i] for i in idx])
    for name in ("hist", "hist_mask", "agent_mask", "agent_type", "fut", "fut_mask", "origin",
                 "heading", "maneuver"):
        assert (getattr(fast, name) == getattr(slow, name)).all(), name
    assert fast.scene_id == slow.scene_id


def _open_in_child(path, queue):
    import pickle

    ds = pickle.loads(pickle.dumps(CachedScenes(path)))
    queue.put(ds[3].scene_id)


def test_pickled_dataset_reopens_instead_of_copying(tmp_path, small_source):
    import pickle

    path = build_cache(small_source, "val", tmp_path, progress=False)
    blob = pickle.dumps(CachedScenes(path))
    assert len(blob) < 20_000  # the arrays are not in the pickle
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_open_in_child, args=(path, q))
    p.start()
    p.join(60)
    assert q.get(timeout=5) == CachedScenes(path)[3].scene_id


class OomKilledSource(SyntheticSource):
    """Its worker for unit 2 dies by SIGKILL, as under the out-of-memory killer."""

    def load_unit(self, split, unit):
        if unit == 2:
            os.kill(os.getpid(), signal.SIGKILL)
        return super().load_unit(split, unit)


def test_a_killed_worker_fails_the_build_at_once_naming_its_unit(tmp_path, deadline, caplog):
    kw = dict(num_scenes={"train": 512}, seed=3, chunk_size=64)
    started = time.monotonic()
    with deadline(60), pytest.raises(CacheError, match=r"worker was killed by SIGKILL \(the "
                                     r"out-of-memory killer.*while building unit 2\b"):
        build_cache(OomKilledSource(**kw), "train", tmp_path, num_workers=2, progress=False)
    assert time.monotonic() - started < 30
    with caplog.at_level(logging.INFO, logger="mfp.data.cache"):
        path = build_cache(SyntheticSource(**kw), "train", tmp_path, num_workers=2, progress=False)
    assert "reusing" in caplog.text  # the units finished before the death are kept
    assert files_bytes(path) == files_bytes(build_cache(SyntheticSource(**kw), "train",
                                                        tmp_path / "fresh", progress=False))


def test_a_full_disk_is_a_clear_error_before_any_array_is_written(tmp_path, small_source,
                                                                  monkeypatch):
    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "posix_fallocate", full)
    with pytest.raises(CacheError, match=rf"not enough space in {tmp_path} to build the cache: it "
                       r"needs [\d,]+ bytes .*data.cache_dir"):
        build_cache(small_source, "val", tmp_path, progress=False)
    assert not list(tmp_path.glob("*.tmp-*"))  # the half-made cache gave its space back
    monkeypatch.undo()
    final, _ = cache_dir(tmp_path, small_source, "val")
    assert build_cache(small_source, "val", tmp_path, progress=False) == final


def test_every_byte_of_the_cache_is_reserved_before_it_is_written(tmp_path, small_source,
                                                                  monkeypatch):
    real, reserved = os.posix_fallocate, {}

    def recording(fd, offset, length):
        reserved[os.readlink(f"/proc/self/fd/{fd}").rsplit("/", 1)[1]] = (os.fstat(fd).st_blocks,
                                                                          offset, length)
        real(fd, offset, length)

    monkeypatch.setattr(os, "posix_fallocate", recording)
    path = build_cache(small_source, "train", tmp_path, progress=False)
    sizes = {p.name: p.stat().st_size for p in path.glob("*.npy")}
    assert {name: (off, n) for name, (_, off, n) in reserved.items()} == {
        name: (0, size) for name, size in sizes.items()}
    # no data was written before the reservation: the files were sparse, with blocks for the
    # header and the last byte only
    assert all(blocks * 512 <= 2 * 4096 for blocks, _, _ in reserved.values())


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_temporaries_of_dead_processes_are_removed_under_the_lock(tmp_path, small_source):
    final, _ = cache_dir(tmp_path, small_source, "val")
    dead, alive = dead_pid(), os.getppid()
    (final.parent / f"{final.name}.tmp-{dead}").mkdir(parents=True)  # a killed assembly
    (final.parent / f"{final.name}.tmp-{dead}" / "hist.npy").write_bytes(b"half")
    (final.parent / f"{final.name}.tmp-{alive}").mkdir()  # a live process's: not ours to take
    work = final.with_name(".build-" + final.name)
    work.mkdir()
    (work / f"shard-000000.npz.tmp-{dead}").write_bytes(b"half a shard")
    build_cache(small_source, "val", tmp_path, progress=False)
    assert not (final.parent / f"{final.name}.tmp-{dead}").exists() and not work.exists()
    assert (final.parent / f"{final.name}.tmp-{alive}").exists()


def test_a_killed_unpack_leaves_no_folder_behind(tmp_path):
    from mfp.data.sources._inputs import unpack_once

    tree = tmp_path / "tree"
    (tree / "d").mkdir(parents=True)
    (tree / "d" / "1.csv").write_text("x\n")
    archive = tmp_path / "set.tar"
    with tarfile.open(archive, "w") as tar:
        tar.add(tree / "d", arcname="d")
    st = archive.stat()
    leftover = tmp_path / "ex" / f"set-{st.st_size}-{st.st_mtime_ns}.tmp-{dead_pid()}"
    (leftover / "d").mkdir(parents=True)
    out = unpack_once(archive, tmp_path / "ex", "data.source.extract_dir")
    assert (out / "d" / "1.csv").read_text() == "x\n"
    assert not leftover.exists() and not list((tmp_path / "ex").glob("*.tmp-*"))


def test_caches_of_an_older_format_are_replaced_with_a_log_line_saying_why(tmp_path, small_source,
                                                                          caplog):
    old = tmp_path / f"{small_source.name}-val-{'0' * 16}"
    old.mkdir()
    (old / "manifest.json").write_text(json.dumps({"format_version": FORMAT_VERSION - 1}))
    with caplog.at_level(logging.INFO, logger="mfp.data.cache"):
        build_cache(small_source, "val", tmp_path, progress=False)
    assert f"{old.name} were built by an older cache format" in caplog.text
    assert FORMAT_CHANGES[FORMAT_VERSION] in caplog.text
