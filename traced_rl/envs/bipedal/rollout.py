"""`BipedalRollout`: TorchRL's ``env.rollout`` for the BipedalWalker student, in plain tensor ops.

``BipedalRollout(env, agent)(T, td)`` returns what

    env.rollout(T, agent.actor, tensordict=td, break_when_any_done=False, auto_reset=False)

returns under ``set_exploration_type(ExplorationType.RANDOM)`` for the recipe's serial env,
``TransformedEnv(BipedalLevelEnv)`` with or without
:class:`~traced_rl.envs.transforms.ReturnScaling`: the same ``[N, T]`` TensorDict, key for
key and bit for bit, with the same random draws (the policy's samples from torch's global
generator, the level source's draws) in the same order, and the env and the return scaling
left in the same state (``tests/test_bipedal_rollout.py``). TorchRL's loop spends ~1 ms per
step of 4 envs on the ``ProbabilisticActor`` (TensorDict modules, distribution objects),
``step_mdp``, the transform and the auto-reset merge, more than half the cost of a step
with gymnasium's physics; here a step is the actor's :class:`~traced_rl.agents.bipedal.BipedalActorStep`,
the walkers (:meth:`BipedalLevelEnv._advance`) and the auto-reset of the ended slots
(:meth:`BipedalLevelEnv._restart`); the batch is stacked once at the end, and the return
scaling (which nothing in the loop reads) runs over it then, with the same operations in
the same order (:meth:`ReturnScaling.scale_rollout`).

Under any other exploration type (``DETERMINISTIC`` evaluation) it calls ``env.rollout``
with ``agent.actor`` itself. ``ParallelEnv`` (``env.workers > 0``) and non-CPU envs are not
supported (``ValueError``): the recipe keeps TorchRL's path for them.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import InteractionType, interaction_type
from torchrl.envs import Compose, TransformedEnv

from traced_rl.agents.bipedal import BipedalActorStep
from traced_rl.envs.bipedal.env import BipedalLevelEnv
from traced_rl.envs.transforms import ReturnScaling

__all__ = ["BipedalRollout"]


class BipedalRollout:
    """A drop-in for ``env.rollout(steps, agent.actor, tensordict=td, break_when_any_done=False,
    auto_reset=False)`` (see the module docstring).

    Args:
        env: ``TransformedEnv(BipedalLevelEnv)`` on the CPU, with no transform or one
            :class:`ReturnScaling` (default keys ``reward`` / ``reward_raw`` / ``done``).
        agent: the :class:`~traced_rl.agents.bipedal.BipedalAgent` (its ``actor`` for the
            TorchRL fallback, its ``policy_net`` for the fused steps).

    Raises ``ValueError`` naming what differs when ``env`` or ``agent`` is not of that form.
    """

    def __init__(self, env: TransformedEnv, agent):
        if not isinstance(env, TransformedEnv) or not isinstance(env.base_env, BipedalLevelEnv):
            raise ValueError(f"BipedalRollout needs a TransformedEnv around a BipedalLevelEnv, got "
                             f"{type(env).__name__}" + (f"({type(env.base_env).__name__})"
                                                         if isinstance(env, TransformedEnv) else ""))
        if env.base_env.device.type != "cpu":
            raise ValueError(f"BipedalRollout needs an env on the CPU, got device {env.base_env.device}")
        transforms = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
        kinds = [type(t) for t in transforms]
        if kinds not in ([], [ReturnScaling]):
            raise ValueError("BipedalRollout needs no transform or one ReturnScaling; got "
                             f"{', '.join(k.__name__ for k in kinds)}")
        self.scaling: ReturnScaling | None = transforms[0] if kinds else None
        if self.scaling is not None and (self.scaling.in_key, self.scaling.raw_key, self.scaling.done_key) \
                != ("reward", "reward_raw", "done"):
            s = self.scaling
            raise ValueError(f"BipedalRollout needs ReturnScaling's default keys, got in_key={s.in_key!r}, "
                             f"raw_key={s.raw_key!r}, done_key={s.done_key!r}")
        self.step = BipedalActorStep(agent.policy_net)  # raises for another network
        self.env, self.base, self.actor = env, env.base_env, agent.actor
        self.log_prob_key = getattr(agent.actor, "log_prob_key", "action_log_prob")
        if list(agent.actor.out_keys) != ["loc", "scale", "action", self.log_prob_key]:
            raise ValueError(f"BipedalRollout needs an actor writing loc, scale, action, {self.log_prob_key}; "
                             f"got {list(agent.actor.out_keys)}")

    def __call__(self, steps: int, tensordict: TensorDictBase) -> TensorDictBase:
        """``tensordict``: the env's reset output ``[N]``; returns the ``[N, steps]`` batch."""
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        if interaction_type() is not InteractionType.RANDOM:
            return self.env.rollout(steps, self.actor, tensordict=tensordict, break_when_any_done=False,
                                    auto_reset=False)
        base, n, scaling = self.base, self.base.num_envs, self.scaling
        done0 = tensordict.get("done")
        if bool(done0.any()):
            raise ValueError("BipedalRollout starts from a reset tensordict (no slot done); got done slots "
                             f"{done0.reshape(n).nonzero().squeeze(-1).tolist()}")
        st, act = base._s, self.step
        obs, level_id = tensordict.get("observation"), tensordict.get("level_id")
        raw = tensordict.get("reward_raw") if scaling is not None else None
        root_keys = ["observation", "level_id", "loc", "scale", "action", self.log_prob_key]
        next_keys = ["observation", "level_id", "reward", "done", "terminated", "truncated"]
        if scaling is not None:
            root_keys.append("reward_raw")
            next_keys.append("reward_raw")
        root = {k: [] for k in root_keys}
        nxt = {k: [] for k in next_keys}
        r_obs, r_level, r_loc, r_scale, r_action, r_lp = (root[k] for k in root_keys[:6])
        n_obs, n_level, n_reward, n_done, n_term, n_trunc = (nxt[k] for k in next_keys[:6])
        r_raw, n_raw = (root["reward_raw"], nxt["reward_raw"]) if scaling is not None else (None, None)
        for _ in range(steps):
            loc, scale, action, log_prob = act(obs)
            r_obs.append(obs), r_level.append(level_id), r_loc.append(loc), r_scale.append(scale)
            r_action.append(action), r_lp.append(log_prob)
            truncated = torch.from_numpy(base._advance(action.tolist()))
            terminated = torch.from_numpy(st.terminated.copy())
            done = terminated | truncated
            reward = torch.from_numpy(st.reward.copy())
            obs, level_id = torch.from_numpy(st.obs.copy()), st.level_ids.clone()
            n_obs.append(obs), n_level.append(level_id), n_done.append(done), n_term.append(terminated)
            n_trunc.append(truncated)
            if scaling is not None:  # the scaled rewards come after the loop
                r_raw.append(raw)
                n_raw.append(reward)
                raw = reward
            else:
                n_reward.append(reward)
            reset = done.view(n)
            if bool(reset.any()):
                # TorchRL's maybe_reset: the ended slots restart (or draw a level), and their
                # root entries are the reset's (ReturnScaling: return and raw reward 0)
                base._restart(reset.nonzero().squeeze(-1))
                obs, level_id = torch.from_numpy(st.obs.copy()), st.level_ids.clone()
                if scaling is not None:  # (the slots' running returns restart in scale_rollout)
                    raw = torch.where(done, 0.0, raw)
        size = torch.Size([n, steps])
        false = torch.zeros(n, steps, 1, dtype=torch.bool)
        source = {k: torch.stack(v, 1) for k, v in root.items()}
        next_td = {k: torch.stack(v, 1) for k, v in nxt.items() if k != "reward" or scaling is None}
        if scaling is not None:
            next_td["reward"] = scaling.scale_rollout(next_td["reward_raw"], next_td["done"])
        source.update(done=false, terminated=false.clone(), truncated=false.clone())
        out = TensorDict._new_unsafe(source, batch_size=size)
        out.set("next", TensorDict._new_unsafe(next_td, batch_size=size))
        out.refine_names(..., "time")
        return out
