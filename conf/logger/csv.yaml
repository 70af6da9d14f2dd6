csv:
  _target_: mfp.loggers.ResumableCSVLogger   # Lightning's CSVLogger, keeping its rows on resume
  save_dir: ${paths.output_dir}
  name: csv
  version: ""
