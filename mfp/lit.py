"""TrajectoryLitModule: the training logic around any model with the mfp output contract.

The network (MFPNet, the constant-velocity baseline, or anything returning `traj` [B, K, T_f, 2]
and `logits` [B, K] from a `SceneBatch`) holds the maths; this module holds the procedure:
the total loss and each of its terms logged per stage, the data set's metric collection per
stage (with per-manoeuvre breakdowns), AdamW with linear warm-up and cosine decay, and a guard
that stops training on a non-finite loss naming the scenes of the offending batch (or skips the
step, counted and logged, when `skip_nonfinite` is set).

Under DDP every rank takes the same decision at the same step: the non-finite flag is
all-reduced, and a skipped step still runs backward (on a zero loss, so the gradient
all-reduce of every rank meets) and then drops the gradients, so the optimizer leaves every
weight as it is; `training_step` never returns None. With a gradient scaler (fp16 mixed
precision) inf/NaN gradients are the scaler's ordinary overflow steps: it skips them and
lowers the scale, and only a non-finite *loss*, or gradients still non-finite at a loss scale
below 1, count as the model's failure. A non-finite validation metric while fitting raises
`ModelDivergedError` naming the epoch. Ranks that a launcher started die with it, and SIGTERM
stops every rank at once (`mfp.distributed`).
"""

from __future__ import annotations

import logging
import math
import random
import warnings
from collections.abc import Sequence

import lightning as L
import numpy as np
import torch
from torch import nn
from torchmetrics.aggregation import SumMetric

from mfp.data.batch import AGENT_TYPES, MANEUVERS, SceneBatch
from mfp.data.frames import to_global_frame_batch
from mfp.distributed import (
    any_rank,
    exit_with_parent,
    gather_objects,
    launched_by_parent,
    note_launcher,
    stop_on_sigterm,
)
from mfp.losses import TrajectoryLoss
from mfp.metrics.modules import ScoreSpread, build_metrics, window_ids

log = logging.getLogger(__name__)
# Below this `val/score_spread` (mean std of the mode probabilities over scenes) the scores are
# practically the same for every scene: seen on real Argoverse data (1e-4 to 4e-4) when a too high
# learning rate makes the encoders' outputs input-independent in the first few dozen steps; the
# same model trained at a quarter of that rate gives 0.02.
SCORE_SPREAD_WARNING = 1e-3

# Lightning's advice to sync epoch-level logs under DDP does not apply here: the metric values are
# reduced over ranks by torchmetrics before they are logged, and the training losses stay each
# rank's own (syncing them would add one all-reduce per loss term at every step).
warnings.filterwarnings("ignore", message=r"It is recommended to use `self.log\('(train|val|test)/")


class NonFiniteLossError(RuntimeError):
    """Training produced a NaN/inf loss or gradient; the message names the batch's scenes."""


class ModelDivergedError(RuntimeError):
    """A validation metric became NaN/inf while fitting: the model diverged at `epoch`."""

    def __init__(self, message: str, epoch: int):
        super().__init__(message)
        self.epoch = int(epoch)


def rng_states() -> dict:
    """Every random stream training draws from (torch CPU and CUDA, numpy, python `random`), in
    a form `torch.load(weights_only=True)` reads back (tensors, lists, numbers)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002 - the global stream
    version, internal, gauss_next = random.getstate()
    states = {"torch": torch.get_rng_state(),
              "numpy": [str(name), torch.from_numpy(np.asarray(keys, np.int64)), int(pos),
                        int(has_gauss), float(cached)],
              "python": [int(version), list(internal), gauss_next]}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_rng_states(states: dict) -> None:
    """Restore what `rng_states` captured."""
    torch.set_rng_state(states["torch"])
    name, keys, pos, has_gauss, cached = states["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))  # noqa: NPY002
    version, internal, gauss_next = states["python"]
    random.setstate((version, tuple(internal), gauss_next))
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def _scene_list(ids: Sequence[str], limit: int = 8) -> str:
    return ", ".join(ids[:limit]) + (" ..." if len(ids) > limit else "")


def warmup_cosine(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """LR multiplier: linear warm-up over `warmup` steps, then cosine decay to `min_ratio`."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


class TrajectoryLitModule(L.LightningModule):
    """Args:
        net: the network (`forward(batch) -> {'traj', 'logits', ('vel')}`).
        loss: the training objective (`mfp.losses.TrajectoryLoss`); None for parameter-free
            baselines, which are only evaluated.
        convention, ks: metric convention and reported K values of the data set.
        lr, weight_decay, betas: AdamW settings.
        warmup_steps: linear warm-up length (optimizer steps), or warmup_ratio of all steps.
        min_lr_ratio: final LR as a fraction of `lr` after cosine decay.
        skip_nonfinite: skip (and count) steps with a non-finite loss instead of stopping.
        group_metrics: also report metrics per manoeuvre label and per target agent type.
        window_metrics: also report Social-GAN's per-window best-of-K (`minADE_20_window`, ...;
            the data config's `window_metrics`, on for ETH/UCY).
    """

    def __init__(
        self,
        net: nn.Module,
        loss: TrajectoryLoss | None = None,
        convention: str = "argoverse",
        ks: Sequence[int] = (6,),
        lr: float = 1e-3,
        weight_decay: float = 1e-2,
        betas: Sequence[float] = (0.9, 0.999),
        warmup_steps: int | None = None,
        warmup_ratio: float = 0.05,
        min_lr_ratio: float = 0.01,
        skip_nonfinite: bool = False,
        group_metrics: bool = True,
        window_metrics: bool = False,
    ) -> None:
        super().__init__()
        note_launcher()  # before the trainer starts ranks: they die with this process
        self.save_hyperparameters(ignore=["net", "loss"], logger=False)
        self.net = net
        self.loss_fn = loss if loss is not None else TrajectoryLoss()
        # breakdowns by manoeuvre and by the target's agent type (metrics.json, dashboards, tables)
        groups = {"maneuver": MANEUVERS, "agent_type": AGENT_TYPES} if group_metrics else None
        self.val_metrics = build_metrics(convention, ks, prefix="val/", groups=groups,
                                         window_metrics=window_metrics)
        self.test_metrics = build_metrics(convention, ks, prefix="test/", groups=groups,
                                          window_metrics=window_metrics)
        # scenes each evaluation saw, summed over ranks: `val/num_scenes` in metrics.json
        self.scene_counts = nn.ModuleDict({"val": SumMetric(), "test": SumMetric()})
        # do the mode scores depend on the scene at all (`val/score_spread`, a diagnostic)
        modes = getattr(net, "num_modes", None)
        self.score_spread = (nn.ModuleDict({"val": ScoreSpread(modes), "test": ScoreSpread(modes)})
                             if isinstance(modes, int) and modes > 1 else None)
        self.skipped_steps = 0
        self._skip_step = False  # the current step's gradients are to be dropped
        self._total_steps = 1  # optimizer steps of the whole run (`configure_optimizers`)
        self._batch_ids: list[str] = []
        self._rng_to_restore: dict | None = None

    @property
    def trainable(self) -> bool:
        return any(p.requires_grad for p in self.net.parameters())

    def forward(self, batch: SceneBatch) -> dict[str, torch.Tensor]:
        return self.net(batch)

    # ----------------------------------------------------------------------------- steps
    def _losses(self, batch: SceneBatch, out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        # training passes its progress (evolving winner-takes-all anneals by it); evaluation
        # is plain winner-takes-all
        annealing = self.training and self.loss_fn.ewta_fraction > 0
        progress = self._progress() if annealing else 1.0
        return self.loss_fn(out, batch.fut, batch.fut_mask, progress)

    def _progress(self) -> float:
        """The fraction of training's optimizer steps done (what evolving WTA anneals by; the
        step count is the schedule's, `configure_optimizers`)."""
        return min(1.0, self.global_step / self._total_steps)

    def _log_losses(self, stage: str, losses: dict[str, torch.Tensor], batch_size: int) -> None:
        on_step, sync = stage == "train", stage != "train"
        self.log(f"{stage}/loss", losses["loss"], on_step=on_step, on_epoch=True,
                 batch_size=batch_size, prog_bar=True, sync_dist=sync)
        self.log_dict({f"{stage}/loss_{k}": v for k, v in losses.items() if k != "loss"},
                      on_step=on_step, on_epoch=True, batch_size=batch_size, sync_dist=sync)

    def setup(self, stage: str) -> None:
        # a rank that a launcher started dies with it (a killed launcher leaves no rank behind)
        if self.trainer.world_size > 1 and launched_by_parent(self.trainer.local_rank):
            exit_with_parent()

    def _stop_on_sigterm(self) -> None:
        # each trainer call has just installed Lightning's handlers; under DDP ours replace them
        if self.trainer.world_size > 1:
            procs = getattr(self.trainer.strategy.launcher, "procs", None) or []
            stop_on_sigterm([p.pid for p in procs if p.pid is not None])

    def on_validation_start(self) -> None:  # also the sanity check before training
        self._stop_on_sigterm()

    def on_test_start(self) -> None:
        self._stop_on_sigterm()

    def on_predict_start(self) -> None:
        self._stop_on_sigterm()

    def training_step(self, batch: SceneBatch, batch_idx: int) -> torch.Tensor:
        self._batch_ids = list(batch.scene_id)
        out = self.net(batch)
        losses = self._losses(batch, out)
        if self.loss_fn.ewta_fraction > 0:
            self.log("train/wta_winners", float(self.loss_fn.winners(out["traj"].shape[1],
                                                                    self._progress())),
                     on_step=True, batch_size=1)
        finite = bool(torch.isfinite(losses["loss"]))
        if not any_rank(not finite, self.device):
            self._log_losses("train", losses, batch.batch_size)
            return losses["loss"]
        here = None
        if not finite:
            terms = ", ".join(f"{k}={float(v):.4g}" for k, v in losses.items())
            rank = f"rank {self.global_rank}: " if self.trainer.world_size > 1 else ""
            here = f"{rank}batch {batch_idx} ({terms}); scenes: {_scene_list(batch.scene_id)}"
        reports = "; ".join(r for r in gather_objects(here) if r)
        self._nonfinite(f"non-finite training loss at epoch {self.current_epoch}, {reports}")
        self._skip_step = True
        return self._zero_loss()

    def _zero_loss(self) -> torch.Tensor:
        """0, reaching every trainable parameter: backward gives zero gradients everywhere, so
        DDP's gradient all-reduce runs on this rank as on the others."""
        return torch.stack([p.sum() for p in self.net.parameters() if p.requires_grad]).sum() * 0.0

    def _nonfinite(self, msg: str) -> None:
        """Stop with `msg`, or (skip_nonfinite) count, log and go on without this step."""
        if not self.hparams.skip_nonfinite:
            raise NonFiniteLossError(msg + ". Set trainer.skip_nonfinite=true to skip such "
                                     "steps, or lower model.lr / check these scenes.")
        self.skipped_steps += 1
        log.warning("skipping step: %s (%d skipped so far)", msg, self.skipped_steps)
        self.log("train/skipped_steps", float(self.skipped_steps), on_step=True, batch_size=1)

    def _grad_scaler(self):
        """The fp16 mixed-precision gradient scaler in use, or None."""
        scaler = getattr(self.trainer.precision_plugin, "scaler", None)
        return scaler if scaler is not None and scaler.is_enabled() else None

    def on_before_optimizer_step(self, optimizer) -> None:
        """A finite loss can still give NaN/inf gradients (an overflow in backward): stop naming
        the batch's scenes, or drop the gradients so the optimizer leaves every weight as it is.
        Runs before gradient clipping, which would spread one NaN over every parameter.

        The gradients are the same on every rank here (DDP all-reduced them), so the ranks
        agree without another collective. With a gradient scaler they are unscaled already,
        and non-finite ones make the scaler skip the step and halve its scale: only once the
        scale is below 1 (the gradients overflow unscaled) is that the model's failure.
        """
        if self._skip_step:  # a skipped non-finite loss: zero gradients, no step
            self._skip_step = False
            optimizer.zero_grad(set_to_none=True)
            return
        scaler = self._grad_scaler()
        if scaler is not None and scaler.get_scale() >= 1.0:
            return
        grads = [p.grad for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
        if not grads or all(bool(torch.isfinite(g).all()) for g in grads):
            return
        names = [n for n, p in self.named_parameters()
                 if p.grad is not None and not bool(torch.isfinite(p.grad).all())]
        scale = f" at loss scale {scaler.get_scale():.3g}" if scaler is not None else ""
        self._nonfinite(f"non-finite gradients{scale} at epoch {self.current_epoch}, step "
                        f"{self.global_step} (in {len(names)} parameters, first {names[:3]}); "
                        f"scenes: {_scene_list(self._batch_ids)}")
        optimizer.zero_grad(set_to_none=True)

    # ----------------------------------------------------------------------------- resuming
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """Every RNG state and the skip counter travel with the checkpoint, so a resumed run
        draws the same dropout masks as an uninterrupted one."""
        checkpoint["rng_states"] = rng_states()
        checkpoint["skipped_steps"] = int(self.skipped_steps)

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self._rng_to_restore = checkpoint.get("rng_states")
        self.skipped_steps = int(checkpoint.get("skipped_steps", 0))

    def on_train_start(self) -> None:
        self._stop_on_sigterm()
        # Restored here, not on load: after the sanity check and after the train loader's
        # iterator exists, the two things that happen on resume but not in an uninterrupted run.
        if self._rng_to_restore is not None:
            set_rng_states(self._rng_to_restore)
            self._rng_to_restore = None

    def _eval_step(self, stage: str, batch: SceneBatch, metrics) -> None:
        out = self.net(batch)
        if batch.fut is None:
            return
        self._log_losses(stage, self._losses(batch, out), batch.batch_size)
        probs = out["logits"].float().softmax(-1)
        window = window_ids(batch.scene_id) if self.hparams.window_metrics else None
        metrics.update(out["traj"].float(), batch.fut[:, 0].float(), probs=probs,
                       valid=batch.fut_mask[:, 0], maneuver=batch.maneuver,
                       agent_type=batch.agent_type[:, 0], window=window)
        self.scene_counts[stage].update(float(batch.batch_size))
        if self.score_spread is not None:
            self.score_spread[stage].update(probs)

    def validation_step(self, batch: SceneBatch, batch_idx: int) -> None:
        self._eval_step("val", batch, self.val_metrics)

    def test_step(self, batch: SceneBatch, batch_idx: int) -> None:
        self._eval_step("test", batch, self.test_metrics)

    def _log_metrics(self, stage: str, metrics) -> None:
        values = metrics.compute()  # MetricCollection flattens the per-group dicts
        scenes = self.scene_counts[stage].compute()
        self.scene_counts[stage].reset()
        metrics.reset()
        # computed values are reduced over ranks already: every rank decides alike
        # (overall metrics first, then the per-group breakdowns)
        bad = sorted((k for k, v in values.items() if not torch.isfinite(v)),
                     key=lambda k: (k.count("/"), k))
        if scenes > 0:
            values[f"{stage}/num_scenes"] = scenes
        if self.score_spread is not None:
            if scenes > 0:
                values[f"{stage}/score_spread"] = self.score_spread[stage].compute()
            self.score_spread[stage].reset()
        if bad and scenes > 0 and stage == "val" and self.trainer.state.fn == "fit":
            msg = (f"the model diverged at epoch {self.current_epoch}: validation "
                   f"{', '.join(f'{k}={float(values[k])}' for k in bad[:8])}"
                   f"{f' (and {len(bad) - 8} more)' if len(bad) > 8 else ''} are not finite. "
                   "Lower model.lr, keep "
                   "trainer.gradient_clip_val, or resume from an earlier checkpoint.")
            log.error(msg)
            raise ModelDivergedError(msg, self.current_epoch)
        if bad:  # evaluating a checkpoint: NaNs would poison dashboards and tables
            log.warning("%s metrics %s are not finite; left out", stage, bad)
        values = {k: v for k, v in values.items() if k not in bad}
        spread = values.get(f"{stage}/score_spread")
        if (spread is not None and stage == "val" and self.trainer.state.fn == "fit"
                and not self.trainer.sanity_checking and self.trainable
                and float(spread) < SCORE_SPREAD_WARNING):
            log.warning(
                "epoch %d: val/score_spread=%.4f, the mode scores are nearly the same for every "
                "scene: the network's outputs have stopped depending on its input (the K modes "
                "are fixed offsets). This happens when the learning rate is too high for the "
                "data (model.lr=2e-3 on av1_real); lower model.lr (1e-3 there, with "
                "model.warmup_ratio=0.2 and trainer.gradient_clip_val=null).", self.current_epoch, float(spread))
        self.log_dict(values, sync_dist=False)  # torchmetrics already reduced across ranks

    def on_validation_epoch_end(self) -> None:
        self._log_metrics("val", self.val_metrics)

    def on_test_epoch_end(self) -> None:
        self._log_metrics("test", self.test_metrics)

    def predict_step(self, batch: SceneBatch, batch_idx: int) -> dict:
        """Predictions of the target in the data set's global frame (float64), with probabilities."""
        out = self.net(batch)
        traj = to_global_frame_batch(out["traj"], batch.origin, batch.heading)
        return {"scene_id": batch.scene_id, "traj": traj.cpu(),
                "probs": out["logits"].float().softmax(-1).cpu(),
                "traj_local": out["traj"].float().cpu()}

    # ----------------------------------------------------------------------------- optimisation
    def configure_optimizers(self):
        params = [p for p in self.net.parameters() if p.requires_grad]
        if not params:
            return None
        hp = self.hparams
        # no weight decay on biases, norms and embeddings (standard for transformers)
        decay = [p for p in params if p.ndim >= 2]
        no_decay = [p for p in params if p.ndim < 2]
        opt = torch.optim.AdamW(
            [{"params": decay, "weight_decay": hp.weight_decay},
             {"params": no_decay, "weight_decay": 0.0}],
            lr=hp.lr, betas=tuple(hp.betas))
        total = self._total_steps = max(1, int(self.trainer.estimated_stepping_batches))
        warmup = hp.warmup_steps if hp.warmup_steps is not None else int(hp.warmup_ratio * total)
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda step: warmup_cosine(step, warmup, total, hp.min_lr_ratio))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
