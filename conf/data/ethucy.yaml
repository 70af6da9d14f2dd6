# ETH/UCY pedestrians (mfp/data/sources/ethucy.py): the Social-GAN leave-one-out folds,
# root/<fold>/{train,val,test}/*.txt; 2.5 Hz, 8 observed + 12 future, every pedestrian present
# over the whole 20-frame window is a target scene.
# `python -m mfp.run data=ethucy data.root=../shared/data/eth_ucy_sgan_splits data.fold=hotel`
_target_: mfp.data.datamodule.TrajectoryDataModule
root: null
fold: eth                    # eth | hotel | univ | zara1 | zara2: the held-out test scene
source:
  _target_: mfp.data.sources.ethucy.EthUcySource
  root: ${..root}
  fold: ${..fold}
  min_ped: 1                 # Social-GAN: a window needs more than this many full-window pedestrians
  radius: null
  max_neighbors: 64
  windows_per_unit: 256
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
# best-of-20 ADE/FDE, two conventions. minADE_20 / minFDE_20: the minimum over the 20 modes per
# target pedestrian (Trajectron++ / AgentFormer; the nuscenes convention's independent minima).
# minADE_20_window / minFDE_20_window (window_metrics): Social-GAN's evaluate_model, the minimum
# over samples of the errors summed over a window's pedestrians, divided by the pedestrians: stricter.
convention: nuscenes
window_metrics: true
ks: [20]
num_modes: 20
main_metric: val/minADE_20
seed: ${seed}                # training order (size-bucketed batches)
