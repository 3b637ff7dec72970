hydra:
  run:
    dir: results/bipedal/traced_seed0
  sweep:
    dir: sweeps/bipedal_${now:%Y%m%d-%H%M%S}
    subdir: ${traced_sweep_subdir:${algo},${seed},${hydra.job.override_dirname}}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params: null
  help:
    app_name: ${hydra.job.name}
    header: 'traced_bipedal: TRACED and its baselines on BipedalWalker, one loop for
      all (paper §3.3, Alg. 1). A PPO

      student (MLPs 64-64) trains on the terrains that the algorithm picks or edits,
      and every eval.interval

      updates walks the six held-out terrains (eval.protocol). The defaults are the
      paper''s BipedalWalker

      hyperparameters. A run dir holds checkpoint.pt (for resume=), checkpoints/update_<NNNNNN>.pt,
      metrics/, hydra/

      (the config) and the log; docs/bipedal.md says more.

      '
    footer: 'python recipes/traced_bipedal.py updates=5                    # a first
      try: ~7.5 min, 6.8 of them the warm-up

      python recipes/traced_bipedal.py algo=accel seed=3 env.workers=2     # ACCEL,
      Box2D in 2 worker processes

      python recipes/traced_bipedal.py preset=paper eval.protocol=official # the paper''s
      text; eval as the official eval.py

      python recipes/traced_bipedal.py resume=runs/bipedal_traced_seed0_20261213-120000
      updates=20000   # its stored config

      python recipes/traced_bipedal.py -m algo=accel,traced seed=0,1,2 resume=auto
      time_limit_minutes=230 hydra/launcher=traced_slurm

      '
    template: ${traced_help:${hydra.callbacks.check.schema}}
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: RUN
  searchpath: []
  callbacks:
    check:
      _target_: traced_rl.train.launch.CheckConfig
      schema: traced_rl.train.bipedal:BIPEDAL_SCHEMA
  output_subdir: ${traced_output_subdir:${resume},${hydra.runtime.output_dir},${now:%Y%m%d-%H%M%S}}
  overrides:
    hydra:
    - hydra.run.dir=results/bipedal/traced_seed0
    - hydra.mode=RUN
    task:
    - algo=traced
    - seed=0
    - resume=auto
    - checkpoint.interval=2500
    - updates=7500
    - time_limit_minutes=10
  job:
    name: traced_bipedal
    chdir: false
    override_dirname: ''
    id: ???
    num: ???
    config_name: traced_bipedal
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys:
        - algo
        - seed
        - resume
        - updates
        - time_limit_minutes
        - threads
        - device
        - collector.fused
        - eval.interval
        - eval.episodes
        - logger.backend
        - logger.mode
        - checkpoint.interval
        - checkpoint.keep
        - env.workers
        - env.backend
        - env.ray_address
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/main/recipes/config
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: /work/main/results/bipedal/traced_seed0
    choices:
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
