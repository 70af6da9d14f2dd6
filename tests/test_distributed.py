"""mfp.distributed on real processes: the gather of predictions over a gloo group of two, the
rank-0 writer from each launcher's environment, and ranks that die with their launcher."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
import torch.multiprocessing as mp

from mfp import distributed

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _gather_on_rank(rank: int, port: int, out: dict) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank,
                           world_size=2)
    try:
        # 5 scenes strided over 2 ranks the way DistributedSampler pads them: rank 1 repeats a
        ids = [["a", "c", "e"], ["b", "d", "a"]][rank]
        traj = np.stack([np.full((6, 30, 2), ord(s), np.float64) for s in ids])
        probs = np.stack([np.full(6, ord(s) / 1000, np.float32) for s in ids])
        got = distributed.gather_predictions(ids, traj, probs)
        flags = [distributed.any_rank(rank == 1), distributed.any_rank(False)]
        out[rank] = (got, flags, distributed.is_global_zero())
    finally:
        dist.destroy_process_group()


def test_predictions_are_gathered_from_every_rank_each_id_once():
    port = _free_port()
    with mp.Manager() as manager:
        out = manager.dict()
        ctx = mp.start_processes(_gather_on_rank, args=(port, out), nprocs=2, join=False,
                                 start_method="spawn")
        deadline = time.monotonic() + 120
        while not ctx.join(timeout=1):
            if time.monotonic() > deadline:
                for p in ctx.processes:
                    p.kill()
                raise AssertionError("the gather did not finish within 120 s")
        results = dict(out)
    for rank in (0, 1):
        (ids, traj, probs), flags, zero = results[rank]
        assert ids == ["a", "c", "e", "b", "d"]  # rank order, the padded repeat of "a" dropped
        assert traj.shape == (5, 6, 30, 2) and probs.shape == (5, 6)
        assert [chr(int(t[0, 0, 0])) for t in traj] == ids  # each row still its own scene's
        assert flags == [True, False]  # one rank's flag is every rank's decision
        assert zero == (rank == 0)


def test_a_single_process_gathers_its_own_predictions():
    traj, probs = np.zeros((2, 6, 30, 2)), np.ones((2, 6))
    ids, t, p = distributed.gather_predictions(["x", "y"], traj, probs)
    assert ids == ["x", "y"] and t.shape == traj.shape and p.shape == probs.shape


@pytest.mark.parametrize(("env", "zero"), [
    ({}, True),
    ({"RANK": "0", "LOCAL_RANK": "0"}, True),
    ({"RANK": "3"}, False),
    ({"SLURM_PROCID": "1"}, False),
    ({"LOCAL_RANK": "1"}, False),            # Lightning's subprocess launcher, second device
    ({"NODE_RANK": "1", "LOCAL_RANK": "0"}, False),  # a hand-started second node
    ({"NODE_RANK": "0"}, True),
])
def test_the_writer_is_rank_zero_of_every_launchers_environment(monkeypatch, env, zero):
    for name in ("RANK", "SLURM_PROCID", "OMPI_COMM_WORLD_RANK", "PMI_RANK",
                 "JSM_NAMESPACE_RANK", "NODE_RANK", "GROUP_RANK", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    assert distributed.is_global_zero() is zero


PARENT = """
import os, subprocess, sys, time
os.environ["MFP_LAUNCHER_PID"] = str(os.getpid())  # what mfp.distributed.note_launcher does
child = subprocess.Popen([sys.executable, "-c", "from mfp.distributed import exit_with_parent;"
                          "exit_with_parent(); print('armed', flush=True);"
                          "import time; time.sleep(300)"])
print(child.pid, flush=True)
time.sleep(300)
"""


@pytest.mark.parametrize("armed", [True, False])
def test_a_launched_process_dies_with_its_launcher(armed):
    # armed: the launcher dies while the child runs; not armed: before the child got to arm
    env = dict(os.environ, PYTHONPATH=str(REPO))
    parent = subprocess.Popen([sys.executable, "-c", PARENT], env=env, stdout=subprocess.PIPE,
                              text=True)  # the child prints to the same pipe
    child = None
    try:
        child = psutil.Process(int(parent.stdout.readline()))
        if armed:
            assert parent.stdout.readline().strip() == "armed"
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        gone, alive = psutil.wait_procs([child], timeout=30)
        assert not alive, f"the child outlived its launcher: {[p.status() for p in alive]}"
    finally:
        parent.kill()
        if child is not None and child.is_running():
            child.kill()
