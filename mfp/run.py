"""The entry point: `python -m mfp.run [task=train|eval|predict|bench|export] [overrides]`.

Reads like the procedure (lightning-hydra-template's shape): compose the config, seed, build the
data module, the network and its training module, the callbacks, the loggers and the trainer from
config, then run the task, write `metrics.json` into the run directory and return the metric a
sweeper optimises.

- train: fit (resuming with `ckpt_path=last` or a path), then validate and test the best
  checkpoint. A model without trainable parameters (the constant-velocity baseline) is not fitted:
  it is evaluated and writes the same metrics.json, so baselines sit beside learned models.
- eval: validate and test a checkpoint (`ckpt_path=...`; not needed for parameter-free models).
- predict: predictions of the predict split in the data set's global frame (`predictions.npz`,
  plus the data set's submission file where a writer exists).
- bench / export: latency protocol and deployable exports (mfp/bench.py, mfp/export.py).

Failures: train/eval/predict write `metrics.json` also when they raise (`status: failed` and the
`error`). A single run then re-raises; a multirun job logs the traceback to its `<task>.log` and
returns NaN instead, so the sweep's other jobs still run (Hydra's sweepers stop a sweep at a job
that raises) and experiments/tables.py marks the row. Resuming (`ckpt_path=last`) continues
bit-identically on CPU: checkpoints carry every RNG state and the position in the epoch's batch
order, and are written atomically (a kill never leaves a half-written last.ckpt).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import logging
import os
import subprocess
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("WANDB_MODE", "offline")  # no network at run time unless asked for
os.environ.setdefault("WANDB_SILENT", "true")

import hydra  # noqa: E402
import lightning as L  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

import mfp.config  # noqa: E402,F401  (registers the structured-config schemas)
from mfp.distributed import arm_launched_rank, gather_predictions, is_global_zero  # noqa: E402

log = logging.getLogger("mfp.run")
CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")


# ----------------------------------------------------------------------------- helpers
def git_revision() -> str:
    """`<sha>` or `<sha>-dirty` of the repository holding this package, or 'unknown'."""
    root = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def output_dir(cfg: DictConfig) -> Path:
    """The run directory: Hydra's output dir, or `paths.output_dir` when composed by hand."""
    if cfg.paths.get("output_dir"):
        return Path(cfg.paths.output_dir)
    from hydra.core.hydra_config import HydraConfig

    return Path(HydraConfig.get().runtime.output_dir)


def _accepted(target: str, values: dict) -> dict:
    """The subset of `values` that the class named by `target` accepts as keyword arguments."""
    cls = hydra.utils.get_class(target)
    params = inspect.signature(cls.__init__).parameters
    if any(p.kind == p.VAR_KEYWORD for p in params.values()):
        return values
    return {k: v for k, v in values.items() if k in params}


def build_net(cfg: DictConfig, datamodule) -> torch.nn.Module:
    """Instantiate `cfg.model.net` with the data set's timing and mode count filled in."""
    net_cfg = OmegaConf.to_container(cfg.model.net, resolve=True, enum_to_str=True)
    tm = datamodule.timing
    data_args = {"t_h": tm.t_hist, "t_f": tm.t_fut, "num_modes": datamodule.num_modes, "dt": tm.dt}
    net_cfg.update({k: v for k, v in _accepted(net_cfg["_target_"], data_args).items()
                    if k not in net_cfg or k in ("t_h", "t_f")})
    return hydra.utils.instantiate(net_cfg)


def future_scale(datamodule) -> list[float]:
    """Per-axis std of the targets' future positions in the training split (patch-loss scale)."""
    ds = datamodule.datasets.get("train")
    if ds is None or not ds.has_future:
        return [1.0, 1.0]
    rows = ds.offsets[:-1]  # the target is the first agent of each scene
    fut = np.asarray(ds.arrays["fut"][rows], np.float64)
    mask = np.asarray(ds.arrays["fut_mask"][rows], bool)
    std = fut[mask].std(axis=0)
    return [float(max(s, 1e-3)) for s in std]


def build_module(cfg: DictConfig, datamodule, net: torch.nn.Module):
    loss_cfg = OmegaConf.to_container(cfg.model.loss, resolve=True)
    if loss_cfg.get("scale") == "auto":
        loss_cfg["scale"] = future_scale(datamodule)
    if loss_cfg.get("dt") is None:  # absent or null: the data set's step
        loss_cfg["dt"] = datamodule.timing.dt
    loss = hydra.utils.instantiate(loss_cfg)
    module_cfg = OmegaConf.to_container(cfg.model, resolve=True, enum_to_str=True)
    module_cfg.pop("net"), module_cfg.pop("loss")
    cls = hydra.utils.get_class(module_cfg.pop("_target_"))
    return cls(net=net, loss=loss, convention=datamodule.convention, ks=list(datamodule.ks),
               skip_nonfinite=bool(cfg.trainer.get("skip_nonfinite", False)), **module_cfg)


def build_callbacks(cfg: DictConfig, run_info: dict) -> list:
    from mfp.callbacks import RunInfo

    callbacks = [hydra.utils.instantiate(c) for c in (cfg.get("callbacks") or {}).values()
                 if c is not None and "_target_" in c]
    callbacks.append(RunInfo(run_info))
    return callbacks


def build_loggers(cfg: DictConfig, out: Path, resume_id: str | None) -> list:
    loggers = []
    for name, lg in (cfg.get("logger") or {}).items():
        if lg is None or "_target_" not in lg:
            continue
        kwargs = {}
        if name == "wandb":
            kwargs["id"] = lg.get("id") or resume_id or _new_wandb_id(out)
            kwargs["resume"] = "allow"
        loggers.append(hydra.utils.instantiate(lg, **kwargs))
    return loggers


def _new_wandb_id(out: Path) -> str:
    """A unique run id per job, remembered in the run directory so a resume reuses it."""
    path = out / "wandb_id.txt"
    if path.exists():
        return path.read_text().strip()
    import uuid

    run_id = uuid.uuid4().hex[:12]
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(run_id)
    return run_id


def build_trainer(cfg: DictConfig, callbacks: list, loggers: list) -> L.Trainer:
    trainer_cfg = OmegaConf.to_container(cfg.trainer, resolve=True)
    trainer_cfg.pop("skip_nonfinite", None)
    from mfp.callbacks import AtomicCheckpointIO

    plugins = list(trainer_cfg.pop("plugins", None) or [])
    if not any("CheckpointIO" in str(p) for p in plugins):
        plugins.append(AtomicCheckpointIO())  # a kill never leaves a half-written last.ckpt
    return hydra.utils.instantiate(trainer_cfg, callbacks=callbacks, logger=loggers or False,
                                   plugins=plugins)


def resolve_ckpt(cfg: DictConfig, out: Path) -> str | None:
    """`last` means the last.ckpt of this run directory (or of `ckpt_path`'s run)."""
    ckpt = cfg.get("ckpt_path")
    if ckpt in (None, ""):
        return None
    if ckpt == "last":
        path = out / "checkpoints" / "last.ckpt"
        if not path.exists():
            raise FileNotFoundError(
                f"ckpt_path=last but {path} does not exist: resume needs the interrupted run's "
                "directory, e.g. `hydra.run.dir=<that run dir> ckpt_path=last`")
        return str(path)
    path = Path(ckpt)
    if not path.exists():
        raise FileNotFoundError(f"ckpt_path={ckpt} does not exist")
    return str(path)


def _scalars(metrics: list[dict] | None) -> dict[str, float]:
    out: dict[str, float] = {}
    for d in metrics or []:
        for k, v in d.items():
            out[k] = float(v)
    return out


def write_json(path: Path, payload: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True, default=str))
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- tasks
def run(cfg: DictConfig) -> float | None:
    """Run `cfg.task`; returns the value of `cfg.optimized_metric` where the task computes it.

    train/eval/predict always leave a `metrics.json` in the run directory, also when they raise:
    then with `status: failed` and the `error`, so a sweep's tables can mark the job.
    """
    started = time.perf_counter()
    arm_launched_rank()  # a DDP rank this run's launcher started dies with it
    if (cfg.get("runtime") or {}).get("tune_malloc", True):
        from mfp.runtime import tune_malloc

        tune_malloc()
    out = output_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.get("print_config", True):
        print(OmegaConf.to_yaml(cfg, resolve=True))
    task = str(cfg.task.value if hasattr(cfg.task, "value") else cfg.task)
    if task in ("bench", "export"):
        return _run_tool(cfg, task, out)
    result: dict[str, Any] = {"task": task, "run_name": cfg.run_name, "tags": list(cfg.tags),
                              "seed": int(cfg.seed), "status": "running"}
    loggers: list = []
    try:
        _run_task(cfg, task, out, result, loggers)
        result["status"] = "ok"
    except BaseException as err:
        from mfp.lit import ModelDivergedError

        result["status"] = "diverged" if isinstance(err, ModelDivergedError) else "failed"
        result["error"] = f"{type(err).__name__}: {err}"
        raise
    finally:
        result["wall_time_s"] = time.perf_counter() - started
        if is_global_zero():  # one writer per run, whatever the number of processes
            _learning_curves(out, str(cfg.data.get("main_metric") or cfg.get("optimized_metric")),
                             result)
            write_json(out / "metrics.json", result)
        _finish_loggers(loggers)
    metric = cfg.get("optimized_metric")
    for stage in ("val", "test"):
        if metric and metric in result.get(stage, {}):
            return float(result[stage][metric])
    return None


def _run_tool(cfg: DictConfig, task: str, out: Path) -> None:
    """task=bench / task=export: they write their own reports (bench.json, export files)."""
    L.seed_everything(cfg.seed, workers=True)
    datamodule = hydra.utils.instantiate(cfg.data, _recursive_=True)
    datamodule.prepare_data()
    datamodule.setup(None)
    net = build_net(cfg, datamodule)
    if task == "bench":
        from mfp.tasks import run_bench_task

        return run_bench_task(cfg, datamodule, net, out)
    from mfp.tasks import run_export_task

    return run_export_task(cfg, datamodule, net, out)


def _run_task(cfg: DictConfig, task: str, out: Path, result: dict, loggers: list) -> None:
    """train / eval / predict; fills `result` (what metrics.json says) and `loggers` as it goes."""
    L.seed_everything(cfg.seed, workers=True)
    datamodule = hydra.utils.instantiate(cfg.data, _recursive_=True)
    corruption = _corruption(cfg, datamodule)
    if corruption is not None:
        datamodule.corruption = corruption
        result["corruption"] = OmegaConf.to_container(cfg.eval.corruption, resolve=True)
    datamodule.prepare_data()
    datamodule.setup("fit" if task == "train" else None)
    net = build_net(cfg, datamodule)
    module = build_module(cfg, datamodule, net)
    from mfp.callbacks import cache_keys

    run_info = {"config": OmegaConf.to_yaml(cfg, resolve=True), "git_revision": git_revision(),
                "cache_keys": cache_keys(datamodule), "run_name": cfg.run_name}
    result.update({"git_revision": run_info["git_revision"],
                   "parameters": sum(p.numel() for p in module.net.parameters()),
                   "trainable_parameters": sum(p.numel() for p in module.net.parameters()
                                               if p.requires_grad),
                   "data": {"source": datamodule.source.name,
                            "convention": datamodule.convention,
                            "ks": list(datamodule.ks),
                            "timing": dataclasses.asdict(datamodule.timing)},
                   "cache_keys": run_info["cache_keys"]})
    ckpt = resolve_ckpt(cfg, out)
    if ckpt is not None:
        from mfp.callbacks import check_checkpoint

        resume_info = check_checkpoint(ckpt, run_info, module)
    else:
        resume_info = {}
    callbacks = build_callbacks(cfg, run_info)
    loggers.extend(build_loggers(cfg, out, resume_info.get("wandb_id")))
    trainer = build_trainer(cfg, callbacks, loggers)
    if task == "train":
        eval_ckpt = None
        if module.trainable:
            fit_started = time.perf_counter()
            try:
                trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt)
            finally:
                result["skipped_nonfinite_steps"] = int(module.skipped_steps)
            result["fit_time_s"] = time.perf_counter() - fit_started
            result["epochs"] = int(trainer.current_epoch)
            best = getattr(trainer.checkpoint_callback, "best_model_path", "") or None
            eval_ckpt = best
            result["best_checkpoint"] = best
        result.update(_evaluate(trainer, module, datamodule, eval_ckpt))
    elif task == "eval":
        if module.trainable and ckpt is None:
            raise ValueError("task=eval needs ckpt_path=<checkpoint> for a trained model "
                             "(only parameter-free baselines such as model=cv run without)")
        result["checkpoint"] = ckpt
        result.update(_evaluate(trainer, module, datamodule, ckpt))
    elif task == "predict":
        if module.trainable and ckpt is None:
            raise ValueError("task=predict needs ckpt_path=<checkpoint>")
        result.update(_predict(trainer, module, datamodule, ckpt, out))
    elif task == "plot":
        if module.trainable and ckpt is None:
            raise ValueError("task=plot needs ckpt_path=<checkpoint> for a trained model "
                             "(random weights would be plotted otherwise)")
        if is_global_zero():
            result.update(_plot(cfg, module, datamodule, ckpt, out))
    else:
        raise ValueError(f"task={task} is not one of train, eval, predict, plot, bench, export")


def _corruption(cfg: DictConfig, datamodule):
    """`eval.corruption` as the evaluation loaders' collate, or None when it is off."""
    spec = (cfg.get("eval") or {}).get("corruption")
    if not spec:
        return None
    from mfp.data.corruption import Corruption

    corruption = Corruption(dt=datamodule.timing.dt, **OmegaConf.to_container(spec, resolve=True))
    return corruption if corruption.active else None


def _evaluate(trainer, module, datamodule, ckpt) -> dict:
    kw = {"ckpt_path": ckpt} if ckpt else {}
    val = _scalars(trainer.validate(module, datamodule=datamodule, verbose=False, **kw))
    out = {"val": val}
    if "test" in datamodule.datasets or datamodule.splits.get("test"):
        try:
            datamodule.setup("test")
        except (KeyError, FileNotFoundError) as err:  # the source has no test split
            log.info("no test split: %s", err)
            return out
        if datamodule.datasets["test"].has_future:
            out["test"] = _scalars(trainer.test(module, datamodule=datamodule, verbose=False, **kw))
    return out


SUBMISSION_FILES = {  # source name -> (writer in mfp.data.writers, file name)
    "argoverse": ("write_argoverse_h5", "submission.h5"),
    "nuscenes": ("write_nuscenes_json", "submission.json"),
    "av2": ("write_av2_parquet", "submission.parquet"),
}


def _predict(trainer, module, datamodule, ckpt, out: Path) -> dict:
    """Global-frame predictions of the predict split, and the data set's submission file."""
    kw = {"ckpt_path": ckpt} if ckpt else {}
    batches = trainer.predict(module, datamodule=datamodule, **kw)
    if batches is None:  # spawn strategies hand no predictions back to the launching process
        raise ValueError(f"task=predict cannot collect predictions under "
                         f"{type(trainer.strategy).__name__} (a spawn strategy); use "
                         "trainer.strategy=ddp (trainer=ddp, trainer=ddp_cpu) or one device")
    ids = [s for b in batches for s in b["scene_id"]]
    traj = torch.cat([b["traj"] for b in batches]).numpy()
    probs = torch.cat([b["probs"] for b in batches]).numpy()
    ids, traj, probs = gather_predictions(ids, traj, probs)
    result = {"num_predictions": len(ids)}
    if not is_global_zero():
        return result
    path = out / "predictions.npz"
    np.savez(path, scene_id=np.array(ids), traj=traj, probs=probs)
    result["predictions"] = str(path)
    name = getattr(datamodule.source, "name", "")
    if name in SUBMISSION_FILES:
        from mfp.data import writers

        fn, filename = SUBMISSION_FILES[name]
        result["submission"] = str(getattr(writers, fn)(out / filename, ids, traj, probs))
    return result


def _plot(cfg: DictConfig, module, datamodule, ckpt, out: Path) -> dict:
    """A grid of scenes with predictions and one PNG per scene, balanced over manoeuvres."""
    from mfp import viz
    from mfp.callbacks import load_checkpoint

    if ckpt is not None:
        module.load_state_dict(load_checkpoint(ckpt)["state_dict"])
    pcfg = cfg.get("plot") or {}
    role = {"train": "train", "test": "test"}.get(pcfg.get("split", "val"), "val")
    ds = datamodule.dataset(role)
    idx = viz.choose_examples(ds, int(pcfg.get("num_scenes", 16)), seed=int(pcfg.get("seed", 0)))
    batch = ds.__getitems__(idx)
    if datamodule.corruption is not None and datamodule.corruption.active:
        batch = datamodule.corruption(batch)
    module.eval()
    with torch.no_grad():
        pred = module.net(batch)
    items = viz.batch_items(batch, pred)
    files = [str(viz.save(viz.plot_grid(items, cols=int(pcfg.get("cols", 4)),
                                        suptitle=f"{cfg.run_name}: {role} scenes"),
                          out / "plots" / "scenes.png"))]
    for item, sid in zip(items, batch.scene_id):
        fig = viz.plot_grid([item], cols=1, size=4.5)
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in sid)
        files.append(str(viz.save(fig, out / "plots" / f"scene_{safe}.png")))
    return {"plots": files}


def _learning_curves(out: Path, main_metric: str, result: dict) -> None:
    """Learning curves from the CSV log of this run (if it logged one while training)."""
    csv_path = out / "csv" / "metrics.csv"
    if result.get("task") != "train" or not csv_path.exists():
        return
    from mfp import viz

    try:
        result["learning_curves"] = str(viz.plot_learning_curves(
            csv_path, out / "plots" / "learning_curves.png", main_metric))
    except Exception as err:  # noqa: BLE001 - a plot must never cost the run its metrics.json
        log.warning("learning curves not plotted: %s", err)


def _finish_loggers(loggers: list) -> None:
    """Close each dashboard run so the next multirun job starts a fresh one."""
    for lg in loggers:
        if type(lg).__name__ == "WandbLogger":
            try:
                import wandb

                wandb.finish()
            except Exception as err:  # noqa: BLE001 - never lose metrics.json to a logger
                log.warning("wandb.finish failed: %s", err)
        else:
            try:
                lg.finalize("success")
            except Exception as err:  # noqa: BLE001
                log.warning("closing logger %s failed: %s", type(lg).__name__, err)


def _in_multirun() -> bool:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    try:
        return HydraConfig.get().mode == RunMode.MULTIRUN
    except ValueError:  # no Hydra config: called as a function
        return False


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def main(cfg: DictConfig) -> float | None:
    """A single run raises on failure. A multirun job that raises is logged (with its traceback,
    in the job's <task>.log), recorded in its metrics.json (`status: failed`, `error`) and
    returns NaN, so the sweep's other jobs still run and keep their results (a sweeper such as
    Optuna records the trial as failed); experiments/tables.py marks its row failed."""
    if not _in_multirun():
        return run(cfg)
    try:
        return run(cfg)
    except Exception as err:  # noqa: BLE001 - one failed job must not end the sweep
        log.exception("this job failed (%s: %s); the sweep's other jobs go on", type(err).__name__,
                      err)
        return float("nan")


if __name__ == "__main__":
    main()
