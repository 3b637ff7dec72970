"""`MazeRollout`: TorchRL's ``env.rollout`` for the maze student, in plain tensor ops.

``MazeRollout(env, actor)(T, td)`` returns what

    env.rollout(T, actor, tensordict=td, break_when_any_done=False, auto_reset=False)

returns for ``env = TransformedEnv(MazeEnv, Compose(InitTracker(), primer))`` and a policy
with the fused actor's ``act`` (:class:`~traced_rl.agents.maze.MazeActorStep`): the same
``[N, T]`` TensorDict, key for key and bit for bit, with the same random draws (the
policy's samples from torch's global generator, the level source's draws and the env's
start directions, in the same order) and the env left in the same state
(``tests/test_rollout.py``). TorchRL's loop spends ~0.5 ms a step on TensorDict
bookkeeping (step_mdp, transforms, spec checks, the auto-reset merge), more than the maze's
dynamics and the student's step together; here a step is the env's dynamics
(:meth:`MazeEnv._advance`), its auto-reset (:meth:`MazeEnv._restart`) and the policy's
``act``, and the batch is stacked once at the end.

The policy protocol: ``act(image, direction, is_init, h, c, conv) -> (embed, h, c, logits,
action, log_prob)`` on ``[N, ...]`` tensors, as :meth:`MazeActorStep.act` (``conv``: its
encoder's ``dense_conv()``, built once per rollout, or ``None``); the key names
are those of TorchRL's ``LSTMModule`` (``recurrent_state_h`` / ``_c``), read off the
policy's ``lstm``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from itertools import islice
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import InitTracker, TensorDictPrimer, TransformedEnv

from traced_rl.envs.maze.env import MazeEnv

__all__ = ["MazeRollout"]

_ENV_KEYS = ("image", "direction", "level_id")


def _state_keys(actor) -> tuple[str, str]:
    """The policy's recurrent state keys (``recurrent_state_h``, ``_c``), read off its LSTM."""
    return tuple(k if isinstance(k, str) else k[-1] for k in actor.lstm.in_keys[1:3])


class MazeRollout:
    """A drop-in for ``env.rollout(steps, actor, tensordict=td, break_when_any_done=False,
    auto_reset=False)`` (see the module docstring).

    Args:
        env: ``TransformedEnv(MazeEnv, Compose(InitTracker(), primer))``, the recipe's env.
        actor: a module with ``act`` and ``lstm`` (:class:`~traced_rl.agents.maze.MazeActorStep`).

    Raises ``ValueError`` naming what differs when ``env`` or ``actor`` is not of that form.
    """

    def __init__(self, env: TransformedEnv, actor):
        why = self.mismatch(env, actor)
        if why is not None:
            raise ValueError(why)
        self.init_key = env.transform[0].init_key
        self.h_key, self.c_key = _state_keys(actor)
        self.env, self.base, self.actor = env, env.base_env, actor
        self.log_prob_key = getattr(actor, "log_prob_key", "action_log_prob")

    @staticmethod
    def mismatch(env, actor) -> str | None:
        """Why ``MazeRollout(env, actor)`` would be refused, or ``None`` if it fits."""
        if not isinstance(env, TransformedEnv) or not isinstance(env.base_env, MazeEnv):
            return f"MazeRollout needs a TransformedEnv around a MazeEnv, got {type(env).__name__}"
        kinds = [type(t) for t in env.transform]
        if kinds != [InitTracker, TensorDictPrimer]:
            return (f"MazeRollout needs the transforms InitTracker, TensorDictPrimer (the LSTM's primer); "
                    f"got {', '.join(k.__name__ for k in kinds)}")
        if not (hasattr(actor, "act") and hasattr(actor, "lstm")):
            return f"MazeRollout needs a policy with act() and lstm (MazeActorStep), got {type(actor).__name__}"
        if actor.lstm.recurrent_mode:
            return "MazeRollout needs the policy's LSTM out of recurrent mode (one step at a time)"
        keys = sorted(env.transform[1].primers.keys())
        if keys != sorted(_state_keys(actor)):
            return f"the primer's keys {keys} are not the policy's states {list(_state_keys(actor))}"
        return None

    def _start(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, ...]:
        """``image, direction, level_id, is_init, h, c`` of a reset tensordict (no slot done)."""
        n = self.base.num_envs
        done0 = tensordict.get("done")
        if bool(done0.any()):
            raise ValueError("MazeRollout starts from a reset tensordict (no slot done); got done slots "
                             f"{done0.reshape(n).nonzero().squeeze(-1).tolist()}")
        return (*(tensordict.get(k) for k in _ENV_KEYS), tensordict.get(self.init_key),
                tensordict.get(self.h_key), tensordict.get(self.c_key))

    def first_episodes(self, max_steps: int, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """Each slot's first episode from the reset ``tensordict`` ``[N]``: ``return float[N]``,
        ``length float[N]`` and ``ended bool[N]``, as the held-out evaluation's TorchRL loop
        (:func:`traced_rl.eval.heldout.run_episodes`, ``"slots"``) returns them, with the
        same policy draws (tested equal).

        As there, every slot is stepped until no first episode is going on or ``max_steps``
        steps were taken (a slot whose episode ended keeps moving, unseen, because the env
        steps all its slots), nothing is kept but the sums, and nothing auto-resets: a first
        episode that did not end counts as unsolved with return 0 and length ``max_steps``.
        """
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        n = self.base.num_envs
        ret = torch.zeros(n, dtype=torch.float64)  # [N] return of each slot's first episode so far
        length = torch.zeros(n, dtype=torch.int64)  # [N] its steps so far
        active = torch.ones(n, dtype=torch.bool)  # [N] slots whose first episode is going on
        for reward, done in islice(self.play(tensordict, restart=False), max_steps):
            ret += torch.where(active, reward.double(), 0.0)
            length += active.long()
            active &= ~done
            if not bool(active.any()):
                break
        ended = ~active
        return {"return": torch.where(ended, ret, 0.0).float(), "length": length.float(), "ended": ended}

    def play(self, tensordict: TensorDictBase, levels: Callable[[int], Any] | None = None, *,
             restart: bool = True) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """Step every slot from the reset ``tensordict`` ``[N]``, episode after episode, and
        yield each step's ``reward float[N]`` and ``done bool[N]`` (on the CPU); stop
        iterating when you have enough.

        Before the next step, the slots whose episode ended restart, as
        ``env.reset(td with "_reset" = done, levels=levels(k))`` would restart them
        (``k`` ended slots, in slot order; without ``levels``, each replays its own level):
        the env's own reset loads the levels and starts the episodes, the recurrent state
        of those slots restarts from zero and ``is_init`` marks them. This is the held-out
        evaluation's ``"official"`` loop (:func:`traced_rl.eval.heldout.run_episodes`) with
        the same numbers and random draws (tested equal), without the per-step TensorDicts.
        ``restart=False``: nothing restarts, ended slots keep moving (:meth:`first_episodes`).
        """
        base, n = self.base, self.base.num_envs
        image, direction, _, is_init, h, c = self._start(tensordict)
        hidden = h.shape[-1]
        conv = self.actor.encoder.dense_conv() if hasattr(self.actor.encoder, "dense_conv") else None
        false = torch.zeros(n, 1, dtype=torch.bool, device=base.device)
        while True:
            _, h, c, _, action, _ = self.actor.act(image, direction, is_init, h, c, conv)
            reward, terminated, truncated = base._advance(action)
            done = terminated | truncated  # [N, 1]
            yield reward.reshape(n).cpu(), done.reshape(n).cpu()
            h, c = h.view(n, 1, hidden), c.view(n, 1, hidden)
            if restart and bool(done.any()):
                mask = TensorDict._new_unsafe({"_reset": done}, batch_size=base.batch_size, device=base.device)
                k = int(done.sum())
                out = base._reset(mask) if levels is None else base._reset(mask, levels=levels(k))
                image, direction = out.get("image"), out.get("direction")
                ended = done.unsqueeze(-1)  # [N, 1, 1]
                h, c = h.masked_fill(ended, 0.0), c.masked_fill(ended, 0.0)  # the primer's reset
                is_init = done
            else:
                image, direction, is_init = base._observe(), base._s.dir.clone(), false

    def __call__(self, steps: int, tensordict: TensorDictBase) -> TensorDictBase:
        """``tensordict``: the env's reset output ``[N]``; returns the ``[N, steps]`` batch."""
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        base, n = self.base, self.base.num_envs
        image, direction, level_id, is_init, h, c = self._start(tensordict)  # h, c: [N, 1, H]
        hidden = h.shape[-1]
        false = torch.zeros(n, 1, dtype=torch.bool, device=base.device)
        root = {k: [] for k in (*_ENV_KEYS, self.init_key, self.h_key, self.c_key, "embed", "features", "logits",
                                "action", self.log_prob_key)}
        nxt = {k: [] for k in (*_ENV_KEYS, "done", "terminated", "truncated", "reward", self.h_key, self.c_key)}
        # the encoder's conv matrix once per rollout (the parameters do not change within it)
        conv = self.actor.encoder.dense_conv() if hasattr(self.actor.encoder, "dense_conv") else None
        for _ in range(steps):
            embed, h_new, c_new, logits, action, log_prob = self.actor.act(image, direction, is_init, h, c, conv)
            for key, value in ((("image", image), ("direction", direction), ("level_id", level_id),
                                (self.init_key, is_init), (self.h_key, h), (self.c_key, c), ("embed", embed),
                                ("features", h_new), ("logits", logits), ("action", action),
                                (self.log_prob_key, log_prob))):
                root[key].append(value)
            reward, terminated, truncated = base._advance(action)
            done = terminated | truncated
            h, c = h_new.view(n, 1, hidden), c_new.view(n, 1, hidden)
            image, direction, level_id = base._observe(), base._s.dir.clone(), base._s.level_id.clone()
            for key, value in ((("image", image), ("direction", direction), ("level_id", level_id), ("done", done),
                                ("terminated", terminated), ("truncated", truncated), ("reward", reward),
                                (self.h_key, h), (self.c_key, c))):
                nxt[key].append(value)
            reset = done.view(n)
            if bool(reset.any()):
                slots = reset.nonzero().squeeze(-1)
                base._restart(slots)
                image = image.clone()
                image[slots] = base._observe(slots)
                direction = torch.where(reset, base._s.dir, direction)
                level_id = torch.where(reset, base._s.level_id, level_id)
                ended = done.unsqueeze(-1)  # [N, 1, 1]
                h, c = h.masked_fill(ended, 0.0), c.masked_fill(ended, 0.0)  # as TorchRL's reset merge
                is_init = done
            else:
                is_init = false
        stack = {k: torch.stack(v, 1) for k, v in root.items()}
        done_keys = {k: false.unsqueeze(1).expand(n, steps, 1).clone() for k in ("done", "terminated", "truncated")}
        next_td = {k: torch.stack(v, 1) for k, v in nxt.items()}
        next_td[self.init_key] = done_keys["done"].clone()
        out = TensorDict._new_unsafe({**stack, **done_keys}, batch_size=torch.Size([n, steps]), device=base.device)
        out.set("next", TensorDict._new_unsafe(next_td, batch_size=torch.Size([n, steps]), device=base.device))
        out.refine_names(..., "time")
        return out
