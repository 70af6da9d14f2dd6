"""A user's mistake on the command line reads as one error message, not a crash.

`python -m mfp.run` with a bad value, an override Hydra cannot compose, a data file the reader
refuses, a missing file or a checkpoint that does not fit prints what is wrong and how to fix
it, without a Python traceback, and exits with status 2. Internal errors keep their traceback
and `HYDRA_FULL_ERROR=1` shows everything. Every case fails before training starts.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tasks.conftest import TINY_DATA, TINY_MODEL

REPO = Path(__file__).resolve().parents[2]


def mfp_run(args: list[str], cwd: Path, cache: Path, **env) -> subprocess.CompletedProcess:
    base = ["print_config=false", "logger=csv", f"paths.log_dir={cwd}/logs",
            f"paths.cache_dir={cache}", "data.preprocess_workers=0"]
    environ = dict(os.environ, WANDB_MODE="offline", PYTHONPATH=str(REPO))
    environ.pop("HYDRA_FULL_ERROR", None)
    environ.update(env)
    return subprocess.run([sys.executable, "-m", "mfp.run", *base, *args], cwd=cwd, env=environ,
                          capture_output=True, text=True, timeout=240)


def assert_user_error(proc: subprocess.CompletedProcess, *names: str) -> None:
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, f"exit status {proc.returncode}:\n{out[-4000:]}"
    assert "Traceback" not in out, out[-4000:]
    for name in names:
        assert name in out, f"{name!r} not named in:\n{out[-4000:]}"


def test_every_out_of_range_value_is_named_at_start(tmp_path, cache_dir):
    bad = {"trainer.max_epochs": "-1", "data.batch_size": "0", "model.net.dropout": "1.5",
           "seed": "-1", "eval.corruption.outlier_rate": "2", "model.lr": "0",
           "data.num_workers": "-2", "model.net.hidden": "30"}
    proc = mfp_run([f"{k}={v}" for k, v in bad.items()], tmp_path, cache_dir)
    assert_user_error(proc, *(f"{k}={v}" for k, v in bad.items()),
                      "must be divisible by model.net.heads=4")
    assert "Seed set" not in proc.stdout + proc.stderr  # refused before any work
    [record] = (tmp_path / "logs").glob("train/runs/*/metrics.json")
    record = json.loads(record.read_text())
    assert record["status"] == "failed" and record["error"].startswith("ConfigError")


@pytest.mark.parametrize("override, named", [
    ("model.net.hiden=32", "hiden"),                           # unknown key
    pytest.param("model.net.temporal_attention=fancy", "fancy",  # not one of the enum's values
                 marks=pytest.mark.slow),
    pytest.param("data=nonexistent", "nonexistent", marks=pytest.mark.slow),  # no such option
])
def test_an_override_hydra_cannot_compose_exits_2_naming_it(tmp_path, cache_dir, override, named):
    assert_user_error(mfp_run([override], tmp_path, cache_dir), named)


def test_a_missing_checkpoint_file_is_named(tmp_path, cache_dir):
    missing = tmp_path / "nope.ckpt"
    proc = mfp_run(["task=eval", f"ckpt_path={missing}"], tmp_path, cache_dir)
    assert_user_error(proc, str(missing), "does not exist")


@pytest.mark.slow
def test_eval_without_a_checkpoint_says_which_key_is_missing(tmp_path, cache_dir):
    proc = mfp_run(["task=eval", *TINY_DATA, *TINY_MODEL], tmp_path, cache_dir)
    assert_user_error(proc, "task=eval needs ckpt_path=")


def test_a_damaged_checkpoint_is_refused_naming_the_file(tmp_path, cache_dir):
    damaged = tmp_path / "damaged.ckpt"
    damaged.write_bytes(b"PK\x03\x04 this is not a checkpoint")
    proc = mfp_run(["task=eval", f"ckpt_path={damaged}", *TINY_DATA, *TINY_MODEL], tmp_path,
                   cache_dir)
    assert_user_error(proc, f"cannot read checkpoint {damaged}")


@pytest.mark.slow
def test_an_unset_data_root_names_the_key(tmp_path, cache_dir):
    assert_user_error(mfp_run(["data=argoverse"], tmp_path, cache_dir), "data.root")


def test_a_data_file_the_reader_refuses_is_named(tmp_path, cache_dir):
    folder = tmp_path / "av1" / "train" / "data"
    folder.mkdir(parents=True)
    (folder / "1.csv").write_bytes(bytes(range(256)) * 8)  # binary garbage under a .csv name
    proc = mfp_run(["data=argoverse", f"data.root={tmp_path / 'av1'}"], tmp_path, cache_dir)
    assert_user_error(proc, str(folder / "1.csv"))


@pytest.mark.slow
def test_hydra_full_error_shows_the_traceback_of_a_user_error(tmp_path, cache_dir):
    proc = mfp_run(["trainer.max_epochs=-1"], tmp_path, cache_dir, HYDRA_FULL_ERROR="1")
    assert proc.returncode != 0 and "Traceback" in proc.stderr
    assert "trainer.max_epochs=-1" in proc.stderr


def test_an_internal_error_keeps_its_traceback_and_status_1(tmp_path, cache_dir):
    proc = mfp_run(["+trainer.no_such_trainer_argument=1", *TINY_DATA, *TINY_MODEL], tmp_path,
                   cache_dir, HYDRA_FULL_ERROR="1")
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "Traceback" in proc.stderr and "no_such_trainer_argument" in proc.stderr
