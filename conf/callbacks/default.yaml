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
