# Run and sweep directories: one directory per run, one numbered subdirectory per multirun job
# (each job's overrides are in its .hydra/overrides.yaml and its metrics.json).
run:
  dir: ${paths.log_dir}/${task}/runs/${now:%Y-%m-%d_%H-%M-%S}_${run_name}
sweep:
  dir: ${paths.log_dir}/${task}/multiruns/${now:%Y-%m-%d_%H-%M-%S}_${run_name}
  subdir: ${hydra.job.num}
job:
  chdir: false
job_logging:
  handlers:
    file:
      filename: ${hydra.runtime.output_dir}/${task}.log
