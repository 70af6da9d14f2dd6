"""What a run on several processes (DDP ranks, nodes) needs beyond Lightning: who writes the run's
files, how per-rank results meet, how the ranks agree on a decision, and why no rank outlives
the process that launched it.

- `is_global_zero()`: the one process that writes `metrics.json`, `predictions.npz`, submission
  files and plots. It holds before the process group exists (read from the launcher's
  environment) and after it is gone, so a run that fails during set-up still has one writer.
- `gather_predictions(ids, traj, probs)`: every rank's predictions, on every rank, each scene id
  once. A `DistributedSampler` pads the last ranks with repeats of the first scenes so that all
  ranks run the same number of batches; those repeats are dropped here.
- `any_rank(flag)`: one all-reduce, so that every rank takes the same branch (skipping a
  non-finite step on one rank alone would leave the others waiting in the gradient all-reduce).
- `stop_on_sigterm()`: SIGTERM stops every rank promptly, instead of Lightning's handler that
  deadlocks the ranks by broadcasting from inside a signal handler.
- `exit_with_parent()`: a rank started by a launcher (Lightning's spawn or subprocess launcher,
  torchrun) dies with it. A rank blocked in a collective never runs a Python signal handler, so
  without this a killed launcher leaves its ranks behind, holding memory until SIGKILL.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence

import numpy as np
import torch
import torch.distributed as dist

log = logging.getLogger(__name__)

# launchers' rank variables, most specific first (torchrun/Lightning, SLURM, MPI, LSF)
_RANK_VARIABLES = ("RANK", "SLURM_PROCID", "OMPI_COMM_WORLD_RANK", "PMI_RANK", "JSM_NAMESPACE_RANK")


def _initialized() -> bool:
    return dist.is_available() and dist.is_initialized()


def is_global_zero() -> bool:
    """True in the one process that writes the run's result files (rank 0 of all processes).

    The process group's rank once it exists; before that, the launcher's environment: a global
    rank variable where the launcher sets one, otherwise node 0 and local rank 0 (Lightning's
    own subprocess launcher and hand-started nodes set only NODE_RANK and LOCAL_RANK).
    """
    if _initialized():
        return dist.get_rank() == 0
    for name in _RANK_VARIABLES:
        if os.environ.get(name, "").strip().isdigit():
            return int(os.environ[name]) == 0
    return all(os.environ.get(name, "0").strip() in ("", "0")
               for name in ("NODE_RANK", "GROUP_RANK", "LOCAL_RANK"))


def any_rank(flag: bool, device: torch.device | str = "cpu") -> bool:
    """`flag` of any rank (a max all-reduce under DDP); `flag` itself in a single process."""
    if not _initialized() or dist.get_world_size() == 1:
        return bool(flag)
    t = torch.tensor([1 if flag else 0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())


def gather_objects(obj) -> list:
    """[obj of rank 0, obj of rank 1, ...] on every rank; [obj] in a single process."""
    if not _initialized() or dist.get_world_size() == 1:
        return [obj]
    parts = [None] * dist.get_world_size()
    dist.all_gather_object(parts, obj)
    return parts


def gather_predictions(ids: Sequence[str], traj: np.ndarray, probs: np.ndarray):
    """Every rank's predictions on every rank, each scene id exactly once.

    Args:
        ids: [N] scene ids of this rank's predictions.
        traj: [N, K, T_f, 2] predicted trajectories; probs: [N, K] mode probabilities.
    Returns:
        (ids, traj, probs) of all ranks in rank order, the first occurrence of each id kept:
        the later ones are a sampler's padding (the same scene predicted twice by one model).
    """
    parts = gather_objects((list(ids), np.asarray(traj), np.asarray(probs)))
    seen: set[str] = set()
    keep_ids, keep_traj, keep_probs = [], [], []
    for p_ids, p_traj, p_probs in parts:
        for i, sid in enumerate(p_ids):
            if sid not in seen:
                seen.add(sid)
                keep_ids.append(sid)
                keep_traj.append(p_traj[i])
                keep_probs.append(p_probs[i])
    if not keep_ids:
        return [], np.asarray(traj)[:0], np.asarray(probs)[:0]
    return keep_ids, np.stack(keep_traj), np.stack(keep_probs)


def launched_by_parent(local_rank: int) -> bool:
    """Whether this process is a rank that a launcher started (and must not outlive): a
    multiprocessing child (Lightning's ddp_spawn) or a local rank > 0 (Lightning's ddp
    subprocess launcher, torchrun). Local rank 0 of `strategy=ddp` is the launcher itself."""
    return multiprocessing.parent_process() is not None or int(local_rank) > 0


def arm_launched_rank() -> None:
    """At the start of a process that a subprocess launcher started as local rank > 0 (Lightning's
    `strategy=ddp`, torchrun): die with the launcher from now on, also while still waiting in
    the process group's rendezvous for a launcher that is gone."""
    if int(os.environ.get("LOCAL_RANK", "0") or 0) > 0:
        exit_with_parent()


class Terminated(SystemExit):
    """SIGTERM (a scheduler's time limit, `kill`) reached a rank of a multi-process run."""


def stop_on_sigterm(forward_to: Sequence[int] = ()) -> None:
    """From now on SIGTERM stops this rank at once: it is passed on to `forward_to` (the ranks
    this process launched) and raised as `Terminated` in the main thread.

    Replaces Lightning's handler, which broadcasts a flag from inside the handler: on the other
    ranks that broadcast meets the step's gradient all-reduce and every rank waits forever.
    A rank waiting in a collective runs the handler once the collective returns, or fails
    there when the peer it waits for has exited. Call it from the main thread.
    """
    def handler(signum, frame) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: the forwarded signals echo back
        for pid in forward_to:
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        log.error("SIGTERM: stopping this rank")
        raise Terminated(128 + signum)

    signal.signal(signal.SIGTERM, handler)


_PR_SET_PDEATHSIG = 1  # linux/prctl.h
LAUNCHER_PID = "MFP_LAUNCHER_PID"  # inherited by the ranks a subprocess launcher starts


def note_launcher() -> None:
    """In a process that may launch ranks (local rank 0), leave its pid in the environment the
    ranks inherit, so that a rank that starts after its launcher died notices at once."""
    if int(os.environ.get("LOCAL_RANK", "0") or 0) == 0:
        os.environ[LAUNCHER_PID] = str(os.getpid())


def exit_with_parent(poll_s: float = 1.0) -> None:
    """Make this process die (SIGKILL) as soon as its launcher does.

    On Linux the kernel does it (`prctl(PR_SET_PDEATHSIG)`), which also reaches a process blocked
    inside a gloo or NCCL collective; elsewhere a daemon thread polls the parent every `poll_s`
    seconds. A launcher that died before this call (the process has been re-parented) is noticed
    here; the launcher is the multiprocessing parent, or the pid `note_launcher` left in the
    environment, or else the parent at the time of this call.
    """
    parent = multiprocessing.parent_process()
    if parent is not None:
        expected = parent.pid
    else:
        noted = os.environ.get(LAUNCHER_PID, "")
        expected = int(noted) if noted.isdigit() else os.getppid()
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
            log.warning("prctl(PR_SET_PDEATHSIG) failed (errno %d); polling the parent instead",
                        ctypes.get_errno())
            _watch_parent(expected, poll_s)
    else:
        _watch_parent(expected, poll_s)
    if os.getppid() != expected:
        log.error("the launching process %d is gone; exiting", expected)
        os._exit(1)


def _watch_parent(expected: int, poll_s: float) -> None:
    if any(t.name == "exit-with-parent" for t in threading.enumerate()):
        return  # setup runs once per trainer call; one watcher is enough

    def watch() -> None:
        while os.getppid() == expected:
            time.sleep(poll_s)
        log.error("the launching process %d is gone; exiting", expected)
        os._exit(1)  # a rank stuck in a collective never returns to run a gentler exit

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
