# Weights & Biases, offline by default (no network at run time): runs are written under the
# run directory and can be uploaded later with `wandb sync <run dir>/wandb/offline-run-*`.
# Set logger.wandb.offline=false to log online. Each job gets its own run id.
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  project: mfp
  name: ${run_name}
  save_dir: ${paths.output_dir}
  offline: true
  id: null               # null: a new unique id per job (resume reuses the run's id)
  group: ${run_name}
  tags: ${tags}
  log_model: false
  job_type: ${task}
