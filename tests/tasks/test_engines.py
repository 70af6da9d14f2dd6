"""The engines users scale out to, on CPU stand-ins: DDP over gloo on an odd batch count, two
"nodes" on localhost, submitit's local launcher, a killed launcher, and the GPU trainer configs.

Every multi-process run has a timeout, so a hang fails its test instead of stalling the suite.
"""

from __future__ import annotations

import inspect
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import lightning as L
import numpy as np
import psutil
import pytest

from .conftest import TINY_DATA, tiny

REPO = Path(__file__).resolve().parents[2]
POISONED = ["model._target_=tasks.poisoned.NaNLossOnOneRank", "+model.nan_rank=1"]


def _env(**extra) -> dict:
    # tests/ on the path too: the ranks import tasks.poisoned from the command line
    return dict(os.environ, WANDB_MODE="offline",
                PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "tests")]), **extra)


def _start(args: list[str], cwd: Path, **env) -> subprocess.Popen:
    log = cwd / f"mfp-{time.monotonic_ns()}.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "mfp.run", *args], cwd=cwd,
                                env=_env(**env), stdout=out, stderr=subprocess.STDOUT)
    proc.log = log
    return proc


def _finish(procs: list[subprocess.Popen], timeout: float) -> None:
    """Wait for every process; kill them all (and fail) at the timeout or when one fails."""
    deadline = time.monotonic() + timeout
    try:
        for p in procs:
            p.wait(timeout=max(1.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        raise AssertionError(f"still running after {timeout} s:\n{_tail(procs)}") from None
    finally:
        _kill_tree(procs)
    if any(p.returncode != 0 for p in procs):
        raise AssertionError(f"exit codes {[p.returncode for p in procs]}:\n{_tail(procs)}")


def _tail(procs) -> str:
    return "\n-----\n".join(p.log.read_text()[-4000:] for p in procs)


def _kill_tree(procs) -> None:
    for p in procs:
        try:
            family = [psutil.Process(p.pid), *psutil.Process(p.pid).children(recursive=True)]
        except psutil.NoSuchProcess:
            continue
        for q in family:
            try:
                q.kill()
            except psutil.NoSuchProcess:
                pass


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _metrics(path: Path) -> dict:
    return json.loads((path / "metrics.json").read_text())


def _tiny(tmp_path, cache_dir, *drop: str) -> list[str]:
    return [o for o in tiny(tmp_path, cache_dir) if not o.startswith(drop)]


def test_ddp_odd_batch_count_and_a_nan_on_one_rank(tmp_path, cache_dir):
    # 96 training scenes in batches of 32: 3 batches for 2 ranks. Rank 1 alone sees a NaN loss.
    run_dir = tmp_path / "ddp"
    args = ["trainer=ddp_cpu", *_tiny(tmp_path, cache_dir, "data.batch_size"), "data.batch_size=32",
            *POISONED, "trainer.skip_nonfinite=true", "callbacks.plot_val_scenes=null",
            "callbacks.lr_monitor=null", f"hydra.run.dir={run_dir}"]
    _finish([_start(args, tmp_path)], timeout=150)
    m = _metrics(run_dir)
    assert m["status"] == "ok" and m["skipped_nonfinite_steps"] == 1  # agreed on, counted once
    assert "rank 1: batch 1" in (run_dir / "train.log").read_text()
    n_val, n_test = (int(s.split("=")[1]) for s in TINY_DATA[1:])
    assert m["val"]["val/num_scenes"] == n_val and m["test"]["test/num_scenes"] == n_test
    # one process scores the same checkpoint alike: each scene counted once under DDP
    args = ["task=eval", f"ckpt_path={m['best_checkpoint']}", *tiny(tmp_path, cache_dir),
            *POISONED, f"hydra.run.dir={tmp_path}/eval"]
    _finish([_start(args, tmp_path)], timeout=120)
    single = _metrics(tmp_path / "eval")
    assert single["val"].keys() == m["val"].keys()
    for key, value in single["val"].items():
        assert m["val"][key] == pytest.approx(value, rel=1e-5, abs=1e-6), key


def test_two_nodes_on_localhost(tmp_path, cache_dir):
    # as SLURM or torchrun start them: one process per node, NODE_RANK and the master in the env
    port = str(_free_port())
    procs = [_start(["trainer=ddp_cpu", "trainer.devices=1", "trainer.num_nodes=2",
                     *_tiny(tmp_path, cache_dir, "callbacks."), "callbacks=none",
                     f"hydra.run.dir={tmp_path}/node{rank}"], tmp_path,
                    MASTER_ADDR="127.0.0.1", MASTER_PORT=port, NODE_RANK=str(rank))
             for rank in (0, 1)]
    _finish(procs, timeout=150)
    m = _metrics(tmp_path / "node0")
    assert m["status"] == "ok" and m["val"]["val/num_scenes"] == int(TINY_DATA[1].split("=")[1])
    assert not (tmp_path / "node1" / "metrics.json").exists()  # rank 0 alone writes it


def test_ddp_predictions_are_gathered_each_scene_once(tmp_path, cache_dir):
    run_dir = tmp_path / "predict"
    args = ["trainer=ddp_cpu", "+experiment=baseline_cv", "task=predict",
            *tiny(tmp_path, cache_dir, ["+experiment=baseline_cv"]), f"hydra.run.dir={run_dir}"]
    _finish([_start(args, tmp_path)], timeout=120)
    m = _metrics(run_dir)
    ids = np.load(run_dir / "predictions.npz")["scene_id"]
    n_test = int(TINY_DATA[2].split("=")[1])
    assert m["num_predictions"] == len(ids) == len(set(ids)) == n_test


@pytest.mark.slow  # ~40 s on an AMD core (submitit's job pickling); the joblib multirun test stays
def test_submitit_local_multirun_writes_each_jobs_metrics(tmp_path, cache_dir):
    sweep = tmp_path / "multi"
    args = ["-m", "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=5", "seed=1,2",
            *_tiny(tmp_path, cache_dir, "callbacks."), "+trainer.fast_dev_run=true", "callbacks=none",
            f"hydra.sweep.dir={sweep}"]
    _finish([_start(args, tmp_path)], timeout=180)
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir() and p.name.isdigit())
    assert [j.name for j in jobs] == ["0", "1"]
    assert sorted(_metrics(j)["seed"] for j in jobs) == [1, 2]
    assert all(_metrics(j)["status"] == "ok" for j in jobs)


@pytest.mark.parametrize(("sig", "moment"), [
    pytest.param(signal.SIGKILL, "start", marks=pytest.mark.slow),
    (signal.SIGKILL, "training"),
    pytest.param(signal.SIGTERM, "training", marks=pytest.mark.slow),
    pytest.param(signal.SIGINT, "training", marks=pytest.mark.slow)])
def test_killing_the_launcher_leaves_no_rank_behind(tmp_path, cache_dir, sig, moment):
    # start: as soon as rank 1 exists (before it reaches the rendezvous); training: once every
    # rank has joined the process group and the epochs run
    run_dir = tmp_path / "run"
    args = ["trainer=ddp_cpu", *_tiny(tmp_path, cache_dir, "trainer.max_epochs", "callbacks."),
            "trainer.max_epochs=1000", "callbacks=none", f"hydra.run.dir={run_dir}"]
    launcher = _start(args, tmp_path)
    try:
        me = psutil.Process(launcher.pid)
        deadline = time.monotonic() + 90

        def ready() -> bool:
            if moment == "training":
                return "All distributed processes registered" in launcher.log.read_text()
            try:
                return any("train_ddp_process_1" in " ".join(c.cmdline()) for c in me.children())
            except psutil.Error:  # a child that is just ending (the cache build's)
                return False

        while not ready():
            assert launcher.poll() is None and time.monotonic() < deadline, _tail([launcher])
            time.sleep(0.1)
        if moment == "training":
            time.sleep(2.0)
        family = me.children(recursive=True)
        launcher.send_signal(sig)
        launcher.wait(timeout=30)
        gone, alive = psutil.wait_procs(family, timeout=20)
        assert not alive, f"{len(alive)} processes outlived the launcher: {alive}"
    finally:
        _kill_tree([launcher])


@pytest.mark.parametrize("trainer", ["gpu", "ddp"])
def test_gpu_trainer_configs_compose(compose_cfg, trainer):
    cfg = compose_cfg([f"trainer={trainer}"])
    accepted = set(inspect.signature(L.Trainer.__init__).parameters)
    unknown = set(cfg.trainer) - accepted - {"_target_", "skip_nonfinite"}
    assert not unknown, f"conf/trainer/{trainer}.yaml: not Trainer arguments: {unknown}"
    assert cfg.trainer.accelerator == "gpu" and cfg.trainer.use_distributed_sampler is False
    if trainer == "gpu":
        assert cfg.trainer.precision == "16-mixed" and cfg.trainer.devices == 1
    else:
        assert cfg.trainer.strategy == "ddp" and cfg.trainer.devices > 1
