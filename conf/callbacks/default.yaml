# Checkpoints on the data set's main metric (plus last.ckpt for resuming), early stopping,
# learning-rate monitor, rich progress bar, and mfp's run-info (config, git, cache key) in
# every checkpoint.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch_{epoch:03d}"
  monitor: ${data.main_metric}
  mode: min
  save_last: true
  save_top_k: 1
  auto_insert_metric_name: false
  enable_version_counter: false   # step_checkpoint writes the same last.ckpt: overwrite, never last-v1
# Mid-epoch checkpoints for pre-emptible jobs: every `every_n_train_steps` optimizer steps the
# latest state (weights, optimizer, every RNG state, the position in the epoch's batch order)
# goes to last.ckpt, so `ckpt_path=last` loses at most that many steps. null: only at epoch ends.
step_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  every_n_train_steps: null
  every_n_epochs: 0          # epoch ends are model_checkpoint's
  save_top_k: 0
  save_last: true
  enable_version_counter: false
early_stopping:
  _target_: lightning.pytorch.callbacks.EarlyStopping
  monitor: ${data.main_metric}
  patience: 10
  mode: min
  check_finite: true
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: epoch
progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
  leave: false
plot_val_scenes:
  _target_: mfp.callbacks.PlotValidationScenes
  dirpath: ${paths.output_dir}/plots
  every_n_epochs: 2
  num_scenes: 8
