"""Non-finite losses or gradients stop training naming the scenes (or are skipped,
counted and logged with trainer.skip_nonfinite=true); extreme but valid inputs give finite
predictions."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import mfp.build
from mfp.data.batch import Scene, collate_scenes
from mfp.lit import ModelDivergedError, NonFiniteLossError
from mfp.model.network import MFPNet
from mfp.run import run


def _nan_grad(w: torch.Tensor) -> torch.Tensor:
    """0 in the forward pass, NaN in `w`'s gradient (a finite loss whose backward overflows)."""
    class NanGrad(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x):
            ctx.shape = x.shape
            return x.new_zeros(())

        @staticmethod
        def backward(ctx, g):
            return torch.full(ctx.shape, float("nan"))

    return NanGrad.apply(w)


def poison_a_scene(monkeypatch, mode: str) -> dict:
    """Batches holding one training scene give a NaN loss ("loss") or NaN gradients ("grad").
    Returns {"id": that scene's id} once the run has built its module."""
    poisoned: dict = {}
    real_build_module = mfp.build.build_module

    def build_module(cfg, datamodule, net, **kwargs):
        module = real_build_module(cfg, datamodule, net, **kwargs)
        poisoned["id"] = datamodule.datasets["train"].arrays["scene_id"][5].decode()
        real_losses = module._losses

        def losses(batch, out):
            values = real_losses(batch, out)
            if poisoned["id"] in batch.scene_id and module.training:
                if mode == "loss":
                    return {**values, "loss": values["loss"] * float("nan")}
                w = next(p for p in module.net.parameters() if p.requires_grad)
                return {**values, "loss": values["loss"] + _nan_grad(w)}
            return values

        module._losses = losses
        return module

    monkeypatch.setattr(mfp.build, "build_module", build_module)
    return poisoned


@pytest.mark.parametrize("mode", ["loss", "grad"])
def test_nonfinite_stops_training_naming_the_scene(compose_cfg, tmp_path, monkeypatch, mode):
    poisoned = poison_a_scene(monkeypatch, mode)
    with pytest.raises(NonFiniteLossError) as err:
        run(compose_cfg(["callbacks=none"]))
    assert "scenes: " in str(err.value) and poisoned["id"] in str(err.value)
    assert ("gradients" in str(err.value)) == (mode == "grad")
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["status"] == "failed" and "NonFiniteLossError" in m["error"]


@pytest.mark.parametrize("mode", ["loss", "grad"])
def test_nonfinite_steps_are_skipped_counted_and_logged(compose_cfg, tmp_path, monkeypatch, mode):
    poison_a_scene(monkeypatch, mode)
    run(compose_cfg(["callbacks=none", "trainer.skip_nonfinite=true"]))
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["status"] == "ok" and m["skipped_nonfinite_steps"] == 1  # its one batch
    assert np.isfinite(m["val"]["val/minFDE_6"])
    logged = (tmp_path / "run" / "csv" / "metrics.csv").read_text()
    assert "train/skipped_steps" in logged


def extreme_scene(num_agents: int, far: float, stationary: bool, t_h=20, t_f=30, seed=0) -> Scene:
    rng = np.random.default_rng(seed)
    steps = np.arange(-t_h + 1, t_f + 1)[None, :, None] * 0.1
    start = rng.normal(scale=far, size=(num_agents, 1, 2))
    start[0] = 0.0
    vel = rng.normal(scale=10.0, size=(num_agents, 1, 2))
    if stationary:
        vel[0] = 0.0
    xy = start + vel * steps
    vxy = np.broadcast_to(vel, (num_agents, t_h, 2))
    hist = np.concatenate([xy[:, :t_h], vxy], -1).astype(np.float32)
    return Scene(hist=hist, hist_mask=np.ones((num_agents, t_h), bool),
                 agent_type=rng.integers(0, 5, num_agents), origin=np.zeros(2), heading=0.0,
                 scene_id=f"extreme-{num_agents}-{far}", fut=xy[:, t_h:].astype(np.float32),
                 fut_mask=np.ones((num_agents, t_f), bool)).validate()


@pytest.mark.parametrize("train_mode", [False, True])
def test_extreme_but_valid_inputs_give_finite_predictions(train_mode):
    torch.manual_seed(0)
    net = MFPNet(t_h=20, t_f=30, num_modes=6, hidden=16, heads=2, temporal_layers=1,
                 social_layers=1, mode_layers=1).train(train_mode)
    batch = collate_scenes([
        extreme_scene(3, far=5000.0, stationary=False),   # neighbours 5 km away
        extreme_scene(300, far=30.0, stationary=False),   # a crowd of 300 agents
        extreme_scene(2, far=10.0, stationary=True),      # a target that does not move
        extreme_scene(1, far=0.0, stationary=True),       # alone and stationary
    ])
    out = net(batch)
    for key in ("traj", "logits"):
        assert torch.isfinite(out[key]).all(), key
    if train_mode:  # and the gradients of a loss on them are finite too
        (out["traj"].square().mean() + out["logits"].square().mean()).backward()
        assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


FP16_ON_CPU = ["trainer.precision=null", "+trainer.plugins=[{_target_:lightning.pytorch.plugins."
               "precision.MixedPrecision,precision:16-mixed,device:cpu}]"]


def test_fp16_overflow_steps_are_the_scalers_to_skip(compose_cfg, tmp_path, monkeypatch):
    # inf/NaN gradients from a finite loss are what fp16 overflow looks like: the gradient
    # scaler skips that step and halves its scale, training goes on and nothing is counted
    poison_a_scene(monkeypatch, "grad")
    scales = []
    real_update = torch.amp.GradScaler.update

    def update(self, new_scale=None):
        real_update(self, new_scale)
        scales.append(self.get_scale())

    monkeypatch.setattr(torch.amp.GradScaler, "update", update)
    run(compose_cfg(["callbacks=none", *FP16_ON_CPU]))
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["status"] == "ok" and m["skipped_nonfinite_steps"] == 0
    assert min(scales) < 2.0**16  # the scaler did skip (and back off) at the poisoned batch
    assert np.isfinite(m["val"]["val/minFDE_6"])


def test_fp16_nonfinite_loss_still_stops_training(compose_cfg, monkeypatch):
    poisoned = poison_a_scene(monkeypatch, "loss")
    with pytest.raises(NonFiniteLossError, match="non-finite training loss") as err:
        run(compose_cfg(["callbacks=none", *FP16_ON_CPU]))
    assert poisoned["id"] in str(err.value)


def test_gradients_nonfinite_below_loss_scale_one_are_the_models_failure(compose_cfg,
                                                                         monkeypatch):
    # a scaler already backed off below 1: the gradients overflow unscaled, no scale fixes that
    poisoned = poison_a_scene(monkeypatch, "grad")
    scaler = ("scaler:{_target_:torch.amp.GradScaler,device:cpu,init_scale:0.5}")
    plugins = FP16_ON_CPU[1].replace("device:cpu}", f"device:cpu,{scaler}}}")
    with pytest.raises(NonFiniteLossError, match="gradients at loss scale 0.5") as err:
        run(compose_cfg(["callbacks=none", FP16_ON_CPU[0], plugins]))
    assert poisoned["id"] in str(err.value)


def change_eval_outputs(monkeypatch, change) -> None:
    """The run's network returns `change(module, out)` instead of `out` outside training
    (validation, test): a model gone wrong in a chosen way, the training itself untouched."""
    real_build_module = mfp.build.build_module

    def build_module(cfg, datamodule, net, **kwargs):
        module = real_build_module(cfg, datamodule, net, **kwargs)
        real_forward = module.net.forward

        def forward(batch):
            out = real_forward(batch)
            return out if module.training else change(module, out)

        module.net.forward = forward
        return module

    monkeypatch.setattr(mfp.build, "build_module", build_module)


def test_nan_validation_metrics_say_the_model_diverged(compose_cfg, tmp_path, monkeypatch,
                                                       caplog):
    # weights that have become NaN: every validation prediction is NaN from epoch 1 on
    change_eval_outputs(monkeypatch, lambda module, out: (
        {**out, "traj": out["traj"] * float("nan")} if module.current_epoch >= 1 else out))
    with pytest.raises(ModelDivergedError, match="diverged at epoch 1") as err:
        # the default callbacks: checkpoints, early stopping, and a plot at the last epoch
        run(compose_cfg(["trainer.max_epochs=2"]))
    assert err.value.epoch == 1 and "val/minFDE_6=nan" in str(err.value)
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["status"] == "diverged" and "diverged at epoch 1" in m["error"]
    logged = [r for r in caplog.records if r.name == "mfp.lit" and r.levelname == "ERROR"]
    assert any("diverged at epoch 1" in r.getMessage() for r in logged)


def test_scores_that_ignore_the_scene_are_warned_about(compose_cfg, tmp_path, monkeypatch, caplog):
    # a network whose mode scores are the same for every scene (the input-independent collapse)
    change_eval_outputs(monkeypatch, lambda module, out: (
        {**out, "logits": torch.zeros_like(out["logits"])}))
    run(compose_cfg(["trainer.max_epochs=1"]))
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["val"]["val/score_spread"] == 0.0
    warned = [r.getMessage() for r in caplog.records if r.name == "mfp.lit" and r.levelname == "WARNING"]
    assert any("val/score_spread=0.0000" in w and "model.lr" in w for w in warned)


def test_the_score_spread_warning_follows_its_threshold(compose_cfg, tmp_path, caplog):
    from mfp.lit import SCORE_SPREAD_WARNING
    run(compose_cfg(["trainer.max_epochs=1"]))
    spread = json.loads((tmp_path / "run" / "metrics.json").read_text())["val"]["val/score_spread"]
    assert spread > 0  # a trained network scores scenes differently
    warned = any("score_spread" in r.getMessage() for r in caplog.records if r.name == "mfp.lit")
    assert warned == (spread < SCORE_SPREAD_WARNING)
