# TRACED and its baselines on the maze: the paper's hyperparameters are the defaults.
# python recipes/traced_maze.py algo=accel updates=200 seed=3
algo: traced          # dr | plr | accel | accel_atpl | traced_no_atpl | traced | accel_cenie | sfl | paired | add
                      # (one line each: python recipes/traced_maze.py --help)
preset: reference     # reference (the official code, which produced the paper's published numbers) |
                      # paper (the paper's text, Alg. 1): the level buffer's switches (docs/curriculum.md)
                      # and every null below follow the official code or the paper
updates: 10000        # PPO updates (replay cycles; DR: every cycle)
seed: 0
device: cpu
threads: 1            # torch intra-op threads; 1 is fastest on 2-core machines
precision: fp32       # fp32 | bf16: the student's big matmuls and the transition model in bfloat16 (CPUs with AMX, GPUs)
resume: null          # a run dir to continue with its stored config (only updates, eval, logger,
                      # checkpoint, threads, device, time_limit_minutes, collector.fused may change), or auto: the run
                      # in hydra.run.dir if it has a checkpoint, else the latest of this algo and seed
time_limit_minutes: 0 # finish the cycle, checkpoint and exit 0 once this much wall time has passed
                      # (the next cycle would end past it); 0 = no limit

env:
  size: 15
  max_steps: 250
  view_size: 5
  max_walls: 60       # DR / PLR new levels: U{0..max_walls-1} walls
  clutter_draw: null  # DR / PLR new levels: distinct (distinct walls, goal and agent on free cells) | adversary
                      # (the official code's random adversary: placements may collide, 25.9 walls on
                      # average against 29.5); null: reference adversary, paper distinct
  num_edits: 5        # ACCEL editor
  randomize_start_dir: null  # re-draw the start direction at every level load; null: reference true, paper false

collector:
  num_envs: 16
  rollout_length: 256
  fused: true        # MazeRollout: the same batches as TorchRL's env.rollout, ~2x faster (issue 14)

agent:
  hidden_size: 256
  heads: null         # hidden layers of the actor and critic heads; null: paper [32, 32], reference [32]

loss:
  gamma: 0.995
  lmbda: 0.95
  epochs: 5
  minibatches: 1
  clip_epsilon: 0.2
  clip_value: 0.2
  value_coef: 0.5
  entropy_coef: 0.0
  bootstrap: null     # bootstrap V(next) at time limits and rollout ends; null: paper true, reference false (spec §7.3)

optim:
  lr: 1.0e-4
  adam_eps: 1.0e-5
  max_grad_norm: 0.5

level_buffer:
  capacity: 4000
  temperature: 0.3
  staleness_coef: 0.3
  replay_prob: null   # null: the algorithm decides: 0.8 (the paper's), plr 0.5 (the official PLR⊥ configs)
  min_fill: 0.5
  num_parents: 4
  replay_draws: null  # episode (a new buffer draw at every episode end) | rollout (one level per slot
                      # and replay rollout); null: reference episode, paper rollout
  defer_admissions: false  # admit new levels and children one cycle later, when their scores arrive, so that
                      # ATPL scoring overlaps the next rollout and PPO update (issue 41); the next cycle's
                      # draws then see the buffer without them: off in both presets
  reject_unsolvable: false  # keep new levels and children whose goal is unreachable out of the buffer
                      # (they are still played); the official code's --reject_unsolvable_seeds, off in
                      # both presets as in its maze scripts

scores:
  value_score: pvl    # pvl | maxmc | value_l1 | entropy
  alpha: 1.0          # ATPL weight (used by accel_atpl and traced)
  beta: 1.0           # Co-Learnability weight (used by traced_no_atpl and traced)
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

sfl:                  # SFL (algo=sfl, docs/curriculum.md): train half on the most learnable of a pool of random levels
  pool: 1024          # random levels scored per refresh (the official code: 25000)
  keep: 128           # the most learnable kept, p (1 - p) (official: 1000)
  episodes: 8         # episodes per level for its success rate p (official: ~8-10, 2000 steps of auto-replay)
  interval: 100       # PPO updates between refreshes (official: 100)
  share: 0.5          # fraction of each batch's env slots from the kept levels (official: 0.5)
  chunk: 512          # episodes played at once in one batched env (memory; other values draw other actions)

paired:               # PAIRED (algo=paired, docs/curriculum.md): the adversary that builds the levels (DCD's maze config)
  n_clutter: 25       # wall placements per level, then the goal, then the agent
  z_dim: 50           # random noise the adversary sees
  lr: 1.0e-4
  entropy_coef: 0.0   # DCD's adv_entropy_coef
  epochs: 5
  minibatches: 1      # of steps (the adversary is feed-forward)

add:                  # ADD (algo=add, docs/curriculum.md): a pre-trained diffusion generator guided by a critic's regret
  generator: null     # the generator file (size 15: recipes/generators/maze15.pt; or python -m traced_rl.curriculum.add_teacher pretrain); algo=add needs one
  guidance_weight: 5.0  # the regret gradient's weight ω (official maze config 5.0; 0: the pre-trained distribution)
  alpha: 0.15         # the critic's regret: mean of the best alpha of returns minus the mean (official 0.15)
  num_bins: 100       # the critic's return bins over [0, 1) (official 100)
  sample_steps: 50    # DDIM steps per batch (official ddim50)
  max_walls: 59       # the decoder keeps at most this many walls (official n_clutter - 1; capped by env.max_walls - 1)
  critic_capacity: 1600  # (level, return distribution) rows the critic learns from (official 1600)
  critic_batch: 128   # rows per critic step (official 128)
  critic_iterations: 5  # critic steps per PPO update, once its rows are full (official 5)
  critic_lr: 1.0e-3   # AdamW (official 3e-4, for its 128-channel UNet; the path critic learned in ~5k steps at 1e-3 offline: docs/curriculum.md)
  critic_weight_decay: 0.05  # (official 0.05)
  critic: path        # the critic's network: path (a learned soft search from the goal) or conv (2 convs, mean pool); the official is an encoder UNet
  critic_rows: decoded  # what the critic's ring stores: decoded (the level the env built, encoded) or raw (the generator's sample, official)

eval:
  interval: 250       # PPO updates between evaluations; 0 = off
  episodes: 10
  suite: minigrid
  envs: null          # a list of the suite's maze names to evaluate on; null: the whole suite
  deterministic: false

logger:
  backend: csv        # wandb | csv | none
  mode: offline       # wandb: offline | online
  project: traced-rl
  image_interval: 0   # PPO updates between pictures of the 16 highest-priority buffer levels; 0 = off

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
                       checkpoint.keep]
  run:  # a new run: runs/${algo}_seed${seed}_<time>; resume=<dir> / auto: that run's dir
    dir: ${traced_run_dir:${resume},runs/${algo}_seed${seed}_,${now:%Y%m%d-%H%M%S}}
  sweep:  # -m: one run dir per job, <algo>_seed<seed>[_<other overrides>]; relaunching a sweep with the same
         # hydra.sweep.dir and resume=auto continues each of its runs (docs/scaling.md)
    dir: sweeps/maze_${now:%Y%m%d-%H%M%S}
    subdir: ${traced_sweep_subdir:${algo},${seed},${hydra.job.override_dirname}}
  output_subdir: ${traced_output_subdir:${resume},${hydra.runtime.output_dir},${now:%Y%m%d-%H%M%S}}
  callbacks:
    check:  # every key's type and range, before the run dir is made (traced_rl.train.launch)
      _target_: traced_rl.train.launch.CheckConfig
      schema: traced_rl.train.maze:MAZE_SCHEMA
  help:  # --help: the header, then the algorithms, presets and keys from the schema, then the footer's examples
    header: |
      traced_maze: TRACED and its baselines on the maze, one loop for all (paper §3.3, Alg. 1). A PPO student
      (conv + LSTM) trains on the levels that the algorithm picks, edits or builds, and every eval.interval
      updates plays the held-out mazes (eval.suite) zero-shot. The defaults are the paper's hyperparameters.
      A run dir holds checkpoint.pt (for resume=), checkpoints/update_<NNNNNN>.pt (for python -m traced_rl.eval),
      metrics/, hydra/ (the config) and the log; README.md "Training" says more.
    footer: |
      python recipes/traced_maze.py updates=20                      # a first try: ~2.5 min on 2 cores
      python recipes/traced_maze.py algo=accel seed=3 eval.interval=100   # ACCEL, the held-out mazes every 100 updates
      python recipes/traced_maze.py preset=paper logger.backend=wandb     # the paper's text (Alg. 1), an offline W&B run
      python recipes/traced_maze.py resume=runs/traced_seed0_20261213-120000 updates=20000   # its stored config
      python recipes/traced_maze.py -m algo=accel,traced seed=0,1,2 resume=auto time_limit_minutes=230 hydra/launcher=traced_slurm
    template: ${traced_help:${hydra.callbacks.check.schema}}
