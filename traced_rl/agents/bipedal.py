"""The paper's BipedalWalker student as TorchRL modules (spec §7.2).

    observation float[24] ─┬─ actor:  [Linear 64, Tanh] x 2 ── Linear(64→4) = loc ─┐
                           │          state-independent log-std[4] (init 0) ─ exp ──┴─ diagonal Gaussian ── action[4]
                           └─ critic: [Linear 64, Tanh] x 2 ── Linear(64→1) ── state_value

Feed-forward, no shared trunk: the actor and the critic are separate MLPs (the official
code's ``MLPBase``). Initialisation as the official code: every hidden layer orthogonal with
gain √2 and zero bias; the policy mean orthogonal with gain 1 and zero bias (``DiagGaussian``);
the critic head orthogonal with gain √2 and zero bias (the official code initialises
``critic_linear`` with the same helper as the hidden layers; set ``critic_out_gain=1.0`` for the
more common choice). The log-std is a parameter of shape ``[4]``, the same for every state,
starting at 0 (std 1).

The action is the raw Gaussian sample, neither squashed nor clipped: the env clips it to
``[-1, 1]`` (spec §6.3) and the log-prob is that of the raw sample, as in the official code.
Under ``set_exploration_type(ExplorationType.RANDOM)`` the actor samples; otherwise
(``DETERMINISTIC``, the ``ProbabilisticActor`` default) it returns the mean.

:class:`BipedalActorStep` is the actor's sampling step on plain tensors (what
:class:`~traced_rl.envs.bipedal.rollout.BipedalRollout` calls once per env step): the same
``loc``, ``scale``, ``action`` and ``action_log_prob``, from the same draw of torch's global
generator, as the ``ProbabilisticActor`` under ``RANDOM``, at a fifth of its cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torch.nn import functional as F
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator

from traced_rl.agents.nets import tanh_mlp

__all__ = ["BipedalAgentConfig", "BipedalAgent", "BipedalActorStep", "make_bipedal_agent"]

_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))  # as torch.distributions.Normal.log_prob


@dataclass(frozen=True)
class BipedalAgentConfig:
    """Sizes and initialisation of the BipedalWalker actor-critic (spec §7.2 defaults)."""

    obs_dim: int = 24
    action_dim: int = 4
    hidden: tuple[int, ...] = (64, 64)
    #: initial value of the state-independent log-std (0: std 1, as the official code)
    log_std_init: float = 0.0
    #: orthogonal gain of the policy-mean layer (official ``DiagGaussian``: 1)
    policy_out_gain: float = 1.0
    #: orthogonal gain of the critic head (official ``MLPBase.critic_linear``: √2)
    critic_out_gain: float = math.sqrt(2)

    def __post_init__(self) -> None:
        for name in ("obs_dim", "action_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden must be a non-empty tuple of positive layer sizes, got {self.hidden}")
        for name in ("policy_out_gain", "critic_out_gain"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not math.isfinite(self.log_std_init):
            raise ValueError(f"log_std_init must be finite, got {self.log_std_init}")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))


@dataclass
class BipedalAgent:
    """The pieces of the BipedalWalker student.

    Attributes:
        actor: ``ProbabilisticActor`` reading ``observation [*B, 24]`` and writing ``loc``,
            ``scale`` (``[*B, 4]``), ``action [*B, 4]`` and ``action_log_prob [*B]`` (the
            log-density of the whole action vector).
        critic: ``ValueOperator`` reading ``observation`` and writing ``state_value [*B, 1]``.
        policy_net: ``observation -> (loc, scale)``, the actor's network (MLP + log-std).
        value_net: ``observation -> state_value``, the critic's MLP.
        module: both networks in one ``nn.ModuleDict`` (``actor``, ``critic``), for
            ``state_dict`` / ``load_state_dict`` / ``.to(device)`` and counting parameters.
    """

    actor: ProbabilisticActor
    critic: ValueOperator
    policy_net: nn.Sequential
    value_net: nn.Sequential
    module: nn.ModuleDict

    @property
    def log_std(self) -> nn.Parameter:
        """The state-independent log standard deviation, ``[action_dim]``."""
        return self.policy_net[-1].state_independent_scale

    @property
    def actor_step(self) -> BipedalActorStep:
        """The actor's sampling step on plain tensors (:class:`BipedalActorStep`)."""
        return BipedalActorStep(self.policy_net)


class BipedalActorStep:
    """``observation [N, obs_dim] -> (loc, scale, action, log_prob)``: the ``ProbabilisticActor``
    under ``ExplorationType.RANDOM`` without its TensorDict machinery.

    The same operations in the same order as the TorchRL path, so the same bits: the MLP
    (``F.linear`` / ``torch.tanh``, what ``nn.Linear`` / ``nn.Tanh`` call), the scale as
    ``AddStateIndependentNormalScale`` (``exp(log_std)`` expanded, ``clamp_min(scale_lb)``),
    the sample as ``Normal.rsample`` (``loc + eps * scale`` with ``eps`` from
    ``torch.empty(shape).normal_()`` on the global generator) and the log-density as
    ``Independent(Normal).log_prob`` (summed over the action). Call it under
    ``torch.no_grad()``; ``tests/test_bipedal_rollout.py`` checks it against the actor.

    Args:
        policy_net: :attr:`BipedalAgent.policy_net`, ``Sequential(tanh_mlp, AddStateIndependentNormalScale)``.

    Raises ``ValueError`` when ``policy_net`` is not of that form.
    """

    def __init__(self, policy_net: nn.Sequential):
        mlp, head = (policy_net[0], policy_net[1]) if len(policy_net) == 2 else (None, None)
        if not (isinstance(mlp, nn.Sequential) and isinstance(head, AddStateIndependentNormalScale)
                and all(isinstance(m, (nn.Linear, nn.Tanh)) for m in mlp) and head.scale_mapping == "exp"):
            raise ValueError("BipedalActorStep needs Sequential(Sequential(Linear, Tanh, ..., Linear), "
                             "AddStateIndependentNormalScale(scale_mapping='exp'))")
        # the modules, not their tensors: the weights are read at every call (``.to()``,
        # ``load_state_dict`` and optimiser steps all show)
        self.layers = [m if isinstance(m, nn.Linear) else None for m in mlp]
        self.head = head

    def __call__(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        x = observation
        for layer in self.layers:
            x = torch.tanh(x) if layer is None else F.linear(x, layer.weight, layer.bias)
        loc = x
        scale = torch.exp(self.head.state_independent_scale.expand_as(loc)).clamp_min(self.head.scale_lb)
        eps = torch.empty(loc.shape, dtype=loc.dtype, device=loc.device).normal_()
        action = loc + eps * scale
        log_prob = (-((action - loc) ** 2) / (2 * scale**2) - scale.log() - _LOG_SQRT_2PI).sum(-1)
        return loc, scale, action, log_prob


def make_bipedal_agent(cfg: BipedalAgentConfig | None = None, device: torch.device | str = "cpu") -> BipedalAgent:
    """Build the BipedalWalker actor-critic (no env transform needed: it is feed-forward)."""
    cfg = cfg or BipedalAgentConfig()
    policy_net = nn.Sequential(
        tanh_mlp(cfg.obs_dim, cfg.hidden, cfg.action_dim, cfg.policy_out_gain),
        # exp(log_std) with no practical floor (the official std is exp(log_std), unbounded)
        AddStateIndependentNormalScale(cfg.action_dim, scale_mapping="exp", scale_lb=1e-12,
                                       init_value=cfg.log_std_init),
    ).to(device)
    value_net = tanh_mlp(cfg.obs_dim, cfg.hidden, 1, cfg.critic_out_gain).to(device)
    actor = ProbabilisticActor(
        TensorDictModule(policy_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"], out_keys=["action"],
        # tanh_loc=False: the mean is the raw linear output (the official code does not squash it)
        distribution_class=IndependentNormal, distribution_kwargs={"tanh_loc": False},
        return_log_prob=True,
    )
    critic = ValueOperator(value_net, in_keys=["observation"])
    module = nn.ModuleDict({"actor": policy_net, "critic": value_net})
    return BipedalAgent(actor=actor, critic=critic, policy_net=policy_net, value_net=value_net, module=module)
