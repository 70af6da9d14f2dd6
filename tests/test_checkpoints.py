"""mfp.checkpoints: network weights load from a Lightning checkpoint or a bare state_dict, and a
checkpoint that does not fit (other model, other data, damaged, missing) is refused naming the
file and the fix; atomic writes leave the old or the new file, whole."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from mfp.checkpoints import (
    AtomicCheckpointIO,
    CheckpointMismatchError,
    check_checkpoint,
    load_weights,
    resolve_checkpoint,
)
from mfp.model.network import MFPNet

SMALL = dict(hidden=16, heads=2, temporal_layers=1, social_layers=1, mode_layers=1)


def lightning_checkpoint(net: torch.nn.Module, path: Path, **extra) -> Path:
    """A checkpoint in the layout TrajectoryLitModule saves: the net under `net.`."""
    state = {f"net.{k}": v for k, v in net.state_dict().items()}
    torch.save({"state_dict": state, "epoch": 0, **extra}, path)
    return path


@pytest.mark.parametrize("layout", ["lightning", "bare"])
def test_weights_load_into_a_fresh_network(tmp_path, layout):
    torch.manual_seed(0)
    trained = MFPNet(**SMALL)
    path = tmp_path / "w.ckpt"
    if layout == "lightning":
        lightning_checkpoint(trained, path)
    else:
        torch.save(trained.state_dict(), path)
    torch.manual_seed(1)
    fresh = MFPNet(**SMALL)
    load_weights(fresh, path)
    for (name, a), b in zip(trained.state_dict().items(), fresh.state_dict().values()):
        assert torch.equal(a, b), name


def test_weights_of_another_model_are_refused_naming_file_and_settings(tmp_path):
    path = lightning_checkpoint(MFPNet(**SMALL), tmp_path / "small.ckpt",
                                mfp={"config": "model:\n  net:\n    hidden: 16\n"})
    with pytest.raises(CheckpointMismatchError) as err:
        load_weights(MFPNet(**{**SMALL, "hidden": 32}), path)
    text = str(err.value)
    assert str(path) in text and "differ in shape" in text
    assert "experiment" in text  # the fix: the model settings it was trained with


def test_a_damaged_file_is_refused_naming_it(tmp_path):
    path = tmp_path / "cut.ckpt"
    lightning_checkpoint(MFPNet(**SMALL), path)
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointMismatchError, match=f"cannot read checkpoint {path}"):
        load_weights(MFPNet(**SMALL), path)


def test_resuming_on_other_data_is_refused_naming_both_keys(tmp_path):
    path = lightning_checkpoint(MFPNet(**SMALL), tmp_path / "a.ckpt",
                                mfp={"cache_keys": {"train": "a" * 64}})
    other = {"cache_keys": {"train": "b" * 64}}
    with pytest.raises(CheckpointMismatchError, match="different train data") as err:
        check_checkpoint(str(path), other, resume=True)
    assert "a" * 12 in str(err.value) and "b" * 12 in str(err.value)
    assert "ckpt_check=warn" in str(err.value)  # the fix, when resuming on it is meant
    # evaluating on other data is what a checkpoint is for; resuming with warn goes on
    assert check_checkpoint(str(path), other)["cache_keys"] == {"train": "a" * 64}
    assert check_checkpoint(str(path), other, resume=True, policy="warn")


def test_an_option_added_after_training_counts_as_its_default(tmp_path):
    """A checkpoint written before an MFPNet option existed (its config lacks the key) fits a
    run that leaves the option at its constructor default, and not one that sets it."""
    before = ("model:\n  net:\n    _target_: mfp.model.network.MFPNet\n    hidden: 16\n")
    path = lightning_checkpoint(MFPNet(**SMALL), tmp_path / "old.ckpt", mfp={"config": before})

    def now(shared_offset: bool) -> dict:
        return {"config": before + f"    shared_offset: {str(shared_offset).lower()}\n"}

    assert check_checkpoint(str(path), now(False)) is not None
    with pytest.raises(CheckpointMismatchError,
                       match="model.net.shared_offset: False in the checkpoint, True now"):
        check_checkpoint(str(path), now(True))


def test_ckpt_path_last_and_missing_paths(tmp_path):
    assert resolve_checkpoint(None, tmp_path) is None
    with pytest.raises(FileNotFoundError, match="hydra.run.dir=<that run dir> ckpt_path=last"):
        resolve_checkpoint("last", tmp_path)
    last = tmp_path / "checkpoints" / "last.ckpt"
    last.parent.mkdir()
    last.write_bytes(b"")
    assert resolve_checkpoint("last", tmp_path) == str(last)
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "nope.ckpt")):
        resolve_checkpoint(tmp_path / "nope.ckpt", tmp_path)


def test_atomic_write_replaces_whole_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "ckpts" / "last.ckpt"
    io = AtomicCheckpointIO()
    io.save_checkpoint({"step": 1}, path)
    assert torch.load(path, weights_only=True) == {"step": 1}

    def killed(*_args, **_kw):  # the write dies halfway: the old checkpoint must survive
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        io.save_checkpoint({"step": 2}, path)
    assert torch.load(path, weights_only=True) == {"step": 1}
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.ckpt"]
