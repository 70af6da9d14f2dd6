"""A training module that sees a NaN loss on one DDP rank only, for the multi-process tests
(named on the command line as `model._target_=tasks.poisoned.NaNLossOnOneRank`)."""

from __future__ import annotations

from mfp.lit import TrajectoryLitModule


class NaNLossOnOneRank(TrajectoryLitModule):
    """`TrajectoryLitModule` whose training loss is NaN at batch 1 of epoch 0 on rank
    `nan_rank`, and everywhere else exactly the real one."""

    def __init__(self, *args, nan_rank: int = 1, **kwargs):
        super().__init__(*args, **kwargs)
        self.nan_rank = int(nan_rank)
        self._poison = False

    def training_step(self, batch, batch_idx):
        self._poison = (self.global_rank == self.nan_rank and self.current_epoch == 0
                        and batch_idx == 1)
        return super().training_step(batch, batch_idx)

    def _losses(self, batch, out):
        losses = super()._losses(batch, out)
        if self.training and self._poison:
            return {**losses, "loss": losses["loss"] * float("nan")}
        return losses
