# Argoverse 1 motion forecasting (mfp/data/sources/argoverse.py): the official CSVs.
# `python -m mfp.run data=argoverse data.root=/data/argoverse1` with the official layout
# root/{train,val,test_obs}/data/*.csv (test_obs has 20 observed steps and no futures).
_target_: mfp.data.datamodule.TrajectoryDataModule
root: null                   # the data set folder (or a .tar.xz of it); required
source:
  _target_: mfp.data.sources.argoverse.ArgoverseSource
  root: ${..root}
  splits: {train: train/data, val: val/data, test: test_obs/data}
  split_file: null           # JSON {split: [ids]} for a flat folder of <id>.csv instead
  unlabeled_splits: [test]   # splits without futures
  radius: 50.0               # neighbours: observed at the current step within this many metres
  max_neighbors: 64          # ... nearest first, at most this many (the AV counts, type "ego")
  min_target_hist: 20        # the AGENT must be observed at this many of the 20 history steps
  heading_min_dist: 0.5      # frame heading: displacement from the latest step at least this far (m; mfp/data/frames.py)
  files_per_unit: 64         # CSVs per preprocessing work unit
  on_error: raise            # raise | skip (skipped files are logged and listed under skip_report_dir)
  max_skip_fraction: 0.05    # on_error=skip: fail when more than this share of a split's files is bad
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
splits: {train: train, val: val, test: test, predict: test}
# Argoverse metric convention: K = 6, minADE of the best-endpoint mode, endpoint miss rate
convention: argoverse
ks: [1, 6]                    # Argoverse leaderboards report K = 1 (the most probable mode) beside K = 6
num_modes: 6
main_metric: val/minFDE_6
seed: ${seed}                # training order (size-bucketed batches)
