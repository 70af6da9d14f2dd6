"""mfp.build, the one construction path: the config it composes is the command line's, the
network takes its lengths and mode count from the data, and the training module's patch-loss
scale comes from the training split."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from omegaconf import OmegaConf

from mfp.build import (
    build_datamodule,
    build_module,
    build_net,
    build_trainer,
    compose_config,
)
from mfp.checkpoints import AtomicCheckpointIO

REPO = Path(__file__).resolve().parents[1]
TINY = ["data.source.num_scenes.train=40", "data.source.num_scenes.val=8",
        "data.source.num_scenes.test=8", "data.preprocess_workers=0", "model.net.hidden=16",
        "model.net.heads=2", "logger=csv", "callbacks=none"]


@pytest.fixture
def tiny(tmp_path):
    return lambda *overrides: compose_config([*TINY, f"paths.cache_dir={tmp_path / 'cache'}",
                                              f"paths.output_dir={tmp_path / 'run'}",
                                              *overrides])


def test_compose_config_is_the_command_lines_config(tmp_path):
    overrides = ["+experiment=ablation_tsam", "data.batch_size=8", "seed=7"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    job = subprocess.run([sys.executable, "-m", "mfp.run", *overrides, "--cfg", "job"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240,
                         check=True).stdout
    cli = yaml.safe_load(job)
    ours = OmegaConf.to_container(compose_config(overrides))
    for tree in (cli, ours):
        tree["paths"].pop("output_dir")  # Hydra's run dir, made at launch
    assert ours == cli


@pytest.mark.parametrize("experiment, t_h, t_f, modes", [("full", 20, 30, 6),
                                                        ("synthetic_nuscenes", 5, 12, 10)])
def test_the_network_takes_its_lengths_and_modes_from_the_data(tiny, experiment, t_h, t_f, modes):
    cfg = tiny(f"+experiment={experiment}")
    datamodule = build_datamodule(cfg)
    net = build_net(cfg, datamodule)
    assert (net.t_h, net.t_f, net.num_modes) == (t_h, t_f, modes)
    assert (datamodule.timing.t_hist, datamodule.timing.t_fut) == (t_h, t_f)


def test_corruption_is_built_only_when_it_changes_something(tiny):
    assert build_datamodule(tiny()).corruption is None
    corrupted = build_datamodule(tiny("eval.corruption.noise_std=0.5")).corruption
    assert corrupted is not None and corrupted.noise_std == 0.5 and corrupted.dt == 0.1


def test_the_patch_loss_scale_is_the_spread_of_the_training_futures(tiny):
    cfg = tiny()
    datamodule = build_datamodule(cfg)
    datamodule.prepare_data()
    datamodule.setup("fit")
    module = build_module(cfg, datamodule, build_net(cfg, datamodule))
    train = datamodule.datasets["train"]
    targets = [train[i] for i in range(len(train))]  # scene by scene, not the cache's arrays
    fut = np.concatenate([s.fut[0][s.fut_mask[0]] for s in targets])
    np.testing.assert_allclose(np.asarray(module.loss_fn.scale).ravel(), fut.std(axis=0),
                               rtol=1e-5)


def test_the_trainer_writes_checkpoints_atomically(tiny):
    trainer = build_trainer(tiny(), callbacks=[], loggers=[])
    assert isinstance(trainer.strategy.checkpoint_io, AtomicCheckpointIO)


def test_concurrent_ranks_agree_on_one_wandb_id(tmp_path):
    """Every DDP rank builds its loggers: processes asking at once all get the one id on disk,
    and a resumed job reads it back."""
    from concurrent.futures import ProcessPoolExecutor

    from mfp.build import _wandb_id

    with ProcessPoolExecutor(4) as pool:
        ids = list(pool.map(_wandb_id, [tmp_path] * 16))
    assert len(set(ids)) == 1 and (tmp_path / "wandb_id.txt").read_text() == ids[0]
    assert _wandb_id(tmp_path) == ids[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wandb_id.txt"]  # no leftovers
