# Latency / throughput protocol of `task=bench` (mfp/bench/, see its docstring; wired by mfp/tasks/bench.py).
backend: eager            # eager | compile (torch.compile, inductor) | onnxruntime (runs model.onnx)
                          # | aoti (AOTInductor package model.aoti.pt2; compile time reported apart)
threads: 2                # torch.set_num_threads (and onnxruntime intra-op threads)
warmup: 10                # untimed forwards per batch size
iters: 100                # timed forwards per batch size (median and p90 reported)
rounds: 5                 # the timed forwards alternate between the runners in this many rounds, each
                          # a run of consecutive calls of one runner (mfp/bench/timing.py)
batch_sizes: [1, 32, 64]
agents: 17                # scenes with >= 17 agents, cut to the target + 16 nearest; null: as they come
sweep_agents: []          # e.g. [10, 25, 50, 100, 200, 300]: batch-1 latency vs agents, sweep.png
sweep_iters: 30
train: false              # also forward+backward throughput at train_batch
train_batch: 64
train_iters: 20
train_dt: null            # seconds per future step for the loss's velocity term (null: the data set's step)
bf16: false               # also eager under CPU bf16 autocast: speed-up and minADE/minFDE effect
onnx_path: null           # onnxruntime backend: an existing model.onnx (null: export one first)
aoti_path: null           # aoti backend: an existing model.aoti.pt2 (null: compile one first, with the compile_* options)
compile_mode: null        # torch.compile (and aoti) mode (null, max-autotune-no-cudagraphs, ...): its inductor options
compile_freezing: false   # inductor freezing (compile and aoti): weights constant-folded, linears prepacked for oneDNN (inference only);
                          # faster from batch ~32, slower at batch 1 (experiments/RESULTS.md, Table 3 section)
compile_cpp_wrapper: true  # inductor cpp_wrapper: the compiled graph is launched from C++, not Python (faster calls)
onnx_spinning: false      # onnxruntime intra-op threads spin while idle (lower latency, but steals a shared CPU)
compare: []               # experiment overlays timed beside the model, e.g. [attention_dense, attention_sparse]
                          # (their model.net changes applied to this run's network; random weights)
# variants: absent by default; `+bench.variants={name: {net overrides}}` times ad-hoc settings too
scenes:
  split: val              # split of the configured data set the scenes come from (train | val | test)
  num_scenes: 512
