algo: traced
preset: reference
updates: 7500
seed: 0
device: cpu
threads: 1
precision: fp32
resume: auto
time_limit_minutes: 10
env:
  max_steps: 2000
  workers: 0
  backend: process
  ray_address: null
  num_edits: 3
  return_scaling: true
collector:
  num_envs: 4
  rollout_length: 2048
  fused: true
agent:
  hidden:
  - 64
  - 64
loss:
  gamma: 0.99
  lmbda: 0.9
  epochs: 5
  minibatches: 32
  clip_epsilon: 0.2
  clip_value: null
  value_loss: smooth_l1
  value_coef: 0.5
  entropy_coef: 0.001
  bootstrap: null
optim:
  lr: 0.0003
  adam_eps: 1.0e-05
  max_grad_norm: 0.5
level_buffer:
  capacity: 1000
  temperature: 0.1
  staleness_coef: 0.5
  replay_prob: null
  min_fill: 0.5
  num_parents: 4
  replay_draws: null
  defer_admissions: false
scores:
  value_score: pvl
  alpha: 1.5
  beta: 0.6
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
add:
  generator: null
  guidance_weight: 25.0
  alpha: 0.15
  num_bins: 100
  sample_steps: 200
  critic_capacity: 800
  critic_batch: 128
  critic_iterations: 10
  critic_lr: 0.0003
  critic_weight_decay: 0.05
  critic: mlp
  critic_rows: decoded
eval:
  interval: 100
  episodes: 10
  suite: bipedal
  terrains: null
  deterministic: false
  protocol: slots
  workers: 2
logger:
  backend: csv
  mode: offline
  project: traced-rl
checkpoint:
  interval: 2500
  keep: true
