# The paper's full network (mfp/model/network.py) inside the training module (mfp/lit.py).
# T_h, T_f, K and dt come from the data config at run time.
defaults:
  - net/mfp_schema      # typed fields for net (mfp/config.py)
  - filter: moe
  - attention: selective
  - loss: full
  - _self_

_target_: mfp.lit.TrajectoryLitModule
net:
  _target_: mfp.model.network.MFPNet
  hidden: 64
  heads: 4
  temporal_layers: 2
  social_layers: 2
  mode_layers: 2
  experts: 3
  patch_len: 4           # trend window (steps) at 10 Hz; the nuscenes experiment uses 2
  patch_stride: 2
  trend: true
  social_attention: dense
  ffn_mult: 4            # feed-forward width of every attention block, times hidden
  gate_hidden: 16        # hidden width of the selective attention's gate MLP
  dropout: 0.1
  in_features: 4         # per history step: x, y, vx, vy (the SceneBatch contract)
  num_agent_types: 5     # agent classes of mfp.data.batch.AGENT_TYPES
  cv_anchor: true        # modes are offsets from the constant-velocity extrapolation
  cv_window: 5           # observed steps averaged for that velocity
  input_scale: null      # divisors of x, y, vx, vy before the embedding, e.g. [20, 20, 5, 5] (option_input_scale)
  offset_speed_floor: null  # m/s: offsets from the anchor scaled by its speed plus this floor (pedestrian folds)
  shared_offset: false   # one offset from the target's node added to every mode (option_shared_offset)
  chunk_rows: 1280       # agent encoders in chunks of at most this many agent rows (B x A), checkpointed in training:
                         # bounds the few large size-bucketed batches (README job: 1.9 GB peak, +8 % time; null: one pass)
lr: 2.0e-3
weight_decay: 1.0e-2
warmup_ratio: 0.05
min_lr_ratio: 0.01
group_metrics: true
