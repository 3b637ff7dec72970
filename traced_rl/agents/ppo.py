"""The one PPO of every recipe: TorchRL's ``GAE`` and ``ClipPPOLoss`` with an Adam step.

Paper maze defaults (spec §0, §7.3): γ 0.995, λ 0.95, 5 epochs of one minibatch of whole
sequences, clip 0.2, value clipping 0.2, lr 1e-4, Adam ε 1e-5, grad-norm 0.5, value
coefficient 0.5, entropy 0, advantages normalised over the batch. Recurrent students run
in TorchRL's recurrent mode over ``[B, T]`` minibatches of whole rows for the loss (the
hidden states are recomputed with the current parameters, as the official code does);
GAE uses the hidden states stored by the rollout (see :meth:`PPO.advantages`).

BipedalWalker (spec §0 bipedal column) is :data:`BIPEDAL_PPO`: γ 0.99, λ 0.9, lr 3e-4,
5 epochs of 32 minibatches of single steps (``minibatch_over="steps"``: the ``[N, T]``
batch flattened to ``[N·T]`` after GAE), no value clipping with a Huber value loss
(``value_loss="smooth_l1"``), entropy 1e-3, advantages normalised once over the whole batch
(``normalize_advantage_over="batch"``, as the official code).

``update(batch, step=False)`` computes everything but skips ``optimizer.step()`` (PLR⊥'s
"no exploratory gradient updates"); :attr:`PPO.num_updates` counts the steps really taken.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import GRUModule, LSTMModule, set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from traced_rl.shapes import padded_index

__all__ = ["PPOConfig", "PPO", "BIPEDAL_PPO", "action_information", "explained_variance"]

_VALUE_LOSSES = ("l2", "smooth_l1")
_MINIBATCH_OVER = ("rows", "steps")
_ADVANTAGE_NORM_OVER = ("minibatch", "batch")
_RECURRENT = (LSTMModule, GRUModule, nn.RNNBase)


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (paper maze defaults; :data:`BIPEDAL_PPO` for BipedalWalker)."""

    gamma: float = 0.995
    lmbda: float = 0.95
    epochs: int = 5
    minibatches: int = 1
    #: "rows": minibatches of whole ``[T]`` sequences (recurrent students); "steps": the
    #: ``[N, T]`` batch flattened to ``[N·T]`` and split into random groups of steps
    #: (feed-forward students only)
    minibatch_over: str = "rows"
    clip_epsilon: float = 0.2
    #: value clipping threshold; None: no value clipping
    clip_value: float | None = 0.2
    #: "l2": ½ (V − R)², clipped like the official code when ``clip_value`` is set; or
    #: "smooth_l1" (torch's Huber loss, β = 1; the official code's value loss when value
    #: clipping is off). Either is then weighted by ``value_coef``.
    value_loss: str = "l2"
    lr: float = 1e-4
    adam_eps: float = 1e-5
    max_grad_norm: float = 0.5
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    normalize_advantage: bool = True
    #: "minibatch": TorchRL's normalisation of each minibatch inside the loss; "batch": once
    #: over the whole batch before the epochs, ``(A − mean) / (std + 1e-5)`` (the official
    #: code). The same thing with one minibatch, up to the ε.
    normalize_advantage_over: str = "minibatch"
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
        if self.clip_value is not None and not self.clip_value > 0:
            raise ValueError(f"clip_value must be None (no value clipping) or > 0, got {self.clip_value}")
        if self.value_loss not in _VALUE_LOSSES:
            raise ValueError(f"value_loss must be one of {_VALUE_LOSSES}, got {self.value_loss!r}")
        if self.minibatch_over not in _MINIBATCH_OVER:
            raise ValueError(f"minibatch_over must be one of {_MINIBATCH_OVER}, got {self.minibatch_over!r}")
        if self.normalize_advantage_over not in _ADVANTAGE_NORM_OVER:
            raise ValueError(f"normalize_advantage_over must be one of {_ADVANTAGE_NORM_OVER}, "
                             f"got {self.normalize_advantage_over!r}")
        if self.entropy_coef < 0 or self.value_coef < 0:
            raise ValueError(f"entropy_coef and value_coef must be >= 0, got {self.entropy_coef}, {self.value_coef}")


#: BipedalWalker PPO (spec §0 bipedal column, §7.3)
BIPEDAL_PPO = PPOConfig(gamma=0.99, lmbda=0.9, epochs=5, minibatches=32, minibatch_over="steps", clip_epsilon=0.2,
                        clip_value=None, value_loss="smooth_l1", lr=3e-4, adam_eps=1e-5, max_grad_norm=0.5,
                        value_coef=0.5, entropy_coef=1e-3, normalize_advantage_over="batch")


def explained_variance(value: torch.Tensor, target: torch.Tensor) -> float:
    """``1 − Var(target − value) / Var(target)``: 1 is a perfect critic, 0 a constant one
    (NaN when the targets do not vary)."""
    var = target.var()
    return float(1 - (target - value).var() / var) if var > 0 else float("nan")


def action_information(probs: torch.Tensor) -> tuple[float, float]:
    """``probs``: ``float[..., A]``, one action distribution per state (each sums to 1).

    Returns ``(mean_s H(pi_s), I(S; A))`` in nats, where ``I(S; A) = H(mean_s pi_s) -
    mean_s H(pi_s)`` (clipped at 0 against rounding): how much the action depends on the
    state. 0 exactly when every state gets the same distribution (a blind policy), at most
    ``log A``."""
    probs = probs.detach().reshape(-1, probs.shape[-1]).double()
    plogp = lambda p: torch.where(p > 0, p * p.clamp_min(1e-300).log(), 0.0)  # noqa: E731 (0 log 0 = 0)
    entropy = float(-plogp(probs).sum(-1).mean())
    return entropy, max(float(-plogp(probs.mean(0)).sum()) - entropy, 0.0)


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
        if cfg.minibatch_over == "steps":
            students = [m for m in (actor, critic, trunk) if m is not None]
            recurrent = [type(sub).__name__ for m in students for sub in m.modules() if isinstance(sub, _RECURRENT)]
            if recurrent:
                raise ValueError(f"minibatch_over='steps' needs a feed-forward student; found {recurrent[0]} "
                                 "(use minibatch_over='rows')")
        # with "batch" the advantages come normalised from update(), the loss leaves them as they are
        normalize_in_loss = cfg.normalize_advantage and cfg.normalize_advantage_over == "minibatch"
        self.loss = ClipPPOLoss(loss_actor, loss_critic, clip_epsilon=cfg.clip_epsilon, clip_value=cfg.clip_value,
                                entropy_bonus=cfg.entropy_coef > 0, entropy_coeff=cfg.entropy_coef,
                                # the official l2 loss is ½·max((V−R)², (V_clip−R)²), times value_coef
                                # (0.25 overall, spec §7.3); TorchRL's "l2" has no ½
                                critic_coeff=cfg.value_coef * (0.5 if cfg.value_loss == "l2" else 1.0),
                                normalize_advantage=normalize_in_loss,
                                loss_critic_type=cfg.value_loss)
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
            rows = batch.get("next")[ends]
            # the number of ends changes from batch to batch: padded to a bucketed count, so the
            # critic's conv / LSTM kernels are built for a bounded set of shapes (traced_rl.shapes:
            # unpadded, the main process grew ~0.3 MB per 100 cycles, issue 13)
            k = rows.shape[0]
            next_value[ends] = self.critic(rows[padded_index(k, device=rows.device)])[value_key][:k]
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
        """``epochs`` passes over ``minibatches`` random groups; returns mean losses.

        ``batch`` is ``[N, T]`` with :meth:`advantages` already run on it. The groups are of
        whole rows (``minibatch_over="rows"``: ``[N / minibatches, T]``, the loss in
        recurrent mode) or of single steps (``"steps"``: ``[N·T / minibatches]``, drawn
        afresh every epoch). With ``step=False`` gradients are computed and discarded (the
        official code's ``discard_grad``). ``batch`` itself is not modified.
        """
        cfg = self.cfg
        data = batch
        if cfg.normalize_advantage and cfg.normalize_advantage_over == "batch":
            adv = batch.get(self.loss.tensor_keys.advantage)
            data = batch.clone(False)  # shallow: the caller's advantages stay raw (the scores may read them)
            data.set(self.loss.tensor_keys.advantage, (adv - adv.mean()) / (adv.std() + 1e-5))
        if self.loss.tensor_keys.advantage in data.keys():
            # with the advantages there the loss reads no ("next", ...) key: not copying them
            # into every minibatch saves half of its gather (~15 ms of each maze epoch)
            data = data.exclude("next")
        if cfg.minibatch_over == "steps":
            data = data.reshape(-1)  # [N*T]: GAE has already run on the [N, T] layout
        n = data.shape[0]
        if n % cfg.minibatches:
            unit = "rows" if cfg.minibatch_over == "rows" else "steps"
            raise ValueError(f"{n} {unit} cannot be split into {cfg.minibatches} minibatches")
        sums: dict[str, float] = {}
        count = 0
        for _ in range(cfg.epochs):
            for rows in torch.randperm(n).chunk(cfg.minibatches):
                minibatch = data[rows]
                # recurrent mode only for whole rows; a flat batch of steps has no time axis
                with set_recurrent_mode(cfg.minibatch_over == "rows"):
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
        if "logits" in batch.keys():  # a discrete student: how random, and how state-dependent, it acted
            out["action_entropy"], out["action_information"] = action_information(batch["logits"].softmax(-1))
        return out

    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "num_updates": self.num_updates}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state["num_updates"])
