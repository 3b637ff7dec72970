"""`BufferLevelSource`: replay rollouts that draw a new buffer level at every episode end.

The official runner (spec §3.1, §9 item 9) starts a replay rollout with one Task-Priority
draw per worker and, whenever a worker's episode ends, draws a *new* level for it from the
buffer; staleness counts every draw. ``BufferLevelSource`` is that as a
:class:`~traced_rl.envs.level_source.LevelSource`::

    source = BufferLevelSource(buffer)
    idx, levels, ids = source.start(num_envs)          # the first draw of every slot
    td = env.reset(levels=levels, level_ids=ids)
    with use_level_source(env, source):                 # episode ends draw again
        batch = env.rollout(T, policy, tensordict=td, break_when_any_done=False, auto_reset=False)
    source.num_draws, source.distinct_levels()          # bookkeeping of the rollout

Every draw is one batched ``LevelBuffer.sample_replay_levels(k)`` for the ``k`` slots
that ended on that step (sequential draws inside, staleness updated after each), and the
ids travel in the batch's ``level_id`` key, so each episode's score goes to the level it
played. ``level_buffer.replay_draws: episode | rollout`` chooses between this and one
level per slot for the whole rollout.
"""

from __future__ import annotations

from typing import Any

import torch

from traced_rl.curriculum.buffer import LevelBuffer

__all__ = ["BufferLevelSource", "REPLAY_DRAWS"]

#: ``episode``: a new draw at every episode end (official code); ``rollout``: one level per
#: slot for the whole rollout (paper Alg. 1: a batch of B levels, one trajectory each)
REPLAY_DRAWS = ("episode", "rollout")


class BufferLevelSource:
    """Draws replay levels from a :class:`LevelBuffer` by Task Priority, and records them.

    Attributes:
        draws: ``int64[D]`` buffer slot of every draw so far, in draw order (``start``'s
            first, then each auto-reset's, slots that ended on one step in slot order).
        draw_ids: ``int64[D]`` level id of each draw.
    """

    def __init__(self, buffer: LevelBuffer):
        self.buffer = buffer
        self._slots: list[torch.Tensor] = []
        self._ids: list[torch.Tensor] = []

    def start(self, n: int) -> tuple[torch.Tensor, Any, torch.Tensor]:
        """Forget earlier draws and draw the first level of ``n`` slots.

        Returns:
            ``(slots int64[n], levels[n], level_ids int64[n])``.
        """
        self._slots, self._ids = [], []
        slots, levels, ids = self._draw(n)
        return slots, levels, ids

    def draw(self, n: int) -> tuple[Any, torch.Tensor]:
        """``n`` levels by Task Priority for ``n`` slots whose episodes just ended."""
        _, levels, ids = self._draw(n)
        return levels, ids

    def _draw(self, n: int) -> tuple[torch.Tensor, Any, torch.Tensor]:
        slots, levels = self.buffer.sample_replay_levels(n)
        ids = self.buffer.level_ids(slots)
        self._slots.append(slots)
        self._ids.append(ids)
        return slots, levels, ids

    @property
    def draws(self) -> torch.Tensor:
        return torch.cat(self._slots) if self._slots else torch.zeros(0, dtype=torch.int64)

    @property
    def draw_ids(self) -> torch.Tensor:
        return torch.cat(self._ids) if self._ids else torch.zeros(0, dtype=torch.int64)

    @property
    def num_draws(self) -> int:
        """Buffer draws since :meth:`start` (``n`` of its own plus one per episode end)."""
        return sum(s.numel() for s in self._slots)

    def distinct_levels(self) -> int:
        """Distinct level ids drawn since :meth:`start`."""
        return int(self.draw_ids.unique().numel())
