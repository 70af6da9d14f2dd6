"""Caches of real input files: keyed by content identity (a copied, moved or re-extracted data
set reuses them), shards reused only for the same work units, and the on_error=skip policy
bounded by max_skip_fraction, with reader failures other than bad content named per file."""

from __future__ import annotations

import json
import logging
import os
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest

from mfp.data.cache import CachedScenes, CacheError, build_cache, cache_dir
from mfp.data.sources import argoverse as av1
from mfp.data.sources._inputs import SkipLimitError
from mfp.data.sources.argoverse import ArgoverseSource
from mfp.data.sources.av2 import Av2Source
from mfp.data.sources.ethucy import EthUcySource

SPLITS = {"train": "train/data"}
IDS = ["2645", "3700", "3828", "3861", "4791", "9999"]


@pytest.fixture
def parses(monkeypatch):
    """The files the Argoverse reader parses in this process (and in forked workers' copies)."""
    calls: list[str] = []
    real = av1.read_sequence
    monkeypatch.setattr(av1, "read_sequence", lambda p: calls.append(str(p)) or real(p))
    return calls


def scene_ids(path) -> list[str]:
    return list(CachedScenes(path).arrays["scene_id"].astype(str))


def test_a_copied_moved_or_fresh_copy_of_the_data_reuses_its_cache(tmp_path, av1_root, parses):
    cache = tmp_path / "cache"
    built = build_cache(ArgoverseSource(root=av1_root, splits=SPLITS), "train", cache, progress=False)
    assert sorted(scene_ids(built)) == IDS and len(parses) == 6
    copy_a = shutil.copytree(av1_root, tmp_path / "mnt" / "copy")  # cp -a: same mtimes
    fresh = tmp_path / "fresh"  # a fresh extraction: same bytes, new mtimes
    for f in (av1_root / "train" / "data").glob("*.csv"):
        (fresh / "train" / "data").mkdir(parents=True, exist_ok=True)
        (fresh / "train" / "data" / f.name).write_bytes(f.read_bytes())
    moved = tmp_path / "moved"
    os.rename(shutil.copytree(av1_root, tmp_path / "tmp-move"), moved)
    parses.clear()
    for root in (copy_a, fresh, moved):
        again = build_cache(ArgoverseSource(root=root, splits=SPLITS), "train", cache, progress=False)
        assert again == built
    assert parses == []  # reused: nothing parsed
    assert ArgoverseSource(root=fresh, splits=SPLITS).fingerprint("train") == \
        ArgoverseSource(root=av1_root, splits=SPLITS).fingerprint("train")


def test_an_edit_that_keeps_size_and_mtime_changes_the_key(av1_root):
    path = av1_root / "train" / "data" / "3700.csv"
    before, _ = cache_dir("/c", ArgoverseSource(root=av1_root, splits=SPLITS), "train")
    st = path.stat()
    raw = bytearray(path.read_bytes())
    at = raw.index(b".", raw.index(b"\n")) + 1  # a decimal digit of the first data row
    raw[at] = ord("1") if raw[at] != ord("1") else ord("2")
    path.write_bytes(bytes(raw))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert path.stat().st_size == st.st_size and path.stat().st_mtime_ns == st.st_mtime_ns
    after, _ = cache_dir("/c", ArgoverseSource(root=av1_root, splits=SPLITS), "train")
    assert after != before


def test_files_per_unit_is_part_of_the_key(av1_root):
    keys = {cache_dir("/c", ArgoverseSource(root=av1_root, splits=SPLITS, files_per_unit=n), "train")[1]
            for n in (2, 3)}
    assert len(keys) == 2


def test_a_re_extracted_archive_reuses_the_cache(tmp_path, av1_root, parses, caplog):
    archive = tmp_path / "av1.tar.xz"
    with tarfile.open(archive, "w:xz") as tar:
        tar.add(av1_root, arcname="argoverse1")
    kw = dict(root=str(archive), splits={"train": "argoverse1/train/data"},
              extract_dir=str(tmp_path / "extracted"))
    built = build_cache(ArgoverseSource(**kw), "train", tmp_path / "cache", progress=False)
    st = archive.stat()
    os.utime(archive, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a fresh copy of the archive
    parses.clear()
    with caplog.at_level(logging.INFO):
        again = build_cache(ArgoverseSource(**kw), "train", tmp_path / "cache", progress=False)
    assert again == built and parses == []
    assert "unpacking" in caplog.text  # unpacked once more, but no cache was rebuilt
    assert len(list((tmp_path / "extracted").glob("av1-*[0-9]"))) == 2


def test_av2_and_ethucy_fingerprints_survive_a_copy(tmp_path, shared):
    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "av2"
    av2 = shutil.copytree(fixture, tmp_path / "av2")
    assert Av2Source(root=av2, splits={"val": "val"}).fingerprint("val") == \
        Av2Source(root=fixture, splits={"val": "val"}).fingerprint("val")
    eth = shared("eth_ucy_sgan_splits")
    copy = shutil.copytree(eth / "eth", tmp_path / "ethucy" / "eth")
    for split in ("train", "test"):
        assert EthUcySource(root=copy.parent).fingerprint(split) == EthUcySource(root=eth).fingerprint(split)


class ForgetfulKeySource(ArgoverseSource):
    """A source whose key leaves out how its inputs are cut into work units."""

    fail_after_first_unit = False

    def fingerprint(self, split):
        return {k: v for k, v in super().fingerprint(split).items() if k != "files_per_unit"}

    def load_unit(self, split, unit):
        if self.fail_after_first_unit and unit[1][0] != "2645.csv":
            raise RuntimeError("interrupted")
        return super().load_unit(split, unit)


def test_shards_of_another_unit_list_are_discarded_even_under_the_same_key(tmp_path, av1_root,
                                                                            caplog):
    cache = tmp_path / "cache"
    first = ForgetfulKeySource(root=av1_root, splits=SPLITS, files_per_unit=2)
    first.fail_after_first_unit = True
    with pytest.raises(CacheError, match="interrupted"):
        build_cache(first, "train", cache, progress=False)
    second = ForgetfulKeySource(root=av1_root, splits=SPLITS, files_per_unit=3)
    assert cache_dir(cache, first, "train") == cache_dir(cache, second, "train")
    with caplog.at_level(logging.WARNING, logger="mfp.data.cache"):
        path = build_cache(second, "train", cache, progress=False)
    assert "discarding 1 shards" in caplog.text and "another list of work units" in caplog.text
    ids = scene_ids(path)
    assert sorted(ids) == IDS and len(set(ids)) == len(ids)  # every scene exactly once
    clean = build_cache(ArgoverseSource(root=av1_root, splits=SPLITS), "train", tmp_path / "clean",
                        progress=False)
    for name in ("hist", "fut", "origin"):
        assert np.array_equal(np.load(path / f"{name}.npy"), np.load(clean / f"{name}.npy")), name


def break_file(path):
    path.write_text(path.read_text().replace(",AGENT,", ",BOGUS,", 1))


def test_more_skipped_files_than_max_skip_fraction_allow_fail_naming_count_and_reasons(
        tmp_path, av1_root):
    break_file(av1_root / "train" / "data" / "3828.csv")
    kw = dict(root=av1_root, splits=SPLITS, on_error="skip", skip_report_dir=tmp_path / "skipped")
    with pytest.raises(SkipLimitError, match=r"1 of 6 inputs \(16.7 %\) were skipped.*"
                       r"max_skip_fraction=0.05.*train/data/3828.csv: line \d+: field 'OBJECT_TYPE'"):
        build_cache(ArgoverseSource(**kw), "train", tmp_path / "cache", progress=False)
    # the cache itself is whole: allowing more skipping reuses it without parsing again
    path = build_cache(ArgoverseSource(**kw, max_skip_fraction=0.2), "train", tmp_path / "cache",
                       progress=False)
    manifest = json.loads((path / "manifest.json").read_text())
    assert manifest["skipped"]["count"] == 1 and manifest["skipped"]["inputs"] == 6
    assert manifest["num_scenes"] == 5
    with pytest.raises(SkipLimitError):  # and a reused cache is held to the limit too
        build_cache(ArgoverseSource(**kw), "train", tmp_path / "cache", progress=False)
    with pytest.raises(ValueError, match="max_skip_fraction=1.5 must be within 0..1"):
        ArgoverseSource(**kw, max_skip_fraction=1.5)
    with pytest.raises(ValueError, match="on_error=skip needs data.source.skip_report_dir"):
        ArgoverseSource(**{**kw, "skip_report_dir": None}).work_units("train")


def huge_file_reader(real):
    def read(path):
        if str(path).endswith("3861.csv"):
            raise MemoryError("cannot allocate 96 GiB")
        return real(path)
    return read


@pytest.mark.parametrize("workers", [0, 2])
def test_a_memory_error_is_that_files_error_or_a_counted_skip(tmp_path, av1_root, monkeypatch,
                                                              workers, deadline):
    monkeypatch.setattr(av1, "read_sequence", huge_file_reader(av1.read_sequence))
    kw = dict(root=av1_root, splits=SPLITS, files_per_unit=2)
    with deadline(60), pytest.raises(CacheError, match=r"3861.csv: could not be read \(MemoryError: "
                                     r"cannot allocate 96 GiB\).*data.preprocess_workers"):
        build_cache(ArgoverseSource(**kw), "train", tmp_path / "cache", num_workers=workers,
                    progress=False)
    with deadline(60):
        path = build_cache(ArgoverseSource(**kw, on_error="skip", max_skip_fraction=0.2,
                                           skip_report_dir=tmp_path / "skipped"), "train",
                           tmp_path / "cache", num_workers=workers, progress=False)
    skipped = json.loads((path / "manifest.json").read_text())["skipped"]
    assert skipped["count"] == 1 and "MemoryError" in skipped["files"][0]["reason"]
    assert sorted(scene_ids(path)) == sorted(set(IDS) - {"3861"})


def test_the_argoverse_config_caps_skipping_in_prepare_data(tmp_path, av1_root, deadline):
    import hydra
    from omegaconf import OmegaConf

    conf = Path(__file__).resolve().parents[2] / "conf" / "data" / "argoverse.yaml"
    break_file(av1_root / "train" / "data" / "4791.csv")
    cfg = OmegaConf.merge(
        {"paths": {"cache_dir": str(tmp_path / "cache")}, "seed": 0},
        {"data": OmegaConf.load(conf)},
        {"data": {"root": str(av1_root), "preprocess_workers": 2,
                  "source": {"on_error": "skip", "splits": {"train": "train/data"},
                             "files_per_unit": 2}}})
    dm = hydra.utils.instantiate(cfg.data, progress=False, _recursive_=True)
    assert dm.source.max_skip_fraction == 0.05
    with deadline(60), pytest.raises(SkipLimitError, match=r"1 of 6 inputs .*train/data/4791.csv"):
        dm.prepare_data()
    assert (tmp_path / "cache" / "skipped").is_dir()  # the config's report folder lists it
