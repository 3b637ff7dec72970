"""What regret scoring costs next to the rest of a TRACED cycle, on one [16, 256] maze batch.

Times, in the same run: a student rollout (16 envs x 256 steps), one PPO update of a
stand-in for the paper's maze agent (conv 3->16 + direction embedding -> LSTM 256 ->
32-unit heads; 5 epochs, one minibatch of whole sequences), PVL, and ATPL (pre-update
scoring + one AdamW step of the official-size transition model), then the share of a
TRACED cycle that ATPL adds.

Then whole cycles, ACCEL (PVL only) against TRACED (PVL + ATPL), interleaved: a replay
cycle of the reference loop (spec §3.1) has a replay rollout, a PPO update and an
edited-children rollout, and with replay probability p = 0.8 there are on average
(1 - p) / p = 0.25 exploration rollouts per replay cycle; every rollout is scored and
trains the transition model. The replay batch is scored while the PPO update runs
(``RegretScore.submit``); with ``background="thread" | "process"`` the transition model's
backward pass and optimizer step also run behind the next rollout.

Then (``--only train_steps`` runs just this part) the transition model's two training
schedules on the same sequence of batches, from the same initial model:
``train_steps="batch"`` (score all, then one step on the batch) against ``"episode"``
(the official code: score an episode, step on it, next episode), with episode limits of
50 steps (~80 complete episodes in a [16, 256] batch) and 250 steps (~16): seconds per
batch for scoring + training, the mean ATPL each schedule gives the batch's complete
episodes, and the loss of each model on a fixed held-out batch after every batch.

    python benchmarks/score_overhead.py [--threads 1] [--repeats 3] [--cycles 12]
    python benchmarks/score_overhead.py --only train_steps [--batches 20]
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import time

import torch
from torch import nn

from traced_rl.envs.maze import ClutterGenerator, MazeEditor, MazeEnv
from traced_rl.precision import bf16_supported
from traced_rl.scoring import (
    Episodes,
    ImageTransitionModel,
    PositiveValueLoss,
    RegretScore,
    TransitionPredictionLoss,
)


class StandInAgent(nn.Module):
    """Same shapes as the paper's maze actor-critic (spec §7.1), plain torch."""

    def __init__(self, hidden: int = 256):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(3, 16, 3), nn.Flatten(), nn.ReLU())
        self.dir = nn.Linear(4, 5)
        self.lstm = nn.LSTM(149, hidden, batch_first=True)
        self.actor = nn.Sequential(nn.Linear(hidden, 32), nn.Tanh(), nn.Linear(32, 7))
        self.critic = nn.Sequential(nn.Linear(hidden, 32), nn.Tanh(), nn.Linear(32, 1))

    def features(self, image: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
        lead = image.shape[:-3]
        x = image.flatten(0, len(lead) - 1).movedim(-1, 1).float() / 10
        d = nn.functional.one_hot(direction.flatten(), 4).float()
        return torch.cat([self.conv(x), self.dir(d)], -1).view(*lead, 149)

    def forward(self, image, direction, state=None):
        out, state = self.lstm(self.features(image, direction), state)
        return self.actor(out), self.critic(out).squeeze(-1), state


def rollout(env: MazeEnv, agent: StandInAgent, steps: int) -> tuple[object, float]:
    start = time.perf_counter()
    td = env.reset()
    state, frames = None, []
    with torch.no_grad():
        for _ in range(steps):
            logits, value, state = agent(td["image"].unsqueeze(1), td["direction"].unsqueeze(1), state)
            td["action"] = torch.distributions.Categorical(logits=logits.squeeze(1)).sample()
            td["state_value"] = value.squeeze(1)
            out, td = env.step_and_maybe_reset(td)
            frames.append(out)
            keep = (~out["next", "done"]).float().view(1, -1, 1)
            state = (state[0] * keep, state[1] * keep)  # reset memory at episode ends
    batch = torch.stack(frames, 1)
    return batch, time.perf_counter() - start


def ppo_update(agent: StandInAgent, opt: torch.optim.Optimizer, batch, epochs: int = 5) -> float:
    start = time.perf_counter()
    adv = batch["advantage"].squeeze(-1)
    adv = (adv - adv.mean()) / (adv.std() + 1e-5)
    ret = batch["value_target"].squeeze(-1)
    old_logp = torch.randn_like(adv) * 0.1 - 2.0
    old_v = batch["state_value"].squeeze(-1)
    for _ in range(epochs):
        logits, value, _ = agent(batch["image"], batch["direction"])
        logp = torch.distributions.Categorical(logits=logits).log_prob(batch["action"])
        ratio = (logp - old_logp).exp()
        pg = -torch.min(ratio * adv, ratio.clamp(0.8, 1.2) * adv).mean()
        v_clip = old_v + (value - old_v).clamp(-0.2, 0.2)
        vf = 0.5 * torch.max((value - ret) ** 2, (v_clip - ret) ** 2).mean()
        opt.zero_grad()
        (pg + 0.5 * vf).backward()
        nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
        opt.step()
    return time.perf_counter() - start


def gae(batch, gamma: float = 0.995, lmbda: float = 0.95) -> None:
    """Simple GAE so the scores have advantages (not timed: every algorithm pays it)."""
    r = batch["next", "reward"].squeeze(-1)
    v = batch["state_value"]
    done = batch["next", "done"].squeeze(-1).float()
    adv = torch.zeros_like(v)
    last = torch.zeros_like(v[:, 0])
    for t in reversed(range(v.shape[1])):
        nv = v[:, t + 1] if t + 1 < v.shape[1] else torch.zeros_like(last)
        delta = r[:, t] + gamma * nv * (1 - done[:, t]) - v[:, t]
        last = delta + gamma * lmbda * (1 - done[:, t]) * last
        adv[:, t] = last
    batch["advantage"] = adv.unsqueeze(-1)
    batch["value_target"] = (adv + v).unsqueeze(-1)


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def cycle(env, agent, opt, score: RegretScore, steps: int, explore: bool) -> float:
    """Seconds of one PPO update of the reference cycle: replay rollout, PPO update (the
    replay batch is scored meanwhile), children rollout, and optionally an exploration
    rollout (every 4th update: p = 0.8)."""
    start = time.perf_counter()
    batch, _ = rollout(env, agent, steps)
    gae(batch)
    pending = score.submit(batch, "replay")
    ppo_update(agent, opt, batch)
    pending.result()
    for kind in ("edit", "new") if explore else ("edit",):
        batch, _ = rollout(env, agent, steps)
        gae(batch)
        score(batch, kind)
    return time.perf_counter() - start


def mean_complete(scores: torch.Tensor, episodes: Episodes) -> float:
    """Mean per-episode ATPL over a batch's complete episodes with >= 2 steps."""
    use = episodes.complete & (episodes.length >= 2)
    return float(scores[use].mean())


def compare_train_steps(agent: StandInAgent, args) -> None:
    """Per-batch vs per-episode training of the transition model on identical batches."""
    print("\ntransition-model training schedules, the same batches and initial model; "
          f"load average before: {os.getloadavg()[0]:.2f}")
    print("| episode limit | complete episodes per batch | schedule | optimizer steps per batch "
          "| s per batch (median) | vs per-batch |")
    print("|---|---:|---|---:|---:|---:|")
    curves = {}
    for max_steps in (50, 250):
        env = MazeEnv(args.num_envs, 15, max_steps=max_steps, seed=1)
        gen, editor = ClutterGenerator(15, seed=1), MazeEditor(seed=1)

        def fresh_batch(env=env, gen=gen, editor=editor):
            env.reset(levels=editor.mutate(gen.sample(args.num_envs)))  # new levels every rollout, as in UED
            return rollout(env, agent, args.steps)[0]

        held_out = fresh_batch()
        torch.manual_seed(0)
        init = ImageTransitionModel()
        models = {name: TransitionPredictionLoss(copy.deepcopy(init), train_steps=name) for name in ("batch", "episode")}
        secs = {name: [] for name in models}
        scored = {name: [] for name in models}
        held = {name: [] for name in models}
        counts = []
        for b in range(args.batches):
            batch = fresh_batch()
            episodes = models["batch"].episodes(batch)
            counts.append(int((episodes.complete & (episodes.length >= 2)).sum()))
            order = list(models) if b % 2 == 0 else list(reversed(models))  # alternate who goes first
            for name in order:
                start = time.perf_counter()
                scores = models[name].episode_scores(batch, episodes)
                secs[name].append(time.perf_counter() - start)
                scored[name].append(mean_complete(scores, episodes))
            for name, m in models.items():
                ep = m.episodes(held_out)
                held[name].append(mean_complete(m.episode_scores(held_out, ep, train=False), ep))
        base = statistics.median(secs["batch"])
        for name in models:
            steps = 1 if name == "batch" else statistics.mean(counts)
            t = statistics.median(secs[name])
            print(f"| {max_steps} | {statistics.mean(counts):.1f} | {name} | {steps:.1f} | {t:.3f} | {t / base:.2f}x |")
        curves[max_steps] = (scored, held)
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    for max_steps, (scored, held) in curves.items():
        print(f"\nmean ATPL, episode limit {max_steps}: as scored (each batch's complete episodes) and on a fixed "
              "held-out batch after training on it")
        print("| batch | scored, per-batch | scored, per-episode | held-out, per-batch | held-out, per-episode |")
        print("|---:|---:|---:|---:|---:|")
        for b in range(len(scored["batch"])):
            if b < 5 or b % 5 == 4:
                print(f"| {b + 1} | {scored['batch'][b]:.4f} | {scored['episode'][b]:.4f} "
                      f"| {held['batch'][b]:.4f} | {held['episode'][b]:.4f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3, help="rounds of the per-part timings")
    parser.add_argument("--cycles", type=int, default=12, help="timed PPO updates per variant (a multiple of 4)")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--steps", type=int, default=256)
    parser.add_argument("--batches", type=int, default=20, help="batches per schedule in the train_steps part")
    parser.add_argument("--only", choices=["all", "train_steps"], default="all")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    env = MazeEnv(args.num_envs, 15, max_steps=250, seed=0)
    env.reset(levels=MazeEditor(seed=0).mutate(ClutterGenerator(15, seed=0).sample(args.num_envs)))
    agent = StandInAgent()
    opt = torch.optim.Adam(agent.parameters(), lr=1e-4, eps=1e-5)
    if args.only == "train_steps":
        print(f"machine: {platform.machine()}, {torch.get_num_threads()} thread(s), torch {torch.__version__}; "
              f"batch [{args.num_envs}, {args.steps}]")
        compare_train_steps(agent, args)
        return

    def atpl(**kw) -> TransitionPredictionLoss:
        return TransitionPredictionLoss(ImageTransitionModel(), **kw)

    # 1) the parts, one [N, T] batch each
    pvl = PositiveValueLoss()
    bf16 = bf16_supported("cpu")  # without native bfloat16 its rows are left out (traced_rl.precision)
    parts = {"float32": atpl(), **({"bfloat16 autocast": atpl(autocast_dtype=torch.bfloat16)} if bf16 else {})}
    times: dict[str, list[float]] = {}
    for r in range(args.repeats + 1):  # round 0 warms up
        batch, t_roll = rollout(env, agent, args.steps)
        gae(batch)
        row = {"student rollout (16 x 256 steps)": t_roll,
               "PPO update (5 epochs)": ppo_update(agent, opt, batch),
               "PVL": timed(lambda b=batch: pvl(b))}
        for name, module in parts.items():
            row[f"ATPL score + train step, {name}"] = timed(lambda b=batch, m=module: m(b, train=True))
            row[f"ATPL score only, {name}"] = timed(lambda b=batch, m=module: m(b, train=False))
        for k, v in row.items():
            if r:
                times.setdefault(k, []).append(v)

    # 2) whole cycles, ACCEL vs TRACED variants, interleaved in blocks
    variants = {
        "ACCEL (PVL)": lambda: RegretScore("pvl", alpha=0.0),
        "TRACED, float32, inline": lambda: RegretScore("pvl", atpl(), alpha=1.0),
        "TRACED, float32, thread": lambda: RegretScore("pvl", atpl(background="thread"), alpha=1.0),
        "TRACED, float32, process": lambda: RegretScore("pvl", atpl(background="process"), alpha=1.0),
    }
    if bf16:
        variants["TRACED, bfloat16, process"] = lambda: RegretScore(
            "pvl", atpl(background="process", autocast_dtype=torch.bfloat16), alpha=1.0)
    scores = {name: make() for name, make in variants.items()}
    per_cycle: dict[str, list[float]] = {name: [] for name in variants}
    # blocks of 4 updates per variant (steady state: background training overlaps the next
    # rollout); between blocks a variant's queued work is drained, untimed, so it cannot slow
    # the next variant; the first round warms up (and starts the worker processes)
    for r in range(1 + args.cycles // 4):
        for name, score in scores.items():
            for k in range(4):
                t = cycle(env, agent, opt, score, args.steps, explore=k == 0)
                if r:
                    per_cycle[name].append(t)
            if score.transition is not None:
                score.transition.wait()
    for score in scores.values():
        if score.transition is not None:
            score.transition.close()

    print(f"machine: {platform.machine()}, {torch.get_num_threads()} thread(s), torch {torch.__version__}; "
          f"batch [{args.num_envs}, {args.steps}]; parts: medians of {args.repeats} rounds")
    print("| part | ms |")
    print("|---|---:|")
    for k, v in times.items():
        print(f"| {k} | {statistics.median(v) * 1e3:.1f} |")
    # means over whole groups of 4 updates (each group has one exploration rollout)
    base = statistics.mean(per_cycle["ACCEL (PVL)"])
    print(f"\nper PPO update: replay rollout + update + children rollout (+ an exploration rollout every 4th); "
          f"mean of {args.cycles} updates per variant, in blocks of 4 interleaved across variants")
    print("| variant | s per PPO update | vs ACCEL | ATPL share of the cycle |")
    print("|---|---:|---:|---:|")
    for name, v in per_cycle.items():
        t = statistics.mean(v)
        print(f"| {name} | {t:.3f} | {t / base:.3f} | {max(t - base, 0) / t:.1%} |")
    compare_train_steps(agent, args)


if __name__ == "__main__":
    main()
