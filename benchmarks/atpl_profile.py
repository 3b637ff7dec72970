"""Where TRACED's extra time goes: a run's state resumed alone, and its ATPL jobs replayed.

Two steps (issue 41):

``resume``: a run's ``checkpoint.pt`` (read only, nothing is written into the run dir) is
resumed in this process for ``--updates`` PPO updates, with the run's own config (the ATPL
worker process included), or without ``--run`` a fresh paper-config run in
``benchmarks/train_speed.py``'s state (the buffer pre-filled with random levels); it prints seconds per update (``time/cycle_s`` summed, and its
phases), the transition-model jobs per update, and their episodes and transitions. With
``--record FILE`` it also saves the transition trainer as it was at the start, every job it
was given (in order) and the scores it returned, for ``replay``.

``replay``: runs a recorded file's jobs inline, in order, on a copy of the recorded trainer,
``--rounds`` times, and prints the time per job and per episode (forward, backward, gradient
clipping, optimizer step), and whether its scores equal the recorded ones (bit for bit, or
the largest difference). ``--profile`` adds ``torch.profiler``'s top operators; ``--fused``
(AdamW's fused kernel) and ``--compile`` (inductor on the encoder, decoder and AdamW step)
measure kernels with other rounding.

    python benchmarks/atpl_profile.py resume --run results/maze/traced_seed0 --updates 12
    python benchmarks/atpl_profile.py resume --run results/maze/traced_seed0 --set level_buffer.defer_admissions=true
    python benchmarks/atpl_profile.py resume --algo traced --updates 20   # train_speed.py's state
    python benchmarks/atpl_profile.py resume --run results/maze/traced_seed0 --updates 4 --record /tmp/jobs.pt
    python benchmarks/atpl_profile.py replay /tmp/jobs.pt --rounds 3 [--profile]
"""

from __future__ import annotations

import argparse
import copy
import platform
import time
from concurrent.futures import Future
from pathlib import Path

import torch
import yaml
from omegaconf import OmegaConf

import traced_rl
from traced_rl.scoring.transition import TransitionTrainer
from traced_rl.scoring.worker import ProcessWorker
from traced_rl.train.checkpoint import load_run_state, read_checkpoint
from traced_rl.train.launch import prepare

# the recipes' configs of the traced_rl that is imported (a checkout's "before", via PYTHONPATH)
CONFIGS = Path(traced_rl.__file__).resolve().parents[1] / "recipes" / "config"


def _resumed_config(run_dir: Path) -> tuple[dict, dict, int, object]:
    """What ``resume=<run_dir>`` would train with (the run's stored config, keys newer than
    the run at this version's defaults), its state, its updates and its builder."""
    domain = read_checkpoint(run_dir / "checkpoint.pt").get("domain", "maze")
    if domain == "maze":
        from traced_rl.train.maze import MAZE_SCHEMA as schema
        from traced_rl.train.maze import build_maze_run as build
    else:
        from traced_rl.train.bipedal import BIPEDAL_SCHEMA as schema
        from traced_rl.train.bipedal import build_bipedal_run as build
    composed = OmegaConf.to_container(OmegaConf.load(CONFIGS / f"traced_{domain}.yaml"), resolve=False)
    composed.pop("hydra")
    composed["resume"] = str(run_dir)
    launch = prepare(composed, [f"resume={run_dir}"], run_dir, schema)
    return launch.config, launch.state, launch.updates_done, build


def _fresh_config(algo: str) -> tuple[dict, None, int, object]:
    """The paper maze config at update 0, for ``train_speed.py``'s state (a buffer pre-filled
    with random-scored new levels: the curriculum's steady state with an untrained student)."""
    from traced_rl.train.maze import build_maze_run

    cfg = OmegaConf.to_container(OmegaConf.load(CONFIGS / "traced_maze.yaml"), resolve=False)
    cfg.pop("hydra")
    cfg.update(algo=algo)
    return cfg, None, 0, build_maze_run


def _set(cfg: dict, items: list[str]) -> None:
    for item in items:
        key, sep, value = item.partition("=")
        group, dot, name = key.partition(".")
        if not (sep and dot) or group not in cfg or name not in cfg[group]:
            raise SystemExit(f"--set takes GROUP.KEY=VALUE of the config, got {item!r}")
        cfg[group][name] = yaml.safe_load(value)


def resume(run_dir: Path | None, algo: str, updates: int, warmup: int, record: Path | None,
           settings: list[str]) -> None:
    cfg, state, _, build = _resumed_config(run_dir) if run_dir is not None else _fresh_config(algo)
    _set(cfg, settings)  # a benchmark may change what a resume may not (level_buffer.defer_admissions)
    torch.set_num_threads(cfg.get("threads", 1))
    jobs: list = []
    scores: list[Future] = []
    submit = ProcessWorker.submit

    def recording_submit(self, job):  # every job the run hands its worker, in order
        future = submit(self, job)
        jobs.append(job)
        scores.append(future)
        return future

    ProcessWorker.submit = recording_submit
    try:
        run = build(cfg)
        if state is not None:
            load_run_state(run, state)
        else:
            gen = torch.Generator().manual_seed(0)
            run.buffer.insert_batch(run.generator.sample(run.buffer.capacity),
                                    torch.rand(run.buffer.capacity, generator=gen))
            while run.ppo.num_updates < warmup:  # untimed: the first updates build kernels
                run.loop.cycle()
            jobs.clear()
            scores.clear()
        start_trainer = None
        if run.transition is not None:
            run.transition.training_state()  # a worker process's model and optimizer, into the parent's trainer
            start_trainer = copy.deepcopy(run.transition.trainer)
        phases: dict[str, float] = {}
        done0 = run.ppo.num_updates
        wall = time.perf_counter()
        while run.ppo.num_updates < done0 + updates:
            for key, value in run.loop.cycle().items():
                if key.startswith("time/") and key.endswith("_s"):
                    phases[key[5:-2]] = phases.get(key[5:-2], 0.0) + value
        if run.transition is not None:
            run.transition.wait()
        wall = time.perf_counter() - wall
        run.close()
    finally:
        ProcessWorker.submit = submit
    where = f"{run_dir} resumed" if run_dir is not None else "paper maze config, buffer pre-filled, timed"
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} thread(s), "
          f"torch {torch.__version__}; {where} at update {done0} for {updates} updates, "
          f"algo {cfg['algo']}, atpl_background {cfg['scores']['atpl_background']}"
          + (f", {' '.join(settings)}" if settings else ""))
    print(f"wall {wall / updates:.2f} s per update; time/ phases per update: "
          + ", ".join(f"{k} {v / updates:.2f}" for k, v in sorted(phases.items())))
    if jobs:
        eps = [j.transitions.num_episodes for j in jobs]
        steps = [int(j.transitions.lengths.sum()) for j in jobs]
        trained = sum(j.train for j in jobs)
        print(f"ATPL jobs: {len(jobs)} ({len(jobs) / updates:.1f} per update, {trained} training); "
              f"episodes per update {sum(eps) / updates:.1f} (per job: mean {sum(eps) / len(eps):.1f}, max {max(eps)}); "
              f"transitions per episode {sum(steps) / max(sum(eps), 1):.1f}")
    if record is not None:
        if start_trainer is None:
            raise SystemExit(f"{run_dir}: algo {cfg['algo']} has no transition model, nothing to record")
        torch.save({"trainer": start_trainer, "jobs": jobs, "scores": [f.result() for f in scores],
                    "run": str(run_dir) if run_dir is not None else None, "updates": done0}, record)
        print(f"recorded {len(jobs)} jobs into {record}")


class _Timed(TransitionTrainer):
    """The trainer with timers around the per-episode phases (the same arithmetic)."""

    def reset_timers(self) -> None:
        self.t = {"forward": 0.0, "backward": 0.0, "clip": 0.0, "optimizer": 0.0}

    def _episode_loss(self, s, e):
        t0 = time.perf_counter()
        loss = super()._episode_loss(s, e)
        self.t["forward"] += time.perf_counter() - t0
        return loss

    def _step(self, loss):
        t0 = time.perf_counter()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t1 = time.perf_counter()
        if self.max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.max_grad_norm)
        t2 = time.perf_counter()
        self.optimizer.step()
        t3 = time.perf_counter()
        self.t["backward"] += t1 - t0
        self.t["clip"] += t2 - t1
        self.t["optimizer"] += t3 - t2


def _compile(trainer: TransitionTrainer) -> None:
    """Inductor (``torch.compile``) on the model's encoder and decoder and on the AdamW step;
    the LSTM stays eager (no inductor lowering for it). Every input shape is bucketed
    (traced_rl.shapes), so each bucket compiles once: round 0 pays the compiles."""
    torch._dynamo.config.cache_size_limit = 256  # one graph per bucketed shape
    m = trainer.model
    for name in ("encoder", "decoder"):
        if hasattr(m, name):
            setattr(m, name, torch.compile(getattr(m, name), dynamic=False))
    trainer.optimizer.step = torch.compile(trainer.optimizer.step, dynamic=False)


def replay(path: Path, rounds: int, profile: bool, fused: bool = False, compiled: bool = False) -> None:
    rec = torch.load(path, weights_only=False)
    jobs, want = rec["jobs"], rec["scores"]
    episodes = sum(j.transitions.num_episodes for j in jobs)
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} thread(s), "
          f"torch {torch.__version__}; {len(jobs)} jobs of {rec['run'] or 'a fresh run'} at update {rec['updates']}, {episodes} episodes")
    print("| round | s per job | ms per episode | forward | backward | clip | optimizer | scores |")
    print("|---:|---:|---:|---:|---:|---:|---:|---|")
    for r in range(rounds):
        trainer = copy.deepcopy(rec["trainer"])
        if fused:  # not the per-parameter loop's arithmetic: scores differ from the ulp on
            for group in trainer.optimizer.param_groups:
                group["fused"] = True
        trainer.__class__ = _Timed
        if compiled:  # other kernels, other rounding: a measurement, as --fused
            _compile(trainer)
        trainer.reset_timers()
        got = []
        start = time.perf_counter()
        ctx = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) if profile and r == rounds - 1 \
            else None
        if ctx is not None:
            ctx.__enter__()
        for job in jobs:
            ready: Future = Future()
            trainer.run(job, ready)
            got.append(ready.result())
        elapsed = time.perf_counter() - start
        if ctx is not None:
            ctx.__exit__(None, None, None)
        diff = max(float((a - b).abs().max()) if a.numel() else 0.0 for a, b in zip(got, want, strict=True))
        same = all(torch.equal(a, b) for a, b in zip(got, want, strict=True))
        per_ep = 1e3 / max(episodes, 1)
        print(f"| {r} | {elapsed / len(jobs):.3f} | {elapsed * per_ep:.2f} | "
              + " | ".join(f"{trainer.t[k] * per_ep:.2f}" for k in ("forward", "backward", "clip", "optimizer"))
              + f" | {'bit-identical' if same else f'max |diff| {diff:.2e}'} |")
    if profile:
        print(ctx.key_averages().table(sort_by="self_cpu_time_total", row_limit=30))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("resume")
    r.add_argument("--run", type=Path, default=None, help="a run dir with checkpoint.pt (default: a fresh run)")
    r.add_argument("--algo", default="traced", help="without --run: the algorithm of the fresh run")
    r.add_argument("--updates", type=int, default=12)
    r.add_argument("--warmup", type=int, default=2, help="without --run: untimed updates first")
    r.add_argument("--set", action="append", default=[], metavar="GROUP.KEY=VALUE",
                   help="change a config value, e.g. level_buffer.defer_admissions=true; repeatable")
    r.add_argument("--record", type=Path, default=None)
    p = sub.add_parser("replay")
    p.add_argument("file", type=Path)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--profile", action="store_true")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--fused", action="store_true", help="AdamW's fused CPU kernel (other rounding: a measurement)")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the encoder, decoder and AdamW step (other rounding: a measurement)")
    args = parser.parse_args()
    if args.cmd == "resume":
        resume(args.run, args.algo, args.updates, args.warmup, args.record, args.set)
    else:
        torch.set_num_threads(args.threads)
        replay(args.file, args.rounds, args.profile, args.fused, args.compile)


if __name__ == "__main__":
    main()
