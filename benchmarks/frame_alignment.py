"""How well the target-centric frame lines up with the target's motion, per heading rule.

Usage: python benchmarks/frame_alignment.py [HYDRA OVERRIDES ...] [--split val] [--min-speed 2]
  e.g. python benchmarks/frame_alignment.py +experiment=av1_real data.source.heading_min_dist=0.5
       python benchmarks/frame_alignment.py +experiment=av1_real data.source.heading_min_dist=2.0

The frame's +x axis is the target's heading, estimated from its own positions (Argoverse 1 has
no yaw): the displacement from the latest observed step at least `heading_min_dist` metres away
(`mfp.data.frames.estimate_headings`). Over a short baseline the position noise of real tracks
tilts that axis; the network then sees, and must predict, futures rotated by the tilt. For the
moving targets of the split (mean speed over the last 5 observed steps above `--min-speed` m/s)
this prints, in the frame, the angle of that recent velocity (0 for a frame along the motion),
the angle of the position 1 s ahead, and the share of futures that end more than `--lateral`
metres to either side (the lateral spread the modes must cover).
"""

from __future__ import annotations

import argparse

import torch

from mfp.build import build_datamodule, compose_config


def angle_stats(vectors: torch.Tensor) -> tuple[float, float]:
    """vectors [N, 2] -> (mean |angle|, std of the angle) against +x, radians."""
    angle = torch.atan2(vectors[:, 1], vectors[:, 0])
    return float(angle.abs().mean()), float(angle.std())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. +experiment=av1_real")
    parser.add_argument("--split", default="val", choices=("train", "val"))
    parser.add_argument("--min-speed", type=float, default=2.0, help="m/s")
    parser.add_argument("--lateral", type=float, default=2.0, help="metres to either side")
    args = parser.parse_args()
    cfg = compose_config(args.overrides)
    dm = build_datamodule(cfg, roles=[args.split])
    dm.prepare_data()
    dm.setup("fit" if args.split == "train" else "validate")
    loader = dm.train_dataloader() if args.split == "train" else dm.val_dataloader()
    hist, fut = [], []
    for batch in loader:
        hist.append(batch.hist[:, 0])
        fut.append(batch.fut[:, 0])
    hist, fut = torch.cat(hist), torch.cat(fut)
    recent = hist[:, -5:, 2:4].mean(1)
    moving = recent.norm(dim=-1) > args.min_speed
    one_second = round(1.0 / dm.timing.dt) - 1
    vel_mean, vel_std = angle_stats(recent[moving])
    ahead_mean, ahead_std = angle_stats(fut[moving, one_second])
    end_y = fut[:, -1, 1]
    print(f"heading_min_dist={cfg.data.source.heading_min_dist} m, {args.split}: "
          f"{int(moving.sum())} of {len(hist)} targets moving faster than {args.min_speed:g} m/s")
    print(f"  recent velocity in the frame: mean |angle| {vel_mean:.4f} rad, std {vel_std:.4f}")
    print(f"  position 1 s ahead:           mean |angle| {ahead_mean:.4f} rad, std {ahead_std:.4f}")
    print(f"  futures ending beyond {args.lateral:g} m: left {float((end_y > args.lateral).float().mean()):.3f}, "
          f"right {float((end_y < -args.lateral).float().mean()):.3f} (all {len(hist)} targets)")


if __name__ == "__main__":
    main()
