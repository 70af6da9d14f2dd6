"""End-to-end runs through the real configs on tiny synthetic data."""

import json
from pathlib import Path

import pytest
import torch

from mfp.run import run

from .conftest import run_cli, tiny

TRAINED_ROWS = ["ablation_filter", "ablation_trend", "ablation_tsam", "ablation_ssam",
                "ablation_patch_loss", "attention_dense", "attention_sparse", "attention_weighted"]


def metrics(path: Path) -> dict:
    return json.loads((path / "metrics.json").read_text())


def test_fast_dev_run_full_model(compose_cfg, tmp_path):
    cfg = compose_cfg(["+trainer.fast_dev_run=true", "callbacks=none"])
    run(cfg)
    m = metrics(tmp_path / "run")
    assert m["task"] == "train" and m["parameters"] > 0 and m["trainable_parameters"] > 0
    assert torch.isfinite(torch.tensor(m["val"]["val/minFDE_6"]))
    assert {"val/minADE_6", "val/MR_6", "val/brierFDE_6", "val/loss_patch"} <= set(m["val"])
    assert "test/minFDE_6" in m["test"] and m["git_revision"]


@pytest.mark.parametrize("row", TRAINED_ROWS)
def test_fast_dev_run_every_table_row(compose_cfg, tmp_path, row):
    cfg = compose_cfg([f"+experiment={row}", "+trainer.fast_dev_run=true", "callbacks=none"])
    run(cfg)
    m = metrics(tmp_path / "run")
    assert m["run_name"] == row and m["status"] == "ok"
    assert torch.isfinite(torch.tensor(m["val"]["val/minFDE_6"]))


def test_constant_velocity_is_evaluated_not_trained(compose_cfg, tmp_path):
    cfg = compose_cfg(["+experiment=baseline_cv"])
    run(cfg)
    m = metrics(tmp_path / "run")
    assert m["trainable_parameters"] == 0 and "fit_time_s" not in m
    assert m["val"]["val/minFDE_6"] > 0 and "test/minFDE_6" in m["test"]
    # eval gives the same numbers without a checkpoint
    cfg = compose_cfg(["+experiment=baseline_cv", "task=eval"], output=tmp_path / "eval")
    run(cfg)
    assert metrics(tmp_path / "eval")["val"] == m["val"]


def test_eval_from_checkpoint_reproduces_final_validation_metrics(compose_cfg, tmp_path):
    cfg = compose_cfg(["trainer.max_epochs=2"])
    returned = run(cfg)
    m = metrics(tmp_path / "run")
    best = m["best_checkpoint"]
    assert best and Path(best).exists() and (tmp_path / "run/checkpoints/last.ckpt").exists()
    assert returned == pytest.approx(m["val"]["val/minFDE_6"])
    run(compose_cfg(["task=eval", f"ckpt_path={best}"], output=tmp_path / "eval"))
    e = metrics(tmp_path / "eval")
    assert e["val"] == m["val"] and e["test"] == m["test"]
    # the checkpoint carries the run's provenance
    ckpt = torch.load(best, map_location="cpu", weights_only=True)
    assert "model:" in ckpt["mfp"]["config"] and ckpt["mfp"]["cache_keys"]["train"]


def test_resume_continues_from_the_saved_step(compose_cfg, tmp_path):
    out = tmp_path / "run"
    run(compose_cfg(["trainer.max_epochs=1"], output=out))
    first = torch.load(out / "checkpoints/last.ckpt", map_location="cpu", weights_only=True)
    run(compose_cfg(["trainer.max_epochs=2", "ckpt_path=last"], output=out))
    second = torch.load(out / "checkpoints/last.ckpt", map_location="cpu", weights_only=True)
    assert second["epoch"] > first["epoch"]
    assert second["global_step"] == 2 * first["global_step"]  # one more epoch, not two
    assert metrics(out)["epochs"] == 2


def test_resume_refuses_a_checkpoint_from_other_data(compose_cfg, tmp_path):
    from mfp.checkpoints import CheckpointMismatchError

    out = tmp_path / "run"
    run(compose_cfg([], output=out))
    with pytest.raises(CheckpointMismatchError, match="different train and val data"):
        run(compose_cfg(["ckpt_path=last", "trainer.max_epochs=2",
                         "data.source.outlier_rate=0.1"], output=out))


def test_damaged_checkpoint_is_refused_clearly(compose_cfg, tmp_path):
    from mfp.checkpoints import CheckpointMismatchError

    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointMismatchError, match="cannot read checkpoint"):
        run(compose_cfg(["task=eval", f"ckpt_path={bad}"]))


def test_eval_without_checkpoint_says_what_is_missing(compose_cfg):
    with pytest.raises(ValueError, match="ckpt_path"):
        run(compose_cfg(["task=eval"]))


def test_predict_writes_global_frame_predictions(compose_cfg, tmp_path):
    import numpy as np

    run(compose_cfg(["+experiment=baseline_cv", "task=predict"]))
    z = np.load(tmp_path / "run/predictions.npz")
    assert z["traj"].shape == (48, 6, 30, 2) and z["probs"].shape == (48, 6)
    assert np.abs(z["traj"]).max() > 100  # city-scale global coordinates, not the local frame


def test_wandb_logger_writes_an_offline_run(compose_cfg, tmp_path):
    # (fast_dev_run would swap the loggers for a dummy)
    run(compose_cfg(["logger=wandb", "+trainer.limit_train_batches=2", "callbacks=none"]))
    runs = list((tmp_path / "run" / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and any(runs[0].rglob("*.wandb"))


def test_two_job_multirun_writes_one_directory_per_job_and_tables_read_it(tmp_path, cache_dir):
    """Two table rows in one sweep, run in parallel by the joblib launcher, then tables.py."""
    import subprocess
    import sys

    args = ["-m", "+experiment=ablation_tsam,ablation_filter", "seed=1", "hydra/launcher=joblib",
            "hydra.launcher.n_jobs=2", *tiny(tmp_path, cache_dir), f"hydra.sweep.dir={tmp_path}/multi"]
    run_cli(args, cwd=tmp_path)
    jobs = sorted(p for p in (tmp_path / "multi").iterdir() if p.is_dir())
    assert len(jobs) == 2
    assert sorted(metrics(j)["run_name"] for j in jobs) == ["ablation_filter", "ablation_tsam"]
    assert all("val/minFDE_6" in metrics(j)["val"] for j in jobs)
    tables = Path(__file__).resolve().parents[2] / "experiments" / "tables.py"
    results = tmp_path / "RESULTS.md"
    proc = subprocess.run([sys.executable, str(tables), str(tmp_path / "multi"), "--results-md",
                           str(results)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for row in ("w/o frequency filter", "w/o TSAM"):
        assert row in proc.stdout
    text = results.read_text()
    assert "ablation_tsam" in text and "synthetic" in text.lower()


@pytest.mark.slow
def test_optuna_sweep_of_two_trials(tmp_path, cache_dir):
    args = ["-m", "hparams_search=optuna", "hydra.sweeper.n_trials=2",
            "hydra.sweeper.sampler.n_startup_trials=2", *tiny(tmp_path, cache_dir),
            f"hydra.sweep.dir={tmp_path}/optuna", "model.net.hidden=16"]
    run_cli(args, cwd=tmp_path, timeout=600)
    assert (tmp_path / "optuna" / "optimization_results.yaml").exists()


def test_plot_task_writes_scene_pngs(compose_cfg, tmp_path):
    run(compose_cfg(["+experiment=baseline_cv", "task=plot", "plot.num_scenes=4"]))
    plots = sorted((tmp_path / "run" / "plots").glob("*.png"))
    assert len(plots) == 5 and all(p.stat().st_size > 2_000 for p in plots)


def test_training_run_writes_learning_curves_and_validation_plots(compose_cfg, tmp_path):
    run(compose_cfg(["trainer.max_epochs=2"]))
    plots = tmp_path / "run" / "plots"
    assert (plots / "learning_curves.png").stat().st_size > 5_000
    assert (plots / "val_epoch_000.png").exists() and (plots / "val_epoch_001.png").exists()


def test_eval_under_corruption_changes_inputs_not_the_ground_truth(compose_cfg, tmp_path):
    run(compose_cfg(["+experiment=baseline_cv", "task=eval"], output=tmp_path / "clean"))
    run(compose_cfg(["+experiment=baseline_cv", "task=eval", "eval.corruption.outlier_rate=0.2",
                     "eval.corruption.noise_std=0.3"], output=tmp_path / "noisy"))
    clean, noisy = metrics(tmp_path / "clean"), metrics(tmp_path / "noisy")
    assert noisy["corruption"]["outlier_rate"] == 0.2
    # constant velocity reads the last displacement: noise hurts it
    assert noisy["val"]["val/minADE_6"] > clean["val"]["val/minADE_6"]


def test_bench_task_records_the_timed_checkpoint_for_table3(compose_cfg, tmp_path):
    """task=bench on a trained checkpoint: bench.json names the weights it timed, which is how
    experiments/tables.py finds the minFDE_6 that goes beside the latency in Table 3."""
    run(compose_cfg(["+trainer.fast_dev_run=true"], output=tmp_path / "train"))
    ckpt = next((tmp_path / "train" / "checkpoints").glob("*.ckpt"))
    run(compose_cfg([f"ckpt_path={ckpt}", "task=bench", "bench.iters=2", "bench.warmup=1",
                     "bench.batch_sizes=[1,2]", "bench.agents=null", "bench.scenes.num_scenes=8"],
                    output=tmp_path / "bench"))
    report = json.loads((tmp_path / "bench" / "bench.json").read_text())
    assert report["checkpoint"] == str(ckpt) and report["experiment"] == "mfp"
    assert set(report["batches"]) == {"1", "2"}
    record = metrics(tmp_path / "bench")  # every task writes its run record
    assert record["task"] == "bench" and record["status"] == "ok"
    assert record["report"] == str(tmp_path / "bench" / "bench.json")
    assert record["checkpoint"] == str(ckpt)
