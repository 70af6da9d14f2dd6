# The composed config of every mfp run: `python -m mfp.run [group=option ...] [key=value ...]`.
# Each group's options live in the folder of the same name; experiments (one per table row of
# the paper) are overlays in conf/experiment/, selected with `+experiment=NAME`.
defaults:
  - schema            # typed schema of the top level (mfp/config.py): typos fail at start
  - data: synthetic
  - model: mfp
  - trainer: default
  - logger: many
  - callbacks: default
  - paths: default
  - hydra: default
  - optional bench: default   # latency protocol for task=bench (conf/bench/)
  - _self_
  - hparams_search: null
  - optional local: default   # machine-specific overrides, not committed (conf/local/default.yaml)

task: train            # train | eval | predict | plot | bench | export
run_name: mfp          # names the run directory and the dashboard run
seed: 42
ckpt_path: null        # eval/predict: a checkpoint; train: `last` or a path resumes
ckpt_check: error      # resuming on other train/val data than the checkpoint's: error | warn
optimized_metric: ${data.main_metric}   # what a sweeper minimises
tags: [default]
print_config: true
eval:                  # evaluation under corrupted histories (val/test/predict; never training)
  corruption:
    outlier_rate: 0.0    # fraction of observed steps hit by a spike
    outlier_magnitude: [1.0, 4.0]   # spike size range (m)
    noise_std: 0.0       # Gaussian noise per axis (m)
    seed: 0
plot:                  # task=plot (mfp/viz.py): a grid and one PNG per scene, balanced manoeuvres
  num_scenes: 16
  split: val
  cols: 4
  seed: 0
runtime:               # process settings applied before any task (mfp/runtime.py)
  tune_malloc: true      # glibc keeps freed tensors for reuse: no page faults per batch (mfp/runtime.py)
export:                # task=export (mfp/export.py): formats and the parity tolerance vs eager
  formats: [onnx, torchscript, export, aoti]   # aoti: model.aoti.pt2, needs a C++ compiler (else skipped)
  atol: 1.0e-4
  opset: 18
  aoti:                  # inductor options of the AOTInductor compile (mfp.export.aoti_options)
    freezing: false        # true: weights folded as constants, linears prepacked for oneDNN (as bench.compile_freezing):
                           # the throughput package (0.76x eager at batch 32 against 1.10x; 0.53x at batch 1 against 0.43x)
    max_autotune: false    # benchmark GEMM templates per shape (slower compile)
    native_kernels: true   # the package calls mfp's C kernel (the whole network as one operator; mfp/model/native.py):
                           # the eager network's speed, but running it needs mfp and a C compiler (built on first use);
                           # false: standard operators only, a package that runs with torch alone
    threads: null          # OpenMP threads compiled into the kernels (null: this process's torch threads)
