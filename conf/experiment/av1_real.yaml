# @package _global_
# The small real Argoverse 1 benchmark that ships beside the repository (3,000 real sequences,
# train 2,600 / val 400; see ../shared/data/README.md). Not comparable to published Argoverse
# numbers, which train on about 206,000 sequences.
#   python -m mfp.run +experiment=av1_real          (data.root defaults to the shared archive)
#
# The recipe (measured in experiments/RESULTS.md): the frame's heading from the target's last
# 2 m of motion (the reader's default, 0.5 m, is one or two 10 Hz steps, whose position noise
# tilts the frame by ~0.06 rad on average), batches of 16 and a peak learning rate of 1e-3
# reached after a 20 % warm-up, no gradient clipping, 24 epochs (3,900 steps). The default
# 2e-3 makes the network input-independent on this data within the first ~40 steps: every scene
# then gets the same six offsets from the constant-velocity anchor and the same scores
# (`val/score_spread` ~1e-4; the run warns), and minFDE_6 stalls near 3.2 m. At 5e-4 with the
# default clipping (norm 1.0, which rescales nearly every step of this model), about one seed in
# three stays on that plateau for the whole run; with the longer warm-up and without clipping,
# each of the three seeds tried left it by epoch 3. In single-seed trials, neighbours as extra
# targets (with mirroring) and mirroring alone were behind the plain recipe at equal compute, so
# neither is part of it yet.
defaults:
  - override /data: av1_real

data:
  root: ${oc.env:MFP_AV1_REAL,../shared/data/argoverse1_dev/argoverse1_dev.tar.xz}
  batch_size: 16
  source:
    heading_min_dist: 2.0
model:
  lr: 1.0e-3
  warmup_ratio: 0.2
  net:
    patch_len: 4
    patch_stride: 2
trainer:
  max_epochs: 24
  gradient_clip_val: null
# No early stopping within the schedule (the NaN guard stays): most of the gain comes while the
# cosine schedule decays (epochs 14-24), and a run that sits near 2.9-3.2 m for 10 epochs first
# was stopped by the default patience before it; see experiments/RESULTS.md.
callbacks:
  early_stopping:
    patience: ${trainer.max_epochs}

run_name: av1_real
tags: [table1, av1_real, real_data]
