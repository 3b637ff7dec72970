"""The one PPO of every recipe: TorchRL's ``GAE`` and ``ClipPPOLoss`` with an Adam step.

Paper maze defaults (spec §0, §7.3): γ 0.995, λ 0.95, 5 epochs of one minibatch of whole
sequences, clip 0.2, value clipping 0.2, lr 1e-4, Adam ε 1e-5, grad-norm 0.5, value
coefficient 0.5, entropy 0, advantages normalised over the batch. Recurrent students run
in TorchRL's recurrent mode over ``[B, T]`` minibatches of whole rows, so GAE and the loss
see the same hidden states as the rollout.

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

__all__ = ["PPOConfig", "PPO"]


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

    def __post_init__(self) -> None:
        if not 0 < self.gamma <= 1 or not 0 <= self.lmbda <= 1:
            raise ValueError(f"need 0 < gamma <= 1 and 0 <= lmbda <= 1, got {self.gamma}, {self.lmbda}")
        if self.epochs < 1 or self.minibatches < 1:
            raise ValueError(f"epochs and minibatches must be >= 1, got {self.epochs}, {self.minibatches}")
        if self.lr <= 0 or self.clip_epsilon <= 0:
            raise ValueError(f"lr and clip_epsilon must be > 0, got {self.lr}, {self.clip_epsilon}")


class PPO:
    """PPO on ``[N, T]`` batches for an actor and critic (recurrent or not).

    Args:
        actor: a TorchRL ``ProbabilisticActor``; critic: a value operator (``state_value``).
        params: the parameters to optimise (default: actor's and critic's, deduplicated).
        cfg: :class:`PPOConfig`.
    """

    def __init__(self, actor, critic, cfg: PPOConfig | None = None, params=None):
        self.cfg = cfg = cfg or PPOConfig()
        self.actor, self.critic = actor, critic
        self.gae = GAE(gamma=cfg.gamma, lmbda=cfg.lmbda, value_network=critic, deactivate_vmap=True)
        self.loss = ClipPPOLoss(actor, critic, clip_epsilon=cfg.clip_epsilon, clip_value=cfg.clip_value,
                                entropy_bonus=cfg.entropy_coef > 0, entropy_coeff=cfg.entropy_coef,
                                critic_coeff=cfg.value_coef, normalize_advantage=cfg.normalize_advantage,
                                loss_critic_type="l2")
        if params is None:
            seen, params = set(), []
            for p in list(actor.parameters()) + list(critic.parameters()):
                if id(p) not in seen:
                    seen.add(id(p))
                    params.append(p)
        self.params = list(params)
        self.optimizer = torch.optim.Adam(self.params, lr=cfg.lr, eps=cfg.adam_eps)
        self.num_updates = 0

    @torch.no_grad()
    def advantages(self, batch: TensorDictBase) -> TensorDictBase:
        """GAE in place: ``advantage``, ``value_target``, ``state_value`` (recurrent mode)."""
        with set_recurrent_mode(True):
            self.gae(batch)
        return batch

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
                with set_recurrent_mode(True):
                    out = self.loss(batch[rows])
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
        return {k: v / count for k, v in sums.items()}

    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "num_updates": self.num_updates}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state["num_updates"])
