# Argoverse 2 motion forecasting (mfp/data/sources/av2.py): scenario parquet files,
# root/{train,val,test}/<scenario_id>/scenario_<scenario_id>.parquet; 10 Hz, 50 observed + 60
# future, the focal track is the target. `python -m mfp.run data=av2 data.root=/data/av2`
_target_: mfp.data.datamodule.TrajectoryDataModule
root: null
source:
  _target_: mfp.data.sources.av2.Av2Source
  root: ${..root}
  splits: {train: train, val: val, test: test}
  unlabeled_splits: [test]
  radius: 50.0
  max_neighbors: 64
  files_per_unit: 64
  on_error: raise
  max_skip_fraction: 0.05
  skip_report_dir: ${paths.cache_dir}/skipped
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
convention: argoverse
ks: [1, 6]                    # Argoverse leaderboards report K = 1 (the most probable mode) beside K = 6
num_modes: 6
main_metric: val/minFDE_6
seed: ${seed}                # training order (size-bucketed batches)
