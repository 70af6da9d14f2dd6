"""The best scene-independent predictor: K fixed offsets from the constant-velocity anchor.

Usage: python benchmarks/fixed_anchors.py [HYDRA OVERRIDES ...] [--modes 6] [--restarts 5]
  e.g. python benchmarks/fixed_anchors.py +experiment=av1_real

The network predicts offsets from the target's constant-velocity extrapolation (`cv_anchor`).
A network that ignores its input can at best output the same K offset trajectories for every
scene; under winner-takes-all training those are the K-means centres of the training futures'
offsets (each mode moves to the mean of the scenes it wins). This script fits them with Lloyd's
algorithm (best of `--restarts` random starts, whole trajectories) on the training split and
reports minADE_K / minFDE_K on the validation split, in the data set's metric convention
(Argoverse: the mode with the best endpoint). A trained model that validates near this figure
has not learnt to use the scene: its per-mode offsets barely vary across scenes.
"""

from __future__ import annotations

import argparse

import torch

from mfp.build import build_datamodule, compose_config
from mfp.metrics.functional import min_ade, min_fde
from mfp.model.baselines import ConstantVelocity


def kmeans(x: torch.Tensor, k: int, restarts: int = 5, iters: int = 100,
           seed: int = 0) -> torch.Tensor:
    """Lloyd's K-means of the rows of `x` [N, F] -> centres [k, F], the lowest mean distance to
    the nearest centre over `restarts` starts from k distinct random rows."""
    g = torch.Generator().manual_seed(seed)
    best, best_cost = None, float("inf")
    for _ in range(restarts):
        centres = x[torch.randperm(len(x), generator=g)[:k]].clone()
        for _ in range(iters):
            assign = torch.cdist(x, centres).argmin(1)
            moved = torch.stack([x[assign == j].mean(0) if bool((assign == j).any()) else centres[j]
                                 for j in range(k)])
            if torch.equal(moved, centres):
                break
            centres = moved
        cost = float(torch.cdist(x, centres).min(1).values.mean())
        if cost < best_cost:
            best, best_cost = centres, cost
    return best


def cv_offsets(loader, window: int, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The targets' futures minus their constant-velocity extrapolation [N, T_f, 2] (the
    `ConstantVelocity` baseline, which the network's anchor equals) and the future masks
    [N, T_f], over every batch of `loader`."""
    offsets, masks, cv = [], [], None
    for batch in loader:
        if cv is None:
            cv = ConstantVelocity(batch.fut.shape[2], dt=dt, window=window)
        offsets.append(batch.fut[:, 0] - cv(batch)["traj"][:, 0])
        masks.append(batch.fut_mask[:, 0])
    return torch.cat(offsets), torch.cat(masks)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="Hydra overrides (data set, model)")
    parser.add_argument("--modes", type=int, default=None, help="K (default: the data config's)")
    parser.add_argument("--restarts", type=int, default=5)
    args = parser.parse_args()
    cfg = compose_config(args.overrides)
    dm = build_datamodule(cfg)
    dm.setup("fit")
    k = args.modes or dm.num_modes
    window, dt = int(cfg.model.net.get("cv_window", 5)), dm.timing.dt
    train, train_mask = cv_offsets(dm.train_dataloader(), window, dt)
    train = train[train_mask.all(-1)]  # centres from complete futures only
    centres = kmeans(train.flatten(1), k, args.restarts).view(k, *train.shape[1:])
    val, val_mask = cv_offsets(dm.val_dataloader(), window, dt)
    val = val[val_mask.all(-1)]
    pred = centres.expand(len(val), *centres.shape)  # [N, K, T_f, 2], the same for every scene
    best_by = "fde" if dm.convention == "argoverse" else "ade"
    print(f"fixed offsets from constant velocity, K = {k}, fitted on {len(train)} training "
          f"futures, scored on {len(val)} complete validation futures:")
    print(f"  minADE_{k} {float(min_ade(pred, val, k, best_by=best_by)):.3f}   minFDE_{k} "
          f"{float(min_fde(pred, val, k)):.3f}   (constant velocity alone: minFDE "
          f"{float(min_fde(torch.zeros_like(val)[:, None], val, 1)):.3f})")


if __name__ == "__main__":
    main()
