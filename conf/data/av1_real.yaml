# The small real Argoverse 1 benchmark ("av1-real"): the 3,000 real sequences of
# shared/data/argoverse1_dev/ with its train/val split (ids shipped in
# mfp/data/sources/splits/av1_real.json; the CSVs stay outside the repository).
# `data.root` may be the archive itself (argoverse1_dev.tar.xz, unpacked once into the cache
# directory) or the folder it was unpacked to:
#   python -m mfp.run data=av1_real data.root=../shared/data/argoverse1_dev/argoverse1_dev.tar.xz
# There is no test split here (the held-out one is kept elsewhere): test/predict use val.
_target_: mfp.data.datamodule.TrajectoryDataModule
root: null
source:
  _target_: mfp.data.sources.argoverse.ArgoverseSource
  root: ${..root}
  split_file: av1_real       # mfp/data/sources/splits/av1_real.json: {train: [2600 ids], val: [400 ids]}
  unlabeled_splits: []
  radius: 50.0
  max_neighbors: 64
  min_target_hist: 20
  heading_min_dist: 0.5      # frame heading from the latest step at least this far (m); the av1_real recipe uses 2.0
  files_per_unit: 64
  on_error: raise
  max_skip_fraction: 0.05
  skip_report_dir: ${paths.cache_dir}/skipped
  extract_dir: ${paths.cache_dir}/extracted
cache_dir: ${paths.cache_dir}
batch_size: 64
eval_batch_size: 128
num_workers: 0
preprocess_workers: 4
augment_rotation: false
augment_mirror: 0.0          # P(mirror a training scene: y -> -y in the target frame), mfp/data/augment.py
extra_targets: null          # +data/extra_targets=all: well-observed neighbours as extra training targets
verify: full
splits: {train: train, val: val, test: val, predict: val}
convention: argoverse
ks: [1, 6]                    # Argoverse leaderboards report K = 1 (the most probable mode) beside K = 6
num_modes: 6
main_metric: val/minFDE_6
seed: ${seed}                # training order (size-bucketed batches)
