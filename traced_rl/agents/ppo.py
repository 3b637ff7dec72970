"""The one PPO of every recipe: TorchRL's ``GAE`` and ``ClipPPOLoss`` with an Adam step.

Paper maze defaults (spec §0, §7.3): γ 0.995, λ 0.95, 5 epochs of one minibatch of whole
sequences, clip 0.2, value clipping 0.2, lr 1e-4, Adam ε 1e-5, grad-norm 0.5, value
coefficient 0.5, entropy 0, advantages normalised over the batch. Recurrent students run
in TorchRL's recurrent mode over ``[B, T]`` minibatches of whole rows for the loss (the
hidden states are recomputed with the current parameters, as the official code does);
GAE uses the hidden states stored by the rollout (see :meth:`PPO.advantages`).

``update(batch, step=False)`` computes everything but skips ``optimizer.step()`` (PLR⊥'s
"no exploratory gradient updates"); :attr:`PPO.num_updates` counts the steps really taken.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

__all__ = ["PPOConfig", "PPO", "explained_variance"]


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (paper maze defaults)."""

    gamma: float = 0.995
    lmbda: float = 0.95
    epochs: int = 5
    minibatches: int = 1
    clip_epsilon: float = 0.2
    clip_value: float | None = 0.2
    lr: float = 1e-4
    adam_eps: float = 1e-5
    max_grad_norm: float = 0.5
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    normalize_advantage: bool = True
    #: False: time-limit ends and rollout ends are terminal (no bootstrap), as the official
    #: code does (spec §7.3); True: both bootstrap from V(next), the correct treatment
    bootstrap: bool = True

    def __post_init__(self) -> None:
        if not 0 < self.gamma <= 1 or not 0 <= self.lmbda <= 1:
            raise ValueError(f"need 0 < gamma <= 1 and 0 <= lmbda <= 1, got {self.gamma}, {self.lmbda}")
        if self.epochs < 1 or self.minibatches < 1:
            raise ValueError(f"epochs and minibatches must be >= 1, got {self.epochs}, {self.minibatches}")
        if self.lr <= 0 or self.clip_epsilon <= 0:
            raise ValueError(f"lr and clip_epsilon must be > 0, got {self.lr}, {self.clip_epsilon}")


def explained_variance(value: torch.Tensor, target: torch.Tensor) -> float:
    """``1 − Var(target − value) / Var(target)``: 1 is a perfect critic, 0 a constant one
    (NaN when the targets do not vary)."""
    var = target.var()
    return float(1 - (target - value).var() / var) if var > 0 else float("nan")


class PPO:
    """PPO on ``[N, T]`` batches for an actor and critic (recurrent or not).

    Args:
        actor: a TorchRL ``ProbabilisticActor``; critic: a value operator (``state_value``).
        cfg: :class:`PPOConfig`.
        params: the parameters to optimise (default: actor's, critic's and the trunk's,
            deduplicated).
        trunk, heads: for an actor and critic that share a trunk (an encoder + LSTM): the
            trunk module and ``(actor_head, critic_head)`` reading its output. The loss then
            runs the trunk once per minibatch instead of once for the actor and once for the
            critic (the gradients are the same). GAE still uses ``critic``.
    """

    _CUT_TERMINATED, _CUT_DONE = "terminated_or_cut", "done_or_cut"  # GAE's keys when not bootstrapping

    def __init__(self, actor, critic, cfg: PPOConfig | None = None, params=None, *, trunk=None, heads=None):
        self.cfg = cfg = cfg or PPOConfig()
        if (trunk is None) != (heads is None):
            raise ValueError("pass both trunk and heads=(actor_head, critic_head), or neither")
        self.actor, self.critic, self.trunk = actor, critic, trunk
        self.gae = GAE(gamma=cfg.gamma, lmbda=cfg.lmbda, value_network=critic, deactivate_vmap=True)
        self._gae_on_values = GAE(gamma=cfg.gamma, lmbda=cfg.lmbda, value_network=None)
        if not cfg.bootstrap:
            for gae in (self.gae, self._gae_on_values):
                gae.set_keys(terminated=self._CUT_TERMINATED, done=self._CUT_DONE)
        loss_actor, loss_critic = heads if heads is not None else (actor, critic)
        self.critic_head = loss_critic
        self.loss = ClipPPOLoss(loss_actor, loss_critic, clip_epsilon=cfg.clip_epsilon, clip_value=cfg.clip_value,
                                entropy_bonus=cfg.entropy_coef > 0, entropy_coeff=cfg.entropy_coef,
                                critic_coeff=cfg.value_coef, normalize_advantage=cfg.normalize_advantage,
                                loss_critic_type="l2")
        if params is None:
            seen, params = set(), []
            modules = [actor, critic] + ([trunk] if trunk is not None else [])
            for p in (p for m in modules for p in m.parameters()):
                if id(p) not in seen:
                    seen.add(id(p))
                    params.append(p)
        self.params = list(params)
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.lr, eps=cfg.adam_eps)
        self.num_updates = 0

    @torch.no_grad()
    def advantages(self, batch: TensorDictBase) -> TensorDictBase:
        """GAE in place: ``advantage``, ``value_target``, ``state_value``.

        Without a shared trunk: TorchRL's GAE with the critic in recurrent mode (it marks
        ``next`` as restarting wherever the root does, so the bootstrap values after an
        episode start use the stored states; in single-step mode that same marking would
        zero them, which is why recurrent mode is required here).

        With a shared trunk the values come from the trunk output the rollout stored (same
        parameters, so the same numbers, tested): the critic head reads it, step t+1's
        value is reused as step t's bootstrap inside an episode, and the full critic runs
        one step only on the ``next`` observations at episode ends and at the rollout end.
        That is 2 x N x T fewer LSTM and conv evaluations.
        """
        if not self.cfg.bootstrap:
            self._terminal_at_cuts(batch)
        keys = self.critic_head.in_keys
        if self.trunk is None or not all(k in batch.keys(include_nested=True) for k in keys):
            with set_recurrent_mode(True):
                self.gae(batch)
            return batch
        value_key = self.critic_head.out_keys[0]
        value = self.critic_head(batch.select(*keys))[value_key]  # [N, T, 1]
        next_value = torch.empty_like(value)
        next_value[:, :-1] = value[:, 1:]
        ends = batch.get(("next", "done")).squeeze(-1).clone()  # [N, T]
        ends[:, -1] = True
        if ends.any():
            next_value[ends] = self.critic(batch.get("next")[ends].clone())[value_key]
        batch.set(value_key, value)
        batch.set(("next", value_key), next_value)
        self._gae_on_values(batch)
        return batch

    def _terminal_at_cuts(self, batch: TensorDictBase) -> None:
        """GAE reads ``("next", "terminated_or_cut")``: terminated, truncated or the rollout's
        last step. The env's own keys stay as they are (the scores need the real ends)."""
        nxt = batch.get("next")
        cut = nxt.get("terminated") | nxt.get("truncated")
        cut[:, -1] = True
        nxt.set(self._CUT_TERMINATED, cut)
        nxt.set(self._CUT_DONE, cut | nxt.get("done"))

    def update(self, batch: TensorDictBase, step: bool = True) -> dict[str, float]:
        """``epochs`` passes over ``minibatches`` groups of whole rows; returns mean losses.

        Call :meth:`advantages` first. With ``step=False`` gradients are computed and
        discarded (the official code's ``discard_grad``).
        """
        cfg = self.cfg
        n = batch.shape[0]
        if n % cfg.minibatches:
            raise ValueError(f"{n} rows cannot be split into {cfg.minibatches} minibatches")
        sums: dict[str, float] = {}
        count = 0
        for _ in range(cfg.epochs):
            for rows in torch.randperm(n).chunk(cfg.minibatches):
                minibatch = batch[rows]
                with set_recurrent_mode(True):
                    if self.trunk is not None:
                        minibatch = self.trunk(minibatch)
                    out = self.loss(minibatch)
                total = out["loss_objective"] + out["loss_critic"]
                if "loss_entropy" in out.keys():
                    total = total + out["loss_entropy"]
                self.optimizer.zero_grad(set_to_none=True)
                total.backward()
                grad_norm = nn.utils.clip_grad_norm_(self.params, cfg.max_grad_norm)
                if step:
                    self.optimizer.step()
                for key in ("loss_objective", "loss_critic", "entropy", "kl_approx", "clip_fraction"):
                    if key in out.keys():
                        sums[key] = sums.get(key, 0.0) + float(out[key].detach())
                sums["grad_norm"] = sums.get("grad_norm", 0.0) + float(grad_norm)
                count += 1
        if step:
            self.num_updates += 1
        out = {k: v / count for k, v in sums.items()}
        out["explained_variance"] = explained_variance(batch["state_value"], batch["value_target"])
        return out

    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "num_updates": self.num_updates}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state["num_updates"])
