# TRACED and its baselines on BipedalWalker: the paper's hyperparameters are the defaults
# (spec §0, bipedal column; paper appendix, hyperparameter table).
# python recipes/traced_bipedal.py algo=accel updates=200 seed=3
algo: traced          # dr | plr | accel | accel_atpl | traced_no_atpl | traced | accel_cenie | add (sfl and
                      # paired: maze only; one line each: python recipes/traced_bipedal.py --help)
preset: reference     # reference (the official code, which produced the paper's published numbers) |
                      # paper (the paper's text, Alg. 1): the level buffer's switches (docs/curriculum.md)
                      # and every null below follow the official code or the paper
updates: 10000        # PPO updates (replay cycles; DR: every cycle)
seed: 0
device: cpu
threads: 1            # torch intra-op threads; 1 is fastest on 2-core machines
precision: fp32       # fp32 | bf16: the transition model in bfloat16 (CPUs with AMX, GPUs); the MLP student stays fp32
resume: null          # a run dir to continue with its stored config (only updates, eval, logger,
                      # checkpoint, threads, device, time_limit_minutes, collector.fused, env.workers, env.backend,
                      # env.ray_address may change), or auto: the run in hydra.run.dir if it has a checkpoint, else
                      # the latest of this algo and seed
time_limit_minutes: 0 # finish the cycle, checkpoint and exit 0 once this much wall time has passed
                      # (the next cycle would end past it); 0 = no limit

env:
  max_steps: 2000     # TimeLimit of the training levels
  workers: 0          # 0: every env in this process (BipedalLevelEnv); >= 2: that many worker processes
                      # (backend=ray: >= 1 Ray actors), collector.num_envs / workers envs each
  backend: process    # process: TorchRL ParallelEnv workers | ray: Ray actors (pip install -e ".[cluster]")
  ray_address: null   # backend=ray: a cluster to join (auto | host:port); null: the connected one,
                      # RAY_ADDRESS, or a new local cluster
  num_edits: 3        # ACCEL editor (ACCEL family); new levels: EASY (ACCEL family) | FULL ranges (dr, plr)
  return_scaling: true  # rewards over the running std of the discounted return (official VecNormalize)

collector:
  num_envs: 4
  rollout_length: 2048
  fused: true         # env.workers=0 on the CPU: collect with BipedalRollout (the same batches as TorchRL's
                      # env.rollout, bit for bit, without its per-step TensorDict work); false: env.rollout

agent:
  hidden: [64, 64]    # actor and critic MLPs (tanh)

loss:                 # flat minibatches of steps and batch-wide advantage normalisation are fixed
  gamma: 0.99
  lmbda: 0.9
  epochs: 5
  minibatches: 32     # of steps: 4 x 2048 / 32 = 256 each
  clip_epsilon: 0.2
  clip_value: null    # no value clipping ...
  value_loss: smooth_l1  # ... and a Huber value loss, as the official code without clipping
  value_coef: 0.5
  entropy_coef: 1.0e-3
  bootstrap: null     # bootstrap V(next) at time limits and rollout ends; null: paper true, reference false (spec §7.3)

optim:
  lr: 3.0e-4
  adam_eps: 1.0e-5
  max_grad_norm: 0.5

level_buffer:
  capacity: 1000
  temperature: 0.1
  staleness_coef: 0.5
  replay_prob: null   # null: the algorithm decides: 0.9 (the paper's), plr 0.5 (the official PLR⊥ configs)
  min_fill: 0.5
  num_parents: 4      # levels edited per replay cycle: 4 parents x 1 child each with 4 envs (spec §3.1)
  replay_draws: null  # episode (a new buffer draw at every episode end) | rollout (one level per slot
                      # and replay rollout); null: reference episode, paper rollout
  defer_admissions: false  # admit new levels and children one cycle later, when their scores arrive, so that
                      # ATPL scoring overlaps the next rollout and PPO update (issue 41); the next cycle's
                      # draws then see the buffer without them: off in both presets

scores:
  value_score: pvl    # pvl | maxmc | value_l1 | entropy
  alpha: 1.5          # ATPL weight (used by accel_atpl and traced; the official JSON has 1.0)
  beta: 0.6           # Co-Learnability weight (used by traced_no_atpl and traced; the official JSON has 1.0)
  reduction: null     # mean | episode_sum; null: paper mean, reference episode_sum (spec §1.4)
  level_score: null   # mean | last: a level's score from several episodes in one batch; null: paper mean,
                      # reference last (the official code re-scores after every episode, spec §1.4)
  atpl_train_steps: null  # batch | episode: transition-model steps; null: paper batch (one per batch),
                      # reference episode (one AdamW step per complete episode, spec §2.1)
  atpl_background: process   # false | thread | process
  atpl_bfloat16: false
  atpl_fused_adamw: false  # the transition model's AdamW as one fused kernel: 13-20% faster per episode
                      # on the CPU, other rounding (issue 41; off in both presets)

novelty:              # CENIE (algo=accel_cenie, docs/scores.md): a GMM of the student's recent state-action pairs
  weight: 0.5         # share of the replay rank distribution ranked by novelty (CENIE's fixed 0.5 / 0.5)
  components: 8       # mixture components
  covariance: diag    # diag | full | spherical | tied (scikit-learn's covariance_type)
  reg_covar: 0.01     # added to the covariances' diagonal
  window: 32          # replayed levels whose pairs make the coverage
  pairs_per_level: 128  # pairs kept per replayed level (a random draw)

add:                  # ADD (algo=add, docs/curriculum.md): a pre-trained diffusion generator over the 8 terrain
                      # parameters, guided by a critic's regret; the official BipedalWalker config's values
  generator: null     # the generator file (recipes/generators/bipedal.pt, or python -m traced_rl.curriculum.add_teacher
                      # pretrain --domain bipedal); algo=add needs one
  guidance_weight: 25.0  # the regret gradient's weight ω (official 25.0; 0: the pre-trained distribution)
  alpha: 0.15         # the critic's regret: mean of the best alpha of returns minus the mean (official 0.15)
  num_bins: 100       # the critic's return bins over [0, 300) (official 100; lower returns fall in the first)
  sample_steps: 200   # DDIM steps per batch (official ddim200)
  critic_capacity: 800  # (level, return distribution) rows the critic learns from (official 800)
  critic_batch: 128   # rows per critic step (official 128)
  critic_iterations: 10  # critic steps per PPO update, once its rows are full (official 10)
  critic_lr: 3.0e-4   # AdamW (official 3e-4)
  critic_weight_decay: 0.05  # (official 0.05)
  critic: mlp         # the critic's network: an MLP over the parameters (official: 4 layers of 128)
  critic_rows: decoded  # what the critic's ring stores: decoded (the level the env built, encoded) or raw
                      # (the generator's sample, official); the same up to the clip and the stair-steps rounding

eval:
  interval: 100       # PPO updates between evaluations (the official test_interval); 0 = off
  episodes: 10
  suite: bipedal
  terrains: null      # a list of the suite's terrain names to evaluate on; null: all six
  deterministic: false
  protocol: slots     # slots: eval.episodes env slots, one episode each, all at once (each terrain seed
                      # counted once); official: eval.workers slots play episodes back to back, fresh
                      # terrain seed each, until eval.episodes finished (the official eval.py; short
                      # episodes are over-represented)
  workers: 2          # env slots of protocol=official (the official default 2)

logger:
  backend: csv        # wandb | csv | none
  mode: offline       # wandb: offline | online
  project: traced-rl

checkpoint:
  interval: 1000      # PPO updates between checkpoints; 0 = only at the end
  keep: true          # also archive checkpoints/update_<NNNNNN>.pt (student + level buffer) at each and at the
                      # end (not at a stop by signal or time limit): what eval reads

hydra:
  job:
    chdir: false
    config:
      override_dirname:  # the sweep subdir names a job by what it changes, not by how long it runs
        exclude_keys: [algo, seed, resume, updates, time_limit_minutes, threads, device, collector.fused,
                       eval.interval, eval.episodes, logger.backend, logger.mode, checkpoint.interval,
                       checkpoint.keep, env.workers, env.backend, env.ray_address]
  run:  # a new run: runs/bipedal_${algo}_seed${seed}_<time>; resume=<dir> / auto: that run's dir
    dir: ${traced_run_dir:${resume},runs/bipedal_${algo}_seed${seed}_,${now:%Y%m%d-%H%M%S}}
  sweep:  # -m: one run dir per job, <algo>_seed<seed>[_<other overrides>]; relaunching a sweep with the same
         # hydra.sweep.dir and resume=auto continues each of its runs (docs/scaling.md)
    dir: sweeps/bipedal_${now:%Y%m%d-%H%M%S}
    subdir: ${traced_sweep_subdir:${algo},${seed},${hydra.job.override_dirname}}
  output_subdir: ${traced_output_subdir:${resume},${hydra.runtime.output_dir},${now:%Y%m%d-%H%M%S}}
  callbacks:
    check:  # every key's type and range, before the run dir is made (traced_rl.train.launch)
      _target_: traced_rl.train.launch.CheckConfig
      schema: traced_rl.train.bipedal:BIPEDAL_SCHEMA
  help:  # --help: the header, then the algorithms, presets and keys from the schema, then the footer's examples
    header: |
      traced_bipedal: TRACED and its baselines on BipedalWalker, one loop for all (paper §3.3, Alg. 1). A PPO
      student (MLPs 64-64) trains on the terrains that the algorithm picks or edits, and every eval.interval
      updates walks the six held-out terrains (eval.protocol). The defaults are the paper's BipedalWalker
      hyperparameters. A run dir holds checkpoint.pt (for resume=), checkpoints/update_<NNNNNN>.pt, metrics/, hydra/
      (the config) and the log; docs/bipedal.md says more.
    footer: |
      python recipes/traced_bipedal.py updates=5                    # a first try: ~7.5 min, 6.8 of them the warm-up
      python recipes/traced_bipedal.py algo=accel seed=3 env.workers=2     # ACCEL, Box2D in 2 worker processes
      python recipes/traced_bipedal.py preset=paper eval.protocol=official # the paper's text; eval as the official eval.py
      python recipes/traced_bipedal.py resume=runs/bipedal_traced_seed0_20261213-120000 updates=20000   # its stored config
      python recipes/traced_bipedal.py -m algo=accel,traced seed=0,1,2 resume=auto time_limit_minutes=230 hydra/launcher=traced_slurm
    template: ${traced_help:${hydra.callbacks.check.schema}}
