"""The paper's maze student as TorchRL modules (spec §7.1).

    image uint8[5, 5, 3] ── /10, channels first ── Conv(3→16, 3x3, valid) ── flatten ── ReLU ─┐
    direction int64 ── one-hot(4) ── Linear(4→5) ──────────────────────────────────────────────┤ concat 149
                                                                               LSTM(149→256) ◄─┘
                              actor: [Linear 32, Tanh] x len(heads) ── Linear(→7) ── Categorical
                              critic: [Linear 32, Tanh] x len(heads) ── Linear(→1)

The encoder and the LSTM are shared by actor and critic (an ``ActorValueOperator``). The
paper's table says heads of ``[32, 32]``; the official code has one hidden layer of 32
(``heads=(32,)``, the reference preset). Initialisation as the official code: orthogonal
hidden layers (gain √2), orthogonal actor output (gain 0.01) and critic output (gain 1),
zero biases, orthogonal LSTM weights with zero biases, Xavier-uniform conv, torch's default
for the direction embedding.

The LSTM is TorchRL's ``LSTMModule``: the env needs ``InitTracker()`` and the module's
``make_tensordict_primer()`` (see :func:`make_maze_agent`) so hidden states reset at episode
starts and travel in the batch; in ``set_recurrent_mode(True)`` the same modules process
whole ``[N, T]`` sequences for PPO and GAE.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    InteractionType,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
    interaction_type,
)
from torch import nn
from torchrl.modules import ActorValueOperator, LSTMModule, ProbabilisticActor, ValueOperator

from traced_rl.agents.lstm import ResetLSTMModule
from traced_rl.agents.nets import tanh_mlp

__all__ = ["MazeAgentConfig", "MazeEncoder", "MazeAgent", "MazeActorStep", "make_maze_agent"]


@dataclass(frozen=True)
class MazeAgentConfig:
    """Sizes of the maze actor-critic (paper / spec §7.1 defaults)."""

    view_size: int = 5
    num_actions: int = 7
    conv_channels: int = 16
    direction_embed: int = 5
    hidden_size: int = 256
    heads: tuple[int, ...] = (32, 32)

    def __post_init__(self) -> None:
        if self.view_size < 3:
            raise ValueError(f"view_size must be >= 3 for a 3x3 valid conv, got {self.view_size}")
        for name in ("num_actions", "conv_channels", "direction_embed", "hidden_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if any(h < 1 for h in self.heads):
            raise ValueError(f"heads must be positive layer sizes, got {self.heads}")
        object.__setattr__(self, "heads", tuple(int(h) for h in self.heads))

    @property
    def embed_size(self) -> int:
        return self.conv_channels * (self.view_size - 2) ** 2 + self.direction_embed


class MazeEncoder(nn.Module):
    """``image uint8[*B, V, V, 3]``, ``direction int64[*B]`` -> ``float[*B, embed_size]``."""

    def __init__(self, cfg: MazeAgentConfig):
        super().__init__()
        self.cfg = cfg
        self.conv = nn.Conv2d(3, cfg.conv_channels, 3)
        self.direction = nn.Linear(4, cfg.direction_embed)
        nn.init.xavier_uniform_(self.conv.weight)
        nn.init.zeros_(self.conv.bias)

    def forward(self, image: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
        lead = image.shape[:-3]
        x = image.reshape(-1, *image.shape[-3:]).movedim(-1, 1).float() / 10.0  # [M, 3, x, y]
        x = torch.relu(self.conv(x).flatten(1))
        d = self.direction(nn.functional.one_hot(direction.reshape(-1).long(), 4).float())
        return torch.cat([x, d], -1).reshape(*lead, -1)


class MazeActorStep(TensorDictModuleBase):
    """The actor fused into one module for rollouts: the same parameters, keys and numbers
    as ``MazeAgent.actor`` (and the same random draws), a third fewer TensorDict
    operations per step.

    Samples under ``set_exploration_type(RANDOM)`` and takes the most likely action
    otherwise, like the ``ProbabilisticActor`` it replaces (whose default is deterministic).
    In recurrent mode it defers to the full actor.
    """

    def __init__(self, actor: ProbabilisticActor, encoder: MazeEncoder, lstm: ResetLSTMModule, head: nn.Module):
        super().__init__()
        self.actor, self.encoder, self.lstm, self.head = actor, encoder, lstm, head
        self.in_keys = ["image", "direction", "is_init", *lstm.in_keys[1:3]]
        self.log_prob_key = "action_log_prob"
        self.out_keys = ["embed", "features", "logits", "action", self.log_prob_key, *lstm.out_keys[1:3]]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if self.lstm.recurrent_mode:
            return self.actor(td)
        embed = self.encoder(td.get("image"), td.get("direction"))
        lead = embed.shape[:-1]
        h_key, c_key = self.lstm.in_keys[1:3]
        h, c = self.lstm.step(embed.reshape(-1, embed.shape[-1]), td.get(h_key, None), td.get(c_key, None),
                              td.get("is_init", None))
        logits = self.head(h)
        log_probs = logits - logits.logsumexp(-1, keepdim=True)  # as torch's Categorical
        if interaction_type() is InteractionType.RANDOM:
            action = torch.multinomial(log_probs.exp(), 1, True).squeeze(-1)
        else:
            action = log_probs.argmax(-1)
        hidden = h.shape[-1]
        td.set("embed", embed)
        td.set("features", h.reshape(*lead, hidden))
        td.set("logits", logits.reshape(*lead, -1))
        td.set("action", action.reshape(lead))
        td.set(self.log_prob_key, log_probs.gather(-1, action.unsqueeze(-1)).reshape(lead))
        td.set(self.lstm.out_keys[1], h.reshape(*lead, 1, hidden))
        td.set(self.lstm.out_keys[2], c.reshape(*lead, 1, hidden))
        return td


@dataclass
class MazeAgent:
    """The pieces of the maze student.

    Attributes:
        actor: ``ProbabilisticActor`` writing ``logits``, ``action`` (and its log-prob).
        critic: value operator writing ``state_value``.
        lstm: the shared ``LSTMModule`` (for primers and recurrent mode).
        operator: the ``ActorValueOperator`` holding all parameters.
        actor_head, critic_head: the same heads without the trunk, reading ``features``
            (for a PPO that runs the trunk once per minibatch: ``PPO(..., trunk=agent.trunk)``).
        actor_step: :class:`MazeActorStep`, the actor fused for rollouts.
    """

    actor: ProbabilisticActor
    critic: TensorDictModule
    lstm: LSTMModule
    operator: ActorValueOperator
    actor_head: ProbabilisticActor
    critic_head: TensorDictModule
    actor_step: MazeActorStep

    @property
    def trunk(self) -> TensorDictModule:
        """Encoder + LSTM, shared by actor and critic (``embed``, ``features``)."""
        return self.operator.get_policy_operator().module[0]

    def primer(self):
        """The env transform that adds the LSTM's hidden states to resets."""
        return self.lstm.make_tensordict_primer()


def make_maze_agent(cfg: MazeAgentConfig | None = None, device: torch.device | str = "cpu") -> MazeAgent:
    """Build the maze actor-critic.

    Use it with ``TransformedEnv(env, Compose(InitTracker(), agent.primer()))``.
    """
    cfg = cfg or MazeAgentConfig()
    encoder = TensorDictModule(MazeEncoder(cfg), in_keys=["image", "direction"], out_keys=["embed"])
    lstm = ResetLSTMModule(input_size=cfg.embed_size, hidden_size=cfg.hidden_size, in_key="embed", out_key="features")
    for name, param in lstm.lstm.named_parameters():
        if "weight" in name:
            nn.init.orthogonal_(param)
        else:
            nn.init.zeros_(param)
    common = TensorDictSequential(encoder, lstm)
    policy = TensorDictModule(tanh_mlp(cfg.hidden_size, cfg.heads, cfg.num_actions, 0.01),
                              in_keys=["features"], out_keys=["logits"])
    value = ValueOperator(tanh_mlp(cfg.hidden_size, cfg.heads, 1, 1.0), in_keys=["features"])
    operator = ActorValueOperator(common, policy, value).to(device)
    def categorical(module):
        return ProbabilisticActor(module, in_keys=["logits"], out_keys=["action"],
                                  distribution_class=torch.distributions.Categorical, return_log_prob=True)

    actor = categorical(operator.get_policy_operator())
    return MazeAgent(actor=actor, critic=operator.get_value_operator(), lstm=lstm, operator=operator,
                     actor_head=categorical(operator.get_policy_head()), critic_head=operator.get_value_head(),
                     actor_step=MazeActorStep(actor, encoder.module, lstm, policy.module))

