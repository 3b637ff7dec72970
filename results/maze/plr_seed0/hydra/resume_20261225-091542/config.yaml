algo: plr
preset: reference
updates: 10000
seed: 0
device: cpu
threads: 1
precision: fp32
resume: auto
time_limit_minutes: 10
env:
  size: 15
  max_steps: 250
  view_size: 5
  max_walls: 60
  clutter_draw: null
  num_edits: 5
  randomize_start_dir: null
collector:
  num_envs: 16
  rollout_length: 256
  fused: true
agent:
  hidden_size: 256
  heads: null
loss:
  gamma: 0.995
  lmbda: 0.95
  epochs: 5
  minibatches: 1
  clip_epsilon: 0.2
  clip_value: 0.2
  value_coef: 0.5
  entropy_coef: 0.0
  bootstrap: null
optim:
  lr: 0.0001
  adam_eps: 1.0e-05
  max_grad_norm: 0.5
level_buffer:
  capacity: 4000
  temperature: 0.3
  staleness_coef: 0.3
  replay_prob: null
  min_fill: 0.5
  num_parents: 4
  replay_draws: null
  defer_admissions: false
  reject_unsolvable: false
scores:
  value_score: pvl
  alpha: 1.0
  beta: 1.0
  reduction: null
  level_score: null
  atpl_train_steps: null
  atpl_background: process
  atpl_bfloat16: false
  atpl_fused_adamw: false
novelty:
  weight: 0.5
  components: 8
  covariance: diag
  reg_covar: 0.01
  window: 32
  pairs_per_level: 128
sfl:
  pool: 1024
  keep: 128
  episodes: 8
  interval: 100
  share: 0.5
  chunk: 512
paired:
  n_clutter: 25
  z_dim: 50
  lr: 0.0001
  entropy_coef: 0.0
  epochs: 5
  minibatches: 1
add:
  generator: null
  guidance_weight: 5.0
  alpha: 0.15
  num_bins: 100
  sample_steps: 50
  max_walls: 59
  critic_capacity: 1600
  critic_batch: 128
  critic_iterations: 5
  critic_lr: 0.001
  critic_weight_decay: 0.05
  critic: path
  critic_rows: decoded
eval:
  interval: 250
  episodes: 10
  suite: minigrid
  envs: null
  deterministic: false
logger:
  backend: csv
  mode: offline
  project: traced-rl
  image_interval: 0
checkpoint:
  interval: 2500
  keep: true
