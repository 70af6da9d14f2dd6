# The embedded default: procedurally generated driving scenes (mfp/data/sources/synthetic.py).
# Sizes are chosen so `python -m mfp.run` trains the full model in a few minutes on 2 CPU cores.
_target_: mfp.data.datamodule.TrajectoryDataModule
source:
  _target_: mfp.data.sources.synthetic.SyntheticSource
  preset: argoverse          # argoverse: 10 Hz, 20 observed + 30 future; nuscenes: 2 Hz, 5 + 12
  seed: 0                    # the data set's own seed (independent of the training seed)
  num_scenes:
    train: 6000
    val: 1000
    test: 1000
  outlier_rate: 0.03         # fraction of observed history steps hit by a 1-4 m spike
  late_entry_rate: 0.25      # fraction of neighbours that enter after the first history step
  hard_brake_prob: 0.30      # scenes with a hard-braking vehicle ahead of the target
cache_dir: ${paths.cache_dir}
batch_size: 64
eval_batch_size: 128
num_workers: 0               # memory-mapped caches batch in the main process at >100k scenes/s
preprocess_workers: 2
augment_rotation: false
augment_mirror: 0.0          # P(mirror a training scene: y -> -y in the target frame), mfp/data/augment.py
extra_targets: null          # +data/extra_targets=all: well-observed neighbours as extra training targets
verify: full
# metric convention and modes: Argoverse-style evaluation (K = 6, best mode by endpoint)
convention: argoverse
ks: [6]
num_modes: 6
main_metric: val/minFDE_6
seed: ${seed}                # training order (size-bucketed batches); the scenes use source.seed
