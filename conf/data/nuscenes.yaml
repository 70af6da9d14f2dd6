# nuScenes prediction (mfp/data/sources/nuscenes.py): the v1.0 JSON tables and the map
# expansion's maps/prediction/prediction_scenes.json (scene name -> challenge tokens), split as
# nuscenes-devkit's get_prediction_challenge_split does; 2 Hz, 4 past + current, 12 future.
#   python -m mfp.run data=nuscenes data.root=/data/nuscenes
#   python -m mfp.run data=nuscenes data.root=/data/nuscenes data.source.version=v1.0-mini
_target_: mfp.data.datamodule.TrajectoryDataModule
root: null
source:
  _target_: mfp.data.sources.nuscenes.NuScenesSource
  root: ${..root}
  version: v1.0-trainval
  # data-module split -> challenge split; null: by version (v1.0-trainval: train / train_val /
  # val, v1.0-mini: mini_train / mini_val / mini_val)
  splits: null
  neighbor_categories: [vehicle., human.]             # annotations that count as agents
  radius: null
  max_neighbors: 64
  heading: annotation        # annotation: the target box's yaw; motion: from positions
  tokens_per_unit: 256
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
# nuScenes metric convention: K = 5 and 10, independent minima, miss when max error >= 2 m
convention: nuscenes
ks: [5, 10]
num_modes: 10
main_metric: val/minADE_10
seed: ${seed}                # training order (size-bucketed batches)
