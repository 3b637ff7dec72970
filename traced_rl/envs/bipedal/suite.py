"""Held-out BipedalWalker terrains (spec §6.4, paper appendix "BipedalWalker Environment").

Six entries, loaded with :func:`load_suite` (``"bipedal"``), in the paper's order:

* ``BipedalWalker-v3`` and ``BipedalWalkerHardcore-v3``: gymnasium's own envs
  (``gymnasium.make``, gymnasium's TimeLimit: 1600 / 2000 steps) wrapped by TorchRL's
  :class:`~torchrl.envs.GymEnv`; the reference used gym 0.15.7's stock envs the same way;
* ``Stairs``, ``PitGap``, ``Stump``, ``Roughness``: our :class:`BipedalLevelEnv` on one
  fixed parameter vector, 2000 steps, a fresh terrain seed every episode. The values are
  what the reference's test envs (``BipedalWalker-Med-*-v0``) actually generate:

  =========  ===================================  =====================================
  terrain    params (spec §6.4)                   the paper's wording
  =========  ===================================  =====================================
  Stairs     stair height [2, 2], stair_steps 5   "5 steps, step width 4-5"
             -> 0..4 steps of width 4 per flight
  PitGap     pit gap [5, 5] -> pits 1 + 5 = 6     "pit width exactly 5 units"
             steps between the walls' left edges
             (a 5-step opening)
  Stump      stump height [2, 2], width 1         "stump width 1-2"
  Roughness  ground_roughness 5, no obstacles     "noise 5"
  =========  ===================================  =====================================

  Roughness is 0 on the first three (flat ground between obstacles).

Every entry has ``solved_threshold = 230`` (an episode is solved iff its raw return
exceeds it, spec §8) and ``make_env(num_envs, seed)`` returning a TorchRL env with batch
``[num_envs]``, key ``"observation"`` ``float32[24]`` and action ``float32[4]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torchrl.envs import EnvBase, GymEnv, SerialEnv

from traced_rl.envs.bipedal.env import BipedalLevelEnv
from traced_rl.envs.bipedal.generators import draw_seeds
from traced_rl.envs.bipedal.level import BipedalLevel
from traced_rl.envs.bipedal.walker import MAX_EPISODE_STEPS

__all__ = ["HeldOutTerrain", "SUITES", "SOLVED_THRESHOLD", "load_suite", "load_bipedal_suite", "get_terrain"]

SUITES: tuple[str, ...] = ("bipedal",)
#: an episode counts as solved iff its raw return exceeds this (spec §8)
SOLVED_THRESHOLD = 230.0


@dataclass(frozen=True)
class HeldOutTerrain:
    """One held-out BipedalWalker terrain.

    Attributes:
        name: paper name, e.g. ``"PitGap"``, ``"BipedalWalkerHardcore-v3"``.
        env_id: the env the reference evaluated on (gymnasium id or the reference's id).
        params: the 8 level parameters for our terrains; ``None`` for gymnasium's own envs.
        max_steps: episode step limit.
        solved_threshold: raw-return threshold for "solved" (230).
    """

    name: str
    env_id: str
    params: tuple[float, ...] | None
    max_steps: int
    solved_threshold: float = SOLVED_THRESHOLD

    @property
    def is_gymnasium(self) -> bool:
        """Whether this is one of gymnasium's stock envs (no level parameters)."""
        return self.params is None

    def levels(self, n: int, seed: int = 0) -> BipedalLevel:
        """``n`` episodes' levels, ``BipedalLevel[n]``: this terrain's params, seeds drawn
        from ``torch.Generator().manual_seed(seed)`` (deterministic given ``seed``)."""
        if self.params is None:
            raise ValueError(f"{self.name} is gymnasium's own env: it has no level parameters")
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        seeds = draw_seeds(n, torch.Generator().manual_seed(int(seed)))
        return BipedalLevel.from_params(torch.tensor(self.params).expand(n, -1), seeds)

    def make_env(self, num_envs: int = 1, *, seed: int | None = None,
                 device: torch.device | str = "cpu") -> EnvBase:
        """A TorchRL env for evaluation, batch ``[num_envs]``, new terrain every episode.

        Ours: a :class:`BipedalLevelEnv` with ``resample_seeds=True`` and this terrain loaded
        in every slot (seeds from ``seed``). Gymnasium's: a ``SerialEnv`` of ``GymEnv``
        (gymnasium's terrain RNG, seeded by ``env.set_seed(seed)``). Outputs on ``device``
        (the simulation runs on the CPU).
        """
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if self.params is None:
            env = SerialEnv(num_envs, _GymFactory(self.env_id), device=device)
            if seed is not None:
                env.set_seed(int(seed))
            return env
        env = BipedalLevelEnv(num_envs, max_steps=self.max_steps, resample_seeds=True, seed=seed, device=device)
        env.reset(levels=self.levels(num_envs, 0 if seed is None else int(seed)))
        return env


@dataclass(frozen=True)
class _GymFactory:
    """Picklable ``GymEnv`` constructor (SerialEnv / ParallelEnv workers call it)."""

    env_id: str

    def __call__(self) -> GymEnv:
        return GymEnv(self.env_id)


_FLAT = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)  # every obstacle off, roughness 0, stair_steps 1


def _with(**values: float) -> tuple[float, ...]:
    index = {"ground_roughness": 0, "pit_gap": (1, 2), "stump_height": (3, 4), "stair_height": (5, 6), "stair_steps": 7}
    p = list(_FLAT)
    for name, v in values.items():
        for i in (index[name] if isinstance(index[name], tuple) else (index[name],)):
            p[i] = float(v)
    return tuple(p)


_ALL: dict[str, HeldOutTerrain] = {
    t.name: t
    for t in (
        HeldOutTerrain("BipedalWalker-v3", "BipedalWalker-v3", None, 1600),
        HeldOutTerrain("BipedalWalkerHardcore-v3", "BipedalWalkerHardcore-v3", None, 2000),
        HeldOutTerrain("Stairs", "BipedalWalker-Med-Stairs-v0", _with(stair_height=2, stair_steps=5), MAX_EPISODE_STEPS),
        HeldOutTerrain("PitGap", "BipedalWalker-Med-PitGap-v0", _with(pit_gap=5), MAX_EPISODE_STEPS),
        HeldOutTerrain("Stump", "BipedalWalker-Med-StumpHeight-v0", _with(stump_height=2), MAX_EPISODE_STEPS),
        HeldOutTerrain("Roughness", "BipedalWalker-Med-Roughness-v0", _with(ground_roughness=5), MAX_EPISODE_STEPS),
    )
}


def load_suite(name: str = "bipedal") -> dict[str, HeldOutTerrain]:
    """The named suite as an ordered ``{terrain name: HeldOutTerrain}`` (a fresh dict).

    ``"bipedal"``: the paper's six held-out terrains. Raises ``ValueError`` for other names.
    """
    if name not in SUITES:
        raise ValueError(f"unknown BipedalWalker suite {name!r}; valid suites: {', '.join(SUITES)}")
    return dict(_ALL)


def load_bipedal_suite() -> dict[str, HeldOutTerrain]:
    """``load_suite("bipedal")``."""
    return load_suite("bipedal")


def get_terrain(name: str) -> HeldOutTerrain:
    """A held-out terrain by paper name."""
    if name not in _ALL:
        raise ValueError(f"unknown held-out terrain {name!r}; choose from {', '.join(_ALL)}")
    return _ALL[name]
