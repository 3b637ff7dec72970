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
    """``image uint8[*B, V, V, 3]``, ``direction int64[*B]`` -> ``float[*B, embed_size]``.

    The 3x3 convolution over the ``V x V`` view is run as one matmul with a dense
    ``[V·V·3, C·(V-2)²]`` matrix built from ``conv.weight`` (the same function, the
    parameters and their gradients stay the conv's): on CPU, ``conv2d``'s set-up dominates
    for such tiny images (~110 µs for 16 views, 25 µs as a matmul; 4.3 vs 1.2 ms for 4096,
    docs/benchmarks.md). The direction's one-hot ``Linear`` is a column lookup (the same
    numbers).
    """

    def __init__(self, cfg: MazeAgentConfig):
        super().__init__()
        self.cfg = cfg
        self.conv = nn.Conv2d(3, cfg.conv_channels, 3)
        self.direction = nn.Linear(4, cfg.direction_embed)
        nn.init.xavier_uniform_(self.conv.weight)
        nn.init.zeros_(self.conv.bias)
        v, o, ch = cfg.view_size, cfg.view_size - 2, cfg.conv_channels
        # entry (row, col) of the dense matrix takes conv.weight.flatten()[src]: row = input
        # cell (x, y, channel) of the image's own layout, col = output (out channel, x', y')
        c, i, kx, ky, x, y = torch.meshgrid(*(torch.arange(k) for k in (ch, 3, 3, 3, o, o)), indexing="ij")
        self.register_buffer("_rows", (((x + kx) * v + (y + ky)) * 3 + i).flatten(), persistent=False)
        self.register_buffer("_cols", ((c * o + x) * o + y).flatten(), persistent=False)
        self.register_buffer("_src", (((c * 3 + i) * 3 + kx) * 3 + ky).flatten(), persistent=False)

    def dense_conv(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The conv as ``(weight [V·V·3, C·(V-2)²], bias [C·(V-2)²])`` for flattened views."""
        v, o = self.cfg.view_size, self.cfg.view_size - 2
        w = self.conv.weight
        dense = w.new_zeros(v * v * 3, self.cfg.conv_channels * o * o).index_put(
            (self._rows, self._cols), w.flatten()[self._src])
        return dense, self.conv.bias.repeat_interleave(o * o)

    def forward(self, image: torch.Tensor, direction: torch.Tensor,
                conv: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """``conv``: :meth:`dense_conv`'s result to reuse (a rollout builds it once, not every step)."""
        lead = image.shape[:-3]
        v = self.cfg.view_size
        weight, bias = self.dense_conv() if conv is None else conv
        x = image.reshape(-1, v * v * 3).float() / 10.0  # [M, V·V·3]
        x = torch.relu(torch.addmm(bias, x, weight))
        d = self.direction.weight.t().index_select(0, direction.reshape(-1).long()) + self.direction.bias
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
        h_key, c_key = self.lstm.in_keys[1:3]
        image = td.get("image")
        lead = image.shape[:-3]
        embed, h, c, logits, action, log_prob = self.act(image, td.get("direction"), td.get("is_init", None),
                                                         td.get(h_key, None), td.get(c_key, None))
        hidden = h.shape[-1]
        td.set("embed", embed.reshape(*lead, -1))
        td.set("features", h.reshape(*lead, hidden))
        td.set("logits", logits.reshape(*lead, -1))
        td.set("action", action.reshape(lead))
        td.set(self.log_prob_key, log_prob.reshape(lead))
        td.set(self.lstm.out_keys[1], h.reshape(*lead, 1, hidden))
        td.set(self.lstm.out_keys[2], c.reshape(*lead, 1, hidden))
        return td

    def act(self, image: torch.Tensor, direction: torch.Tensor, is_init: torch.Tensor | None,
            h: torch.Tensor | None, c: torch.Tensor | None,
            conv: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, ...]:
        """One step on plain tensors (what :meth:`forward` and
        :class:`~traced_rl.envs.maze.rollout.MazeRollout` run).

        ``image uint8[*B, V, V, 3]``, ``direction int64[*B]``, ``is_init bool[*B, 1]`` (or
        ``None``), stored states ``h, c float[*B, 1, H]`` (or ``None``: zeros) ->
        ``embed [M, E]``, ``h, c [M, H]`` (the new states), ``logits [M, A]``,
        ``action int64[M]``, ``log_prob [M]`` with ``M = prod(B)``. ``conv``: the encoder's
        :meth:`MazeEncoder.dense_conv`, when the caller keeps it across steps.
        """
        embed = self.encoder(image, direction, conv)
        embed = embed.reshape(-1, embed.shape[-1])
        h, c = self.lstm.step(embed, h, c, is_init)
        logits = self.head(h)
        log_probs = logits - logits.logsumexp(-1, keepdim=True)  # as torch's Categorical
        if interaction_type() is InteractionType.RANDOM:
            action = torch.multinomial(log_probs.exp(), 1, True).squeeze(-1)
        else:
            action = log_probs.argmax(-1)
        return embed, h, c, logits, action, log_probs.gather(-1, action.unsqueeze(-1)).squeeze(-1)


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

