# lightning.Trainer arguments. `skip_nonfinite` is mfp's own: it is taken out before the
# Trainer is built and makes steps with a NaN/inf loss be skipped and counted instead of stopping.
_target_: lightning.Trainer
default_root_dir: ${paths.output_dir}
max_epochs: 4
min_epochs: 1
accelerator: cpu
devices: 1
precision: 32-true
gradient_clip_val: 1.0
check_val_every_n_epoch: 1
log_every_n_steps: 10
deterministic: false
benchmark: false
enable_model_summary: true
enable_progress_bar: true
num_sanity_val_steps: 1
skip_nonfinite: false
# The data module shards batches by rank itself (mfp/data/datamodule.py: the same number of
# batches on every rank, each evaluation scene counted once); Lightning's own sampler would
# shard a second time.
use_distributed_sampler: false
