"""Which lateral outcomes a trained model's modes cover: left and right turns on validation scenes.

Usage: python benchmarks/mode_coverage.py CHECKPOINT [--lateral 2.0] [--split val]
  e.g. python benchmarks/mode_coverage.py logs/repro/av1_real/train/runs/<run>/checkpoints/last.ckpt

Winner-takes-all gives each mode the scenes it is closest to, so the K modes can settle on an
uneven share of the outcomes: on av1_real a run may keep one mode for left turns and none for
right turns. In the target frame (heading along +x, y to the left) this prints, per mode, the
mean endpoint y, its standard deviation over the scenes and the mean probability, and beside
the share of ground-truth endpoints more than `--lateral` metres to either side, the share of
scenes where at least one mode ends there. A side whose ground-truth share is well above its
covered share is missed on most of its scenes. The constant-velocity anchor's endpoint varies
over the scenes too; a mode whose spread is within `--fixed-margin` of the anchor's is counted
as fixed: an offset from the anchor that is the same in every scene.
"""

from __future__ import annotations

import argparse

import torch

from mfp.build import build_datamodule, build_net
from mfp.checkpoints import load_checkpoint, load_weights, saved_config
from mfp.model.baselines import recent_velocity


def lateral_coverage(end_y: torch.Tensor, gt_y: torch.Tensor, lateral: float) -> dict[str, float]:
    """end_y [N, K] the modes' endpoint y, gt_y [N] the ground truth's -> shares of the N scenes:
    `gt_left` / `gt_right` (ground truth beyond +lateral / -lateral) and `covered_left` /
    `covered_right` (some mode beyond it)."""
    return {
        "gt_left": float((gt_y > lateral).float().mean()),
        "gt_right": float((gt_y < -lateral).float().mean()),
        "covered_left": float((end_y > lateral).any(1).float().mean()),
        "covered_right": float((end_y < -lateral).any(1).float().mean()),
    }


def fixed_modes(end_y: torch.Tensor, anchor_y: torch.Tensor, margin: float) -> int:
    """end_y [N, K] the modes' endpoint y, anchor_y [N] the constant-velocity anchor's -> how
    many modes vary over the N scenes by less than the anchor's standard deviation + margin."""
    return int((end_y.std(0) < anchor_y.std() + margin).sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--lateral", type=float, default=2.0, help="metres to either side")
    parser.add_argument("--split", default="val", choices=("val", "test"))
    parser.add_argument("--fixed-margin", type=float, default=0.1,
                        help="metres of spread above the anchor's within which a mode is fixed")
    args = parser.parse_args()
    ckpt = load_checkpoint(args.checkpoint)
    cfg = saved_config(ckpt, args.checkpoint)
    dm = build_datamodule(cfg, roles=[args.split])
    dm.prepare_data()
    dm.setup("validate" if args.split == "val" else "test")
    net = build_net(cfg, dm)
    load_weights(net, args.checkpoint, ckpt=ckpt)
    net.eval()
    loader = dm.val_dataloader() if args.split == "val" else dm.test_dataloader()
    end_y, gt_y, anchor_y, probs = [], [], [], []
    with torch.no_grad():
        for batch in loader:
            out = net(batch)
            valid = batch.fut_mask[:, 0, -1]  # scenes whose last future step is observed
            end_y.append(out["traj"][valid, :, -1, 1])
            gt_y.append(batch.fut[valid, 0, -1, 1])
            v = recent_velocity(batch.hist, batch.hist_mask, net.cv_window)  # the anchor's
            anchor_y.append(v[valid, 1] * net.horizon[-1])
            probs.append(out["logits"][valid].softmax(-1))
    end, gt, anchor, p = (torch.cat(t) for t in (end_y, gt_y, anchor_y, probs))
    cov = lateral_coverage(end, gt, args.lateral)
    print(f"{len(gt)} {args.split} scenes with a final future step, K = {end.shape[1]}")
    print("  per mode, mean endpoint y (m): " + " ".join(f"{v:6.2f}" for v in end.mean(0).tolist()))
    print("  per mode, std over scenes (m): " + " ".join(f"{v:6.2f}" for v in end.std(0).tolist()))
    print(f"  constant-velocity anchor, std over scenes {float(anchor.std()):.2f} m: "
          f"{fixed_modes(end, anchor, args.fixed_margin)} modes within {args.fixed_margin:g} m "
          "of it (fixed offsets)")
    print("  per mode, mean probability:    " + " ".join(f"{v:6.3f}" for v in p.mean(0).tolist()))
    for side in ("left", "right"):
        print(f"  {side:5s} beyond {args.lateral:g} m: ground truth {cov['gt_' + side]:.3f} of "
              f"scenes, some mode there {cov['covered_' + side]:.3f}")


if __name__ == "__main__":
    main()
