"""BipedalWalker rollouts of the recipe (4 envs x 2048 steps): TorchRL's env.rollout against
the fused BipedalRollout (issue 14), same run.

Rows, interleaved round by round (so that a busy machine slows them alike), each the
median of ``--rounds`` rounds after one warm-up round, every row from the same start (the
same levels, policy weights and global seed, so the same episodes):

* ``env.rollout, gymnasium step``: TorchRL's rollout with the ``ProbabilisticActor`` and
  gymnasium's own ``BipedalWalker.step`` (what the recipe ran before);
* ``env.rollout, step_floats``: the same with the walkers' leaner, identical ``step_floats``;
* ``BipedalRollout``: the recipe's default now (``collector.fused: true``);
* for the breakdown: the walkers alone (``BipedalLevelEnv._advance`` with the actions the
  rollout drew and ``_restart`` of the ended slots: the same episodes; both step functions) and the policy alone (``ProbabilisticActor`` on a
  TensorDict against ``BipedalActorStep``), over the same number of steps.

The env is the recipe's (``TransformedEnv(BipedalLevelEnv(4), ReturnScaling())``) on EASY
levels with a freshly initialised student (std 1: episodes are short, so resets, which
rebuild a Box2D world, count as in early training). ``torch.set_num_threads(--threads)``.

    python benchmarks/bipedal_rollout.py [--steps 2048] [--envs 4] [--rounds 5] [--threads 1]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from traced_rl.agents.bipedal import make_bipedal_agent
from traced_rl.envs.bipedal import BipedalLevelEnv, EasyGenerator
from traced_rl.envs.bipedal.rollout import BipedalRollout
from traced_rl.envs.transforms import ReturnScaling


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2048)
    parser.add_argument("--envs", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    n, steps = args.envs, args.steps
    torch.manual_seed(0)
    agent = make_bipedal_agent()
    base = BipedalLevelEnv(n, seed=0)
    scaling = ReturnScaling()
    env = TransformedEnv(base, scaling)
    fused = BipedalRollout(env, agent)
    levels = EasyGenerator(seed=1).sample(n)
    scaling0 = {k: v.clone() for k, v in scaling.state_dict().items()}
    actions: list[torch.Tensor] = []

    def start():
        torch.manual_seed(2)
        scaling.load_state_dict(scaling0)
        return env.reset(levels=levels, level_ids=torch.arange(n))

    def torchrl(gym_step: bool):
        def run():
            base.gymnasium_step = gym_step
            td = start()
            batch = env.rollout(steps, agent.actor, tensordict=td, break_when_any_done=False, auto_reset=False)
            base.gymnasium_step = False
            return batch
        return run

    def fused_run():
        return fused(steps, start())

    def walkers(gym_step: bool):
        def run():
            base.gymnasium_step = gym_step
            start()
            # the actions the rollouts draw, [N, 4] each: the same episodes, ends and restarts
            for row in actions[0].unbind(1):
                truncated = base._advance(row.tolist())
                ended = torch.from_numpy(base._s.terminated | truncated).view(n)
                if ended.any():
                    base._restart(ended.nonzero().squeeze(-1))
            base.gymnasium_step = False
        return run

    obs = torch.randn(n, 24)

    def actor_td():
        for _ in range(steps):
            agent.actor(TensorDict(observation=obs, batch_size=[n]))

    def actor_plain():
        act = fused.step
        for _ in range(steps):
            act(obs)

    rows = {
        "env.rollout, gymnasium step (before)": torchrl(True),
        "env.rollout, step_floats": torchrl(False),
        "BipedalRollout (after, collector.fused)": fused_run,
        "walkers alone, gymnasium step": walkers(True),
        "walkers alone, step_floats": walkers(False),
        "policy alone, ProbabilisticActor": actor_td,
        "policy alone, BipedalActorStep": actor_plain,
    }
    times = {k: [] for k in rows}
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        ref = torchrl(True)()
        got = fused_run()
        same = all(torch.equal(ref.get(k), got.get(k)) for k in ref.keys(True, True))
        actions.append(ref["action"])
        for r in range(args.rounds + 1):
            for name, fn in rows.items():
                tic = time.perf_counter()
                fn()
                if r:  # round 0 warms up
                    times[name].append(time.perf_counter() - tic)
    resets = int(ref["next", "done"].sum())
    print(f"machine: {platform.machine()}, torch {torch.__version__}, {torch.get_num_threads()} thread(s); "
          f"{n} envs x {steps} steps, median of {args.rounds} rounds; {resets} episode ends per rollout; "
          f"fused batch equal to env.rollout's: {same}")
    print("| path | ms per rollout | env steps/s | us per env step | vs before |")
    print("|---|---:|---:|---:|---:|")
    before = statistics.median(times["env.rollout, gymnasium step (before)"])
    for name, ts in times.items():
        t = statistics.median(ts)
        print(f"| {name} | {t * 1e3:,.0f} | {n * steps / t:,.0f} | {t / (n * steps) * 1e6:.1f} | {t / before:.2f}x |")


if __name__ == "__main__":
    main()
