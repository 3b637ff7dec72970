"""Value-based regret proxies as TensorDict modules: PVL, MaxMC, |advantage|, entropy.

Every score reads a collected ``[N, T]`` batch (after TorchRL's ``GAE``), computes a
per-step quantity, averages it over each complete episode and then over each level's
complete episodes, and returns a new ``[num_levels]`` tensordict::

    scores = PositiveValueLoss()(batch)   # level_id, score, num_episodes

Definitions (``A_t`` = GAE advantage, ``V_t`` = value, per episode of length ``T_ep``):

* ``PositiveValueLoss`` (paper eq. 1): ``(1/T_ep) Σ_t max(A_t, 0)``;
* ``MaxMC``: ``(1/T_ep) Σ_t max(G* - V_t, 0)`` with ``G*`` the highest undiscounted return
  seen on the level (the batch's complete episodes and any prior ``max_return``);
* ``ValueL1``: ``(1/T_ep) Σ_t |A_t|``;
* ``PolicyEntropy``: ``(1/T_ep) Σ_t H(π(·|s_t))``.

Which episodes count is the rule of :mod:`traced_rl.scoring.episodes`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from traced_rl.scoring.episodes import (
    Episodes,
    MissingKeyError,
    _per_step,
    check_finite,
    find_episodes,
    per_level_mean,
)

__all__ = ["EpisodeScore", "PositiveValueLoss", "MaxMC", "ValueL1", "PolicyEntropy", "SCORES", "make_score"]

OUT_KEYS = ["level_id", "score", "num_episodes"]


class EpisodeScore(TensorDictModuleBase):
    """Base class: a per-step quantity, averaged per episode, then per level.

    Subclasses implement :meth:`step_values`. :meth:`episode_scores` gives the
    per-episode values (for composing scores, see :class:`~traced_rl.scoring.RegretScore`).

    Args:
        done_key / level_id_key / is_init_key: where episode boundaries and levels are read.
    """

    name: str = "score"

    def __init__(self, *, done_key: NestedKey = ("next", "done"), level_id_key: NestedKey = "level_id",
                 is_init_key: NestedKey = "is_init", extra_in_keys: list[NestedKey] = ()):
        super().__init__()
        self.done_key, self.level_id_key, self.is_init_key = done_key, level_id_key, is_init_key
        self.in_keys = [done_key, level_id_key, *extra_in_keys]
        self.out_keys = list(OUT_KEYS)

    def episodes(self, batch: TensorDictBase) -> Episodes:
        return find_episodes(batch, done_key=self.done_key, level_id_key=self.level_id_key,
                             is_init_key=self.is_init_key)

    def step_values(self, batch: TensorDictBase, episodes: Episodes) -> torch.Tensor:
        """The per-step quantity, ``float[N, T]``."""
        raise NotImplementedError

    def episode_scores(self, batch: TensorDictBase, episodes: Episodes | None = None) -> torch.Tensor:
        """Per-segment score ``float[S]`` (every segment; use ``episodes.complete`` to filter)."""
        episodes = self.episodes(batch) if episodes is None else episodes
        return episodes.mean(self.step_values(batch, episodes))

    def level_extras(self, batch: TensorDictBase, episodes: Episodes) -> dict[str, tuple[torch.Tensor, str]]:
        """More per-level outputs, ``name -> (per-segment values [S], "mean" | "amax")``."""
        return {}

    def forward(self, batch: TensorDictBase) -> TensorDict:
        episodes = self.episodes(batch)
        return per_level_mean(episodes.level_id, self.episode_scores(batch, episodes), episodes.complete,
                              extra=self.level_extras(batch, episodes))

    def _float(self, batch: TensorDictBase, key: NestedKey) -> torch.Tensor:
        value = _per_step(batch, key)
        if not value.is_floating_point():
            raise ValueError(f"{key!r} must be a floating tensor, got {value.dtype}")
        check_finite(key, value)
        return value


class PositiveValueLoss(EpisodeScore):
    """PVL (paper eq. 1): mean over an episode of ``max(advantage, 0)``.

    Args:
        advantage_key: GAE advantages, ``[N, T, 1]`` (TorchRL's ``GAE`` writes ``"advantage"``).
    """

    name = "pvl"

    def __init__(self, advantage_key: NestedKey = "advantage", **kwargs):
        super().__init__(extra_in_keys=[advantage_key], **kwargs)
        self.advantage_key = advantage_key

    def step_values(self, batch: TensorDictBase, episodes: Episodes) -> torch.Tensor:
        return self._float(batch, self.advantage_key).clamp_min(0)


class ValueL1(EpisodeScore):
    """Mean absolute advantage over an episode (the reference's ``value_l1``)."""

    name = "value_l1"

    def __init__(self, advantage_key: NestedKey = "advantage", **kwargs):
        super().__init__(extra_in_keys=[advantage_key], **kwargs)
        self.advantage_key = advantage_key

    def step_values(self, batch: TensorDictBase, episodes: Episodes) -> torch.Tensor:
        return self._float(batch, self.advantage_key).abs()


class MaxMC(EpisodeScore):
    """MaxMC: mean over an episode of ``max(G* - V_t, 0)``.

    ``G*`` is the level's best undiscounted episode return: the max over this batch's
    complete episodes on the level and, if the batch has ``max_return_key`` (the level
    buffer's record, written per step by the loop), that prior value. The output also
    carries ``max_return`` per level, for the buffer to store.

    Args:
        value_key: the critic's ``V(s_t)``; reward_key: per-step rewards.
        max_return_key: optional prior best return per step (read at each episode's start).
    """

    name = "maxmc"

    def __init__(self, value_key: NestedKey = "state_value", reward_key: NestedKey = ("next", "reward"),
                 max_return_key: NestedKey = "max_return", **kwargs):
        super().__init__(extra_in_keys=[value_key, reward_key], **kwargs)
        self.value_key, self.reward_key, self.max_return_key = value_key, reward_key, max_return_key
        self.out_keys = [*OUT_KEYS, "max_return"]

    def _best_returns(self, batch: TensorDictBase, episodes: Episodes) -> torch.Tensor:
        """``G*`` of each segment's level, ``float[S]``."""
        returns = episodes.sum(self._float(batch, self.reward_key))
        levels, inverse = torch.unique(episodes.level_id, return_inverse=True)
        best = torch.full((levels.shape[0],), float("-inf"), dtype=returns.dtype, device=returns.device)
        best.scatter_reduce_(0, inverse[episodes.complete], returns[episodes.complete], "amax")
        if batch.get(self.max_return_key, None) is not None:
            prior = self._float(batch, self.max_return_key).reshape(-1)
            prior = prior[episodes.row * batch.shape[1] + episodes.start]
            best.scatter_reduce_(0, inverse, prior.to(best.dtype), "amax")
        return best[inverse]

    def step_values(self, batch: TensorDictBase, episodes: Episodes) -> torch.Tensor:
        best = episodes.broadcast(self._best_returns(batch, episodes))
        return (best - self._float(batch, self.value_key)).clamp_min(0)

    def level_extras(self, batch: TensorDictBase, episodes: Episodes) -> dict[str, tuple[torch.Tensor, str]]:
        return {"max_return": (self._best_returns(batch, episodes), "amax")}


class PolicyEntropy(EpisodeScore):
    """Mean policy entropy over an episode.

    Reads per-step entropies from ``entropy_key`` if the batch has it, else computes the
    categorical entropy of ``logits_key``.
    """

    name = "entropy"

    def __init__(self, logits_key: NestedKey = "logits", entropy_key: NestedKey = "entropy", **kwargs):
        super().__init__(**kwargs)
        self.logits_key, self.entropy_key = logits_key, entropy_key
        self.in_keys = [*self.in_keys, logits_key]

    def step_values(self, batch: TensorDictBase, episodes: Episodes) -> torch.Tensor:
        if batch.get(self.entropy_key, None) is not None:
            return self._float(batch, self.entropy_key)
        logits = batch.get(self.logits_key, None)
        if logits is None:
            raise MissingKeyError(f"PolicyEntropy needs {self.entropy_key!r} or {self.logits_key!r} in the batch")
        if tuple(logits.shape[:2]) != tuple(batch.shape):
            raise ValueError(f"{self.logits_key!r} must be [N, T, num_actions], got {tuple(logits.shape)}")
        check_finite(self.logits_key, logits)
        return torch.distributions.Categorical(logits=logits).entropy()


#: config names of the value-based scores
SCORES: dict[str, type[EpisodeScore]] = {
    "pvl": PositiveValueLoss,
    "maxmc": MaxMC,
    "value_l1": ValueL1,
    "entropy": PolicyEntropy,
}


def make_score(name: str, **kwargs) -> EpisodeScore:
    """A value score by config name (``"pvl"``, ``"maxmc"``, ``"value_l1"``, ``"entropy"``)."""
    if name not in SCORES:
        raise ValueError(f"unknown score {name!r}; choose from {sorted(SCORES)}")
    return SCORES[name](**kwargs)
