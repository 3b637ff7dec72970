"""Zero-shot evaluation on the held-out maze suites (spec §8).

``evaluate_suite(actor, "minigrid", episodes=10)`` runs ``episodes`` episodes of every maze
of the suite, one per env slot of a fresh env of that maze's size, and returns per maze
the solved rate (return > 0: the goal was reached), the mean return and the mean length,
plus their means over the suite. Stochastic policy by default (as the official code),
deterministic on request.

It never disturbs training: its envs are new (their own level slots and recurrent
states, through ``env_transforms``), and the global torch RNG is restored afterwards.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from traced_rl.envs.maze.suite import HeldOutMaze, load_suite

__all__ = ["evaluate_maze", "evaluate_suite", "first_episode_stats"]


def first_episode_stats(batch: TensorDictBase) -> dict[str, torch.Tensor]:
    """Return and length of each row's first episode in a rollout, ``float[N]`` each.

    Rows whose first episode did not end inside the rollout count as unsolved with return
    0 and the rollout's length.
    """
    done = batch["next", "done"].squeeze(-1)
    reward = batch["next", "reward"].squeeze(-1)
    n, t = done.shape
    ended = done.any(1)
    first = torch.where(ended, done.float().argmax(1), t - 1)
    steps = torch.arange(t).unsqueeze(0)
    in_first = steps <= first.unsqueeze(1)
    ret = (reward * in_first).sum(1)
    return {"return": torch.where(ended, ret, 0.0), "length": (first + 1).float(), "ended": ended}


def evaluate_maze(actor, maze: HeldOutMaze, episodes: int, *, seed: int = 0, deterministic: bool = False,
                  env_transforms: Callable[[], list] | None = None, device: str | torch.device = "cpu") -> dict:
    """Evaluate ``actor`` on ``episodes`` episodes of one held-out maze.

    Args:
        env_transforms: returns extra env transforms (e.g. ``[agent.primer()]`` for an LSTM
            student); ``InitTracker`` is always added.
    """
    env = TransformedEnv(maze.make_env(episodes, device=device, seed=seed),
                         Compose(InitTracker(), *(env_transforms() if env_transforms else [])))
    td = env.reset(levels=maze.levels(episodes, seed=seed))
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with torch.no_grad(), set_exploration_type(mode):
        batch = env.rollout(maze.max_steps, actor, tensordict=td, auto_reset=False,
                            break_when_any_done=False, break_when_all_done=True)
    stats = first_episode_stats(batch.cpu())
    solved = stats["ended"] & (stats["return"] > 0)
    return {"solved_rate": float(solved.float().mean()), "mean_return": float(stats["return"].mean()),
            "mean_length": float(stats["length"].mean())}


def evaluate_suite(actor, suite: str | dict[str, HeldOutMaze] = "minigrid", episodes: int = 10, *, seed: int = 0,
                   deterministic: bool = False, env_transforms: Callable[[], list] | None = None,
                   device: str | torch.device = "cpu") -> dict[str, float]:
    """Evaluate on every maze of a suite; keys ``<maze>/solved_rate`` etc. and ``mean/...``.

    The global torch RNG state is the same after the call as before it.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    mazes = load_suite(suite) if isinstance(suite, str) else suite
    out: dict[str, float] = {}
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for name, maze in mazes.items():
            for key, value in evaluate_maze(actor, maze, episodes, seed=seed, deterministic=deterministic,
                                            env_transforms=env_transforms, device=device).items():
                out[f"{name}/{key}"] = value
    for key in ("solved_rate", "mean_return", "mean_length"):
        values = [out[f"{name}/{key}"] for name in mazes]
        out[f"mean/{key}"] = sum(values) / len(values)
    return out
