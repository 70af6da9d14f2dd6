"""The accuracy options, each one override, end to end through the real configs on tiny data:
extra targets, mirror, label smoothing, relaxed winner-takes-all and EMA together (the 10 Hz
filter keeps its experts), and evolving winner-takes-all annealed by the trainer."""

import json

import pytest
import torch

from mfp.run import run

OPTIONS = ["+data/extra_targets=all", "data.extra_targets.max_per_scene=2", "data.augment_mirror=0.5",
           "model.loss.label_smoothing=0.1", "model.loss.wta_relax=0.05",
           "+callbacks/ema=default", "callbacks.ema.decay=0.9",
           "callbacks.plot_val_scenes=null", "callbacks.early_stopping=null"]


def metrics(path):
    return json.loads((path / "metrics.json").read_text())


def test_every_option_trains_and_evaluation_uses_the_averaged_weights(compose_cfg, tmp_path):
    cfg = compose_cfg(OPTIONS)  # one epoch of 6 steps: the average already differs
    assert cfg.data.extra_targets.max_per_scene == 2 and cfg.model.loss.label_smoothing == 0.1
    assert cfg.model.loss.wta_relax == 0.05
    run(cfg)
    m = metrics(tmp_path / "run")
    assert m["status"] == "ok" and torch.isfinite(torch.tensor(m["val"]["val/minFDE_6"]))
    assert m["filter_experts"] == 3  # T_h = 20: every configured expert has its band
    best = torch.load(m["best_checkpoint"], map_location="cpu", weights_only=True)
    # the checkpoint's weights are the moving average; the raw ones ride along for resuming
    raw, averaged = best["current_model_state"], best["state_dict"]
    assert raw.keys() == averaged.keys()
    assert any(not torch.equal(raw[k], averaged[k]) for k in raw if raw[k].is_floating_point())
    # evaluating the checkpoint (averaged weights) reproduces the run's validation metrics
    run(compose_cfg(OPTIONS + ["task=eval", f"ckpt_path={m['best_checkpoint']}"],
                    output=tmp_path / "eval"))
    assert metrics(tmp_path / "eval")["val"] == pytest.approx(m["val"], rel=1e-5, abs=1e-7)


def test_evolving_wta_anneals_over_the_run(compose_cfg, tmp_path):
    """`option_ewta` through the real configs: the trainer passes its progress, so the logged
    number of trained modes falls from K at the first step to 1 by 30 % of the steps."""
    import csv

    cfg = compose_cfg(["+experiment=option_ewta", "trainer.max_epochs=2",
                       "callbacks.plot_val_scenes=null", "callbacks.early_stopping=null"])
    assert cfg.model.loss.ewta_fraction == 0.3
    run(cfg)
    assert metrics(tmp_path / "run")["status"] == "ok"
    (log,) = (tmp_path / "run").rglob("metrics.csv")
    winners = [float(r["train/wta_winners"]) for r in csv.DictReader(log.open())
               if r.get("train/wta_winners")]
    assert len(winners) >= 10
    assert winners[0] == cfg.data.num_modes and winners[-1] == 1
    assert winners == sorted(winners, reverse=True)
