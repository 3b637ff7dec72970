"""Zero-shot evaluation on the held-out suites, mazes and BipedalWalker terrains (spec §8).

``evaluate_suite(actor, "minigrid", episodes=10)`` runs ``episodes`` episodes of every entry
of the suite, one per env slot of a fresh env made by the entry, and returns per entry the
solved rate (return > the entry's ``solved_threshold``: 0 for mazes, i.e. the goal was
reached; 230 for BipedalWalker), the mean return and the mean length, plus their means
over the suite. Stochastic policy by default (as the official code), deterministic on
request.

An entry is anything with ``make_env(num_envs, device=, seed=)``, ``max_steps`` and, for
level envs, ``levels(n, seed)``: a :class:`~traced_rl.envs.maze.HeldOutMaze` or a
:class:`~traced_rl.envs.bipedal.HeldOutTerrain`. Entries without levels (gymnasium's own
``BipedalWalker-v3`` / ``BipedalWalkerHardcore-v3``: ``is_gymnasium``) are reset without.
Returns are the env's raw rewards: the eval envs carry no reward scaling.

It never disturbs training: its envs are new (their own level slots and recurrent
states, through ``env_transforms``), and the global torch RNG is restored afterwards.
Every entry starts from torch seed ``seed``, so an entry's result does not depend on the
others, and the recipe's ``eval/`` metrics at a checkpoint equal what
``python -m traced_rl.eval --seed <run seed> --episodes <eval.episodes>`` gives for it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from traced_rl.envs.suites import load_suite

__all__ = ["run_episodes", "evaluate_entry", "evaluate_maze", "evaluate_suite", "first_episode_stats"]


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


def _has_levels(entry: Any) -> bool:
    return callable(getattr(entry, "levels", None)) and not getattr(entry, "is_gymnasium", False)


def run_episodes(actor, entry: Any, episodes: int, *, seed: int = 0, deterministic: bool = False,
                 env_transforms: Callable[[], list] | None = None,
                 device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Play ``episodes`` episodes of one held-out entry (maze or terrain) at once, one per
    env slot, and return each one's ``return``, ``length`` (``float[episodes]``) and
    ``solved`` (``bool[episodes]``: ended with a return above the entry's ``solved_threshold``).

    Deterministic given ``seed``: it seeds the env, the levels and the torch RNG the policy
    samples from (the global torch RNG is restored afterwards).

    Args:
        env_transforms: returns extra env transforms (e.g. ``[agent.primer()]`` for an LSTM
            student); ``InitTracker`` is always added.
    """
    env = TransformedEnv(entry.make_env(episodes, device=device, seed=seed),
                         Compose(InitTracker(), *(env_transforms() if env_transforms else [])))
    try:
        td = env.reset(levels=entry.levels(episodes, seed=seed)) if _has_levels(entry) else env.reset()
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        with torch.random.fork_rng(devices=[]), torch.no_grad(), set_exploration_type(mode):
            torch.manual_seed(seed)  # the policy's samples: the same for this entry whatever ran before
            batch = env.rollout(entry.max_steps, actor, tensordict=td, auto_reset=False,
                                break_when_any_done=False, break_when_all_done=True)
    finally:
        threads = torch.get_num_threads()
        env.close()
        torch.set_num_threads(threads)  # closing a TorchRL batched env raises the thread count
    stats = first_episode_stats(batch.cpu())
    solved = stats["ended"] & (stats["return"] > getattr(entry, "solved_threshold", 0.0))
    return {"return": stats["return"], "length": stats["length"], "solved": solved}


def evaluate_entry(actor, entry: Any, episodes: int, *, seed: int = 0, deterministic: bool = False,
                   env_transforms: Callable[[], list] | None = None, device: str | torch.device = "cpu") -> dict:
    """Solved rate, mean return and mean length of :func:`run_episodes` (same arguments)."""
    stats = run_episodes(actor, entry, episodes, seed=seed, deterministic=deterministic,
                         env_transforms=env_transforms, device=device)
    return {"solved_rate": float(stats["solved"].float().mean()), "mean_return": float(stats["return"].mean()),
            "mean_length": float(stats["length"].mean())}


#: the maze name of :func:`evaluate_entry` (kept for callers of the maze-only version)
evaluate_maze = evaluate_entry


def evaluate_suite(actor, suite: str | dict[str, Any] = "minigrid", episodes: int = 10, *, seed: int = 0,
                   deterministic: bool = False, env_transforms: Callable[[], list] | None = None,
                   device: str | torch.device = "cpu") -> dict[str, float]:
    """Evaluate on every entry of a suite (a name of :func:`traced_rl.envs.suites.load_suite`
    or a ``{name: entry}`` dict); keys ``<name>/solved_rate`` etc. and ``mean/...``.

    The global torch RNG state is the same after the call as before it.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    entries = load_suite(suite) if isinstance(suite, str) else suite
    out: dict[str, float] = {}
    for name, entry in entries.items():
        for key, value in evaluate_entry(actor, entry, episodes, seed=seed, deterministic=deterministic,
                                         env_transforms=env_transforms, device=device).items():
            out[f"{name}/{key}"] = value
    for key in ("solved_rate", "mean_return", "mean_length"):
        values = [out[f"{name}/{key}"] for name in entries]
        out[f"mean/{key}"] = sum(values) / len(values)
    return out
