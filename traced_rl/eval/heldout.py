"""Zero-shot evaluation on the held-out suites, mazes and BipedalWalker terrains (spec §8).

``evaluate_suite(actor, "minigrid", episodes=10)`` runs ``episodes`` episodes of every entry
of the suite in a fresh env made by the entry and returns per entry the solved rate
(return > the entry's ``solved_threshold``: 0 for mazes, i.e. the goal was reached; 230 for
BipedalWalker), the mean return and the mean length, plus their means over the suite.
Stochastic policy by default (as the official code), deterministic on request.

Two protocols (``protocol=``, see :data:`PROTOCOLS` and docs/evaluation.md):

* ``"slots"`` (the default): ``episodes`` env slots, one episode each, all at once; every
  slot's first episode counts, so each start state (level / terrain seed) is weighted once
  whatever the episode's length;
* ``"official"``: the official ``eval.py`` (spec §8): ``workers`` env slots (default 2)
  play episodes back to back until ``episodes`` episodes have finished in total, counted in
  the order they finish (slots in index order within a step). Slots whose episodes are
  short finish more of them, so short episodes are over-represented, as in the official
  numbers. Every new episode starts on a fresh start state: a level drawn from the entry's
  ``levels`` (procedural mazes; BipedalWalker terrains draw a fresh terrain seed at every
  reset, ``resample_seeds``), gymnasium's next terrain for its own envs; the same layout for
  the fixed mazes. Recurrent states restart from zero at every episode start (the env's
  ``InitTracker`` marks it, the LSTM and the primer reset on it).

An entry is anything with ``make_env(num_envs, device=, seed=)``, ``max_steps`` and, for
level envs, ``levels(n, seed)``: a :class:`~traced_rl.envs.maze.HeldOutMaze` or a
:class:`~traced_rl.envs.bipedal.HeldOutTerrain`. Entries without levels (gymnasium's own
``BipedalWalker-v3`` / ``BipedalWalkerHardcore-v3``: ``is_gymnasium``) are reset without.
Returns are the env's raw rewards: the eval envs carry no reward scaling.

It never disturbs training: its envs are new (their own level slots and recurrent
states, through ``env_transforms``), and the global torch RNG is restored afterwards.
Every entry starts from torch seed ``seed``, so an entry's result does not depend on the
others, and the recipe's ``eval/`` metrics at a checkpoint equal what
``python -m traced_rl.eval --seed <run seed> --episodes <eval.episodes>`` gives for it
(plus ``--protocol official --workers <eval.workers>`` for a recipe on ``eval.protocol=official``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from itertools import islice
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from traced_rl.envs.maze.rollout import MazeRollout
from traced_rl.envs.suites import load_suite

__all__ = ["PROTOCOLS", "OFFICIAL_WORKERS", "check_protocol", "run_episodes", "evaluate_entry", "evaluate_maze", "evaluate_suite",
           "first_episode_stats"]

#: the evaluation protocols: ``"slots"`` (default: one episode per env slot, all at once) and
#: ``"official"`` (``workers`` slots play until ``episodes`` episodes finished, spec §8)
PROTOCOLS: tuple[str, ...] = ("slots", "official")
#: env slots of the ``"official"`` protocol unless told (the official ``eval.py`` default)
OFFICIAL_WORKERS = 2


def check_protocol(protocol: str, workers: int = OFFICIAL_WORKERS) -> None:
    """``ValueError`` naming the value for an unknown ``protocol`` or ``workers < 1``."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {', '.join(map(repr, PROTOCOLS))}; got {protocol!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers (env slots of the 'official' protocol) must be an int >= 1; got {workers!r}")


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


@contextmanager
def held_out_env(entry: Any, num_envs: int, seed: int = 0, *,
                 env_transforms: Callable[[], list] | None = None,
                 device: str | torch.device = "cpu") -> Iterator[tuple[TransformedEnv, TensorDictBase]]:
    """``with held_out_env(entry, n, seed) as (env, td):`` a fresh eval env of held-out
    ``entry`` with ``n`` slots (``InitTracker`` + ``env_transforms()``), reset on
    ``entry.levels(n, seed=seed)`` for level envs (plainly for gymnasium's own), and ``td``
    its first observation (``[n]``). Closed on exit, the torch thread count kept.

    What every protocol here plays in; for code that plays its own episodes of a held-out
    entry (the probe, :mod:`traced_rl.eval.probe`)."""
    env = TransformedEnv(entry.make_env(num_envs, device=device, seed=seed),
                         Compose(InitTracker(), *(env_transforms() if env_transforms else [])))
    try:
        td = env.reset(levels=entry.levels(num_envs, seed=seed)) if _has_levels(entry) else env.reset()
        yield env, td
    finally:
        threads = torch.get_num_threads()
        env.close()
        torch.set_num_threads(threads)  # closing a TorchRL batched env raises the thread count


def _maze_rollout(env: TransformedEnv, actor, fused: bool) -> MazeRollout | None:
    """The fused loops for the maze student (the same numbers, faster), else ``None``: TorchRL's."""
    return MazeRollout(env, actor) if fused and MazeRollout.mismatch(env, actor) is None else None


def run_episodes(actor, entry: Any, episodes: int, *, seed: int = 0, deterministic: bool = False,
                 env_transforms: Callable[[], list] | None = None, device: str | torch.device = "cpu",
                 protocol: str = "slots", workers: int = OFFICIAL_WORKERS, fused: bool = True) -> dict[str, torch.Tensor]:
    """Play ``episodes`` episodes of one held-out entry (maze or terrain) and return each
    one's ``return``, ``length`` (``float[episodes]``), ``solved`` (``bool[episodes]``: ended
    with a return above the entry's ``solved_threshold``) and ``slot`` (``int64[episodes]``:
    the env slot that played it).

    ``protocol="slots"``: all at once, one per env slot (``slot = 0..episodes-1``).
    ``protocol="official"``: ``workers`` env slots play episodes back to back until
    ``episodes`` have finished, in the order they finish (see the module docstring).

    Deterministic given ``seed``: it seeds the env, the levels and the torch RNG the policy
    samples from (the global torch RNG is restored afterwards).

    Args:
        env_transforms: returns extra env transforms (e.g. ``[agent.primer()]`` for an LSTM
            student); ``InitTracker`` is always added.
        protocol: ``"slots"`` or ``"official"`` (:data:`PROTOCOLS`).
        workers: env slots of the ``"official"`` protocol (default 2); unused by ``"slots"``.
        fused: play the maze student (``MazeAgent.actor_step`` in a maze env with its
            primer) with :class:`~traced_rl.envs.maze.rollout.MazeRollout`'s loops
            (``first_episodes`` for ``"slots"``, ``play`` for ``"official"``) instead of
            TorchRL's step loop: the same numbers (tested equal), without the per-step
            TensorDict work. ``False``: TorchRL's loop for every policy.
    """
    check_protocol(protocol, workers)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if protocol == "official":
        return _run_official(actor, entry, episodes, workers, seed=seed, deterministic=deterministic,
                             env_transforms=env_transforms, device=device, fused=fused)
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with held_out_env(entry, episodes, seed, env_transforms=env_transforms, device=device) as (env, td), \
            torch.random.fork_rng(devices=[]), torch.no_grad(), set_exploration_type(mode):
        torch.manual_seed(seed)  # the policy's samples: the same for this entry whatever ran before
        rollout = _maze_rollout(env, actor, fused)
        if rollout is not None:
            stats = rollout.first_episodes(int(entry.max_steps), td)
        else:
            stats = _first_episodes(env, actor, td, int(entry.max_steps))
    solved = stats["ended"] & (stats["return"] > getattr(entry, "solved_threshold", 0.0))
    return {"return": stats["return"], "length": stats["length"], "solved": solved,
            "slot": torch.arange(episodes)}


def _first_episodes(env: TransformedEnv, actor, td: TensorDictBase, max_steps: int) -> dict[str, torch.Tensor]:
    """``first_episode_stats(env.rollout(max_steps, actor, tensordict=td, auto_reset=False,
    break_when_all_done=True))`` without keeping the rollout (tested equal).

    The rollout of a large maze is ``N x max_steps`` steps (100 x 20 402 for the XL perfect
    maze: more than 24 GB), so this keeps only each slot's return, length and end. As the
    rollout, it steps the slots whose first episode is still going (the ``"_step"`` mask)
    and stops when none is."""
    n = td.numel()
    ret = torch.zeros(n, dtype=torch.float64)  # [N] return of each slot's first episode so far
    length = torch.zeros(n, dtype=torch.int64)  # [N] its steps so far
    active = torch.ones(n, dtype=torch.bool)  # [N] slots whose first episode is going on
    for i in range(max_steps):
        td.update(actor(td))
        td = env.step(td)
        nxt = td.get("next")
        done = torch.zeros(n, dtype=torch.bool)
        for key in env.done_keys:
            done |= nxt.get(key).reshape(n).cpu()
        ret += torch.where(active, nxt.get("reward").reshape(n).cpu().double(), 0.0)
        length += active.long()
        active &= ~done
        if i == max_steps - 1 or not bool(active.any()):
            break
        td = step_mdp(td)
        td.set("_step", active.view(td.shape).to(td.device))
    ended = ~active
    # as first_episode_stats: a first episode that did not end is unsolved with return 0 and
    # the rollout's length (a slot that never ended was stepped at every step: its length)
    return {"return": torch.where(ended, ret, 0.0).float(), "length": length.float(), "ended": ended}


def _run_official(actor, entry: Any, episodes: int, workers: int, *, seed: int, deterministic: bool,
                  env_transforms: Callable[[], list] | None, device: str | torch.device,
                  fused: bool) -> dict[str, torch.Tensor]:
    """The ``"official"`` protocol of :func:`run_episodes`.

    Per step: the actor acts in all ``workers`` slots, the env steps, the slots whose
    episode ended (``("next", "done")``) report it in slot order until ``episodes`` are in,
    and only those slots are reset (a ``_reset`` mask), with fresh levels for level envs:
    ``entry.levels(k, seed=s)`` with ``s`` drawn from ``torch.Generator().manual_seed(seed)``
    (the first ``workers`` levels are ``entry.levels(workers, seed=seed)``, as ``"slots"``).
    The maze student steps through :meth:`~traced_rl.envs.maze.rollout.MazeRollout.play`
    (``fused``), everything else through TorchRL's step and reset.
    """
    has_levels = _has_levels(entry)
    level_seeds = torch.Generator().manual_seed(int(seed))

    def fresh_levels(k: int):
        return entry.levels(k, seed=int(torch.randint(2**62, (1,), generator=level_seeds)))

    # every slot ends an episode within max_steps steps, so this many steps always suffice
    step_limit = -(-episodes // workers) * int(entry.max_steps)
    returns: list[float] = []
    lengths: list[int] = []
    slots: list[int] = []
    with held_out_env(entry, workers, seed, env_transforms=env_transforms, device=device) as (env, td):
        ret = torch.zeros(workers, dtype=torch.float64)  # [W] return of each slot's current episode
        length = torch.zeros(workers, dtype=torch.int64)  # [W] its steps so far
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        with torch.random.fork_rng(devices=[]), torch.no_grad(), set_exploration_type(mode):
            torch.manual_seed(seed)  # the policy's samples: the same for this entry whatever ran before
            levels = fresh_levels if has_levels else None
            rollout = _maze_rollout(env, actor, fused)
            steps = rollout.play(td, levels) if rollout is not None else _torchrl_steps(env, actor, td, levels)
            for reward, done in islice(steps, step_limit):
                ret += reward.double()
                length += 1
                for s in done.nonzero().squeeze(-1).tolist():
                    if len(returns) < episodes:
                        returns.append(float(ret[s]))
                        lengths.append(int(length[s]))
                        slots.append(s)
                if len(returns) >= episodes:
                    break
                ret[done] = 0.0
                length[done] = 0
            else:
                raise RuntimeError(f"{getattr(entry, 'name', entry)}: {workers} slots finished only {len(returns)} of "
                                   f"{episodes} episodes in {step_limit} steps; does its env end episodes at "
                                   f"max_steps={entry.max_steps}?")
    ret_t = torch.tensor(returns, dtype=torch.float32)
    return {"return": ret_t, "length": torch.tensor(lengths, dtype=torch.float32),
            "solved": ret_t > getattr(entry, "solved_threshold", 0.0), "slot": torch.tensor(slots, dtype=torch.int64)}


def _torchrl_steps(env: TransformedEnv, actor, td: TensorDictBase,
                   levels: Callable[[int], Any] | None) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
    """TorchRL's loop of the ``"official"`` protocol: ``(reward float[W], done bool[W])`` per
    step; before the next step the ended slots are reset (``levels(k)`` fresh levels, if given)."""
    n = td.numel()
    while True:
        nxt = env.step(actor(td)).get("next")
        done_key = nxt.get("done")  # [W, 1]
        done = done_key.reshape(n).cpu()
        yield nxt.get("reward").reshape(n).cpu(), done
        td = nxt
        if bool(done.any()):
            td.set("_reset", done_key.clone())
            td = env.reset(td, levels=levels(int(done.sum()))) if levels is not None else env.reset(td)


def evaluate_entry(actor, entry: Any, episodes: int, *, seed: int = 0, deterministic: bool = False,
                   env_transforms: Callable[[], list] | None = None, device: str | torch.device = "cpu",
                   protocol: str = "slots", workers: int = OFFICIAL_WORKERS) -> dict:
    """Solved rate, mean return and mean length of :func:`run_episodes` (same arguments)."""
    stats = run_episodes(actor, entry, episodes, seed=seed, deterministic=deterministic,
                         env_transforms=env_transforms, device=device, protocol=protocol, workers=workers)
    return {"solved_rate": float(stats["solved"].float().mean()), "mean_return": float(stats["return"].mean()),
            "mean_length": float(stats["length"].mean())}


#: the maze name of :func:`evaluate_entry` (kept for callers of the maze-only version)
evaluate_maze = evaluate_entry


def evaluate_suite(actor, suite: str | dict[str, Any] = "minigrid", episodes: int = 10, *, seed: int = 0,
                   deterministic: bool = False, env_transforms: Callable[[], list] | None = None,
                   device: str | torch.device = "cpu", protocol: str = "slots",
                   workers: int = OFFICIAL_WORKERS,
                   progress: Callable[[str, int, int], None] | None = None) -> dict[str, float]:
    """Evaluate on every entry of a suite (a name of :func:`traced_rl.envs.suites.load_suite`
    or a ``{name: entry}`` dict); keys ``<name>/solved_rate`` etc. and ``mean/...``.
    ``protocol`` and ``workers`` as :func:`run_episodes`; ``progress(name, i, n)`` is called
    before the ``i``-th (from 0) of the ``n`` entries.

    The global torch RNG state is the same after the call as before it.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    check_protocol(protocol, workers)
    entries = load_suite(suite) if isinstance(suite, str) else suite
    out: dict[str, float] = {}
    for i, (name, entry) in enumerate(entries.items()):
        if progress is not None:
            progress(name, i, len(entries))
        for key, value in evaluate_entry(actor, entry, episodes, seed=seed, deterministic=deterministic,
                                         env_transforms=env_transforms, device=device, protocol=protocol,
                                         workers=workers).items():
            out[f"{name}/{key}"] = value
    for key in ("solved_rate", "mean_return", "mean_length"):
        values = [out[f"{name}/{key}"] for name in entries]
        out[f"mean/{key}"] = sum(values) / len(values)
    return out
