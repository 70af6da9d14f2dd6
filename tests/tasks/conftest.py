"""Compose the real config tree (conf/) for tests, on tiny synthetic data."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mfp.build import compose_config

REPO = Path(__file__).resolve().parents[2]


TINY_DATA = ["data.source.num_scenes.train=96", "data.source.num_scenes.val=48",
             "data.source.num_scenes.test=48"]
TINY_MODEL = ["model.net.hidden=16", "model.net.heads=2", "model.net.temporal_layers=1",
              "model.net.social_layers=1", "model.net.mode_layers=1"]


def tiny(tmp: Path, cache: Path, overrides=()) -> list[str]:
    """Overrides that make any experiment run in seconds on 2 CPU cores, deterministically
    (`trainer.deterministic=true`: two runs with one seed give identical metrics on CPU).

    The synthetic sizes apply unless another data set is chosen, the network sizes unless the
    constant-velocity baseline is.
    """
    joined = " ".join(overrides)
    real = ("data=", "experiment=argoverse", "experiment=nuscenes", "experiment=av1_real",
            "experiment=ethucy")
    out = [] if any(r in joined for r in real) else list(TINY_DATA)
    if "cv" not in joined:
        out += TINY_MODEL
    if "callbacks=" not in joined:
        out.append("callbacks.progress_bar=null")
    return out + [
        "data.batch_size=16", "data.eval_batch_size=48", "data.preprocess_workers=0",
        "trainer.max_epochs=1", "trainer.enable_model_summary=false", "trainer.log_every_n_steps=1",
        "trainer.deterministic=true",
        "trainer.enable_progress_bar=false", "logger=csv",
        "print_config=false", f"paths.cache_dir={cache}", f"paths.log_dir={tmp}/logs",
    ]


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory) -> Path:
    """One cache root for the session: every tiny run shares the same generated scenes."""
    return tmp_path_factory.mktemp("cache")


@pytest.fixture
def compose_cfg(tmp_path, cache_dir):
    """compose(overrides) -> the config a `python -m mfp.run ...` would get, output in tmp_path."""

    def _compose(overrides=(), output: Path | None = None, tiny_settings: bool = True):
        ov = (tiny(tmp_path, cache_dir, overrides) if tiny_settings else []) + list(overrides)
        return compose_config([*ov, f"paths.output_dir={output or tmp_path / 'run'}"])

    return _compose


def run_cli(args: list[str], cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    """`python -m mfp.run ARGS` in a subprocess (multirun, DDP), failing loudly with its output."""
    env = dict(os.environ, WANDB_MODE="offline", PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-m", "mfp.run", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise AssertionError(f"mfp.run {' '.join(args)} failed ({proc.returncode}):\n"
                             f"{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    return proc
