"""The learned transition model of ATPL and its trainer: tensors in, scores out.

The models predict the next observation from ``(s_0..s_k, a_0..a_k)`` (an encoder, an LSTM,
a decoder; the official code's layer sizes and init, spec §2.1). :class:`Transitions` packs
a batch's chosen episodes for one model pass and :class:`TransitionTrainer` scores them and
trains the model on them (score first, then train). Nothing here knows about tensordicts
or workers: :class:`~traced_rl.scoring.atpl.TransitionPredictionLoss` prepares a
:class:`Job` from a batch and runs it inline, in a thread or in a child process.
"""

from __future__ import annotations

import contextlib
import copy
import math
from concurrent.futures import Future
from dataclasses import dataclass

import torch
from torch import nn

from traced_rl.scoring.episodes import Episodes
from traced_rl.shapes import bucket, pad_rows

__all__ = ["ImageTransitionModel", "VectorTransitionModel", "TransitionTrainer", "Transitions", "Job",
           "TRAIN_STEPS"]


def _init_weights(module: nn.Module) -> None:
    """The official code's init: kaiming-normal (fan_out, relu) convs, xavier linears, zero
    biases; the LSTM keeps torch's default."""
    if isinstance(module, nn.Conv2d | nn.ConvTranspose2d):
        nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        nn.init.zeros_(module.bias)


class _TransitionModel(nn.Module):
    """encode(obs) ++ action -> LSTM -> decode: predicts the next observation."""

    loss: str  # "l1" or "mse"

    def __init__(self, embed_dim: int, action_dim: int, hidden_size: int):
        super().__init__()
        self.action_dim = action_dim
        self.rnn = nn.LSTM(embed_dim + action_dim, hidden_size, batch_first=True)

    def prepare_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """Batch observations ``[..., *raw]`` -> model inputs/targets ``[..., *obs_shape]``."""
        raise NotImplementedError

    def prepare_action(self, action: torch.Tensor) -> torch.Tensor:
        """Batch actions ``[...]`` or ``[..., A]`` -> ``float[..., action_dim]``."""
        raise NotImplementedError

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """``[M, *obs_shape]`` -> ``[M, embed_dim]``."""
        raise NotImplementedError

    def decode(self, hidden: torch.Tensor) -> torch.Tensor:
        """``[M, hidden_size]`` -> ``[M, *obs_shape]``."""
        raise NotImplementedError

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Predictions for padded episodes: ``obs [E, L, *obs_shape]``, ``action [E, L, A]``
        (prepared) -> next-observation predictions ``[E, L, *obs_shape]`` (zero initial state)."""
        e, steps = obs.shape[:2]
        x = torch.cat([self.encode(obs.flatten(0, 1)).view(e, steps, -1), action], -1)
        out, _ = self.rnn(x)
        return self.decode(out.flatten(0, 1)).view(e, steps, *obs.shape[2:])


class ImageTransitionModel(_TransitionModel):
    """The maze model of the paper's appendix, with the official layer sizes (spec §2.1).

    Conv(3→32, 3x3, pad 1) + ReLU → Conv(32→64, 3x3, pad 1) + ReLU → Linear(64·V·V → 128);
    concat the action → LSTM(128) → Linear(128 → 64·V·V) → ConvT(64→32) + ReLU →
    ConvT(32→3) → Sigmoid. Observations are MiniGrid ``image`` tensors ``uint8[..., V, V, 3]``
    (``[x, y, c]``), fed as ``float[..., 3, V, V]`` divided by 10, as the reference does.

    Args:
        view_size: V (5 in the paper).
        num_actions: for ``action_encoding="one_hot"``.
        action_encoding: ``"scalar"`` (the raw action index as one float, as the official
            code) or ``"one_hot"``.
    """

    loss = "l1"

    def __init__(self, view_size: int = 5, num_actions: int = 7, hidden_size: int = 128,
                 embed_dim: int = 128, action_encoding: str = "scalar"):
        if action_encoding not in ("scalar", "one_hot"):
            raise ValueError(f"action_encoding must be 'scalar' or 'one_hot', got {action_encoding!r}")
        super().__init__(embed_dim, 1 if action_encoding == "scalar" else num_actions, hidden_size)
        self.view_size, self.num_actions, self.action_encoding = view_size, num_actions, action_encoding
        flat = 64 * view_size * view_size
        self.encoder = nn.Sequential(
            nn.Conv2d(3, 32, 3, padding=1), nn.ReLU(),
            nn.Conv2d(32, 64, 3, padding=1), nn.ReLU(),
            nn.Flatten(), nn.Linear(flat, embed_dim),
        )
        self.decoder = nn.Sequential(
            nn.Linear(hidden_size, flat), nn.Unflatten(1, (64, view_size, view_size)),
            nn.ConvTranspose2d(64, 32, 3, padding=1), nn.ReLU(),
            nn.ConvTranspose2d(32, 3, 3, padding=1), nn.Sigmoid(),
        )
        self.apply(_init_weights)

    def prepare_obs(self, obs: torch.Tensor) -> torch.Tensor:
        v = self.view_size
        if tuple(obs.shape[-3:]) != (v, v, 3):
            raise ValueError(f"image observations must be [..., {v}, {v}, 3], got {tuple(obs.shape)}")
        return obs.movedim(-1, -3).float() / 10.0

    def prepare_action(self, action: torch.Tensor) -> torch.Tensor:
        if action.is_floating_point():
            raise ValueError(f"discrete actions must be integers, got {action.dtype}")
        if self.action_encoding == "scalar":
            return action.float().unsqueeze(-1)
        return nn.functional.one_hot(action.long(), self.num_actions).float()

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        return self.encoder(obs)

    def decode(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.decoder(hidden)


class VectorTransitionModel(_TransitionModel):
    """The state-vector model (BipedalWalker, spec §2.1): concat(state, action) →
    LSTM(128) → Linear(128 → state). Raw (unnormalised) states and actions; MSE loss.

    Args:
        obs_dim: state size (24 for BipedalWalker); action_dim: action size (4).
    """

    loss = "mse"

    def __init__(self, obs_dim: int = 24, action_dim: int = 4, hidden_size: int = 128):
        super().__init__(obs_dim, action_dim, hidden_size)
        self.obs_dim = obs_dim
        self.head = nn.Linear(hidden_size, obs_dim)
        self.apply(_init_weights)

    def prepare_obs(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"state observations must be [..., {self.obs_dim}], got {tuple(obs.shape)}")
        return obs.float()

    def prepare_action(self, action: torch.Tensor) -> torch.Tensor:
        if action.shape[-1] != self.action_dim:
            raise ValueError(f"actions must be [..., {self.action_dim}], got {tuple(action.shape)}")
        return action.float()

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        return obs

    def decode(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.head(hidden)


class Transitions:
    """The transitions of a batch's chosen episodes, packed for one model pass.

    Episodes are packed in segment order (row-major: env row by env row, chronologically
    inside a row), and ``step`` is sorted, so each episode's transitions are one contiguous
    run of ``step``.

    Attributes:
        step: ``int64[M]`` flat batch index of each transition's input step (its target is
            ``step + 1``, in the same row and episode).
        episode: ``int64[M]`` packed-episode index ``e`` of each transition.
        position: ``int64[M]`` index of the transition inside its episode.
        lengths: ``int64[E]`` transitions per packed episode (``T_ep - 1 >= 1``).
        segment: ``int64[E]`` segment id (in :class:`Episodes`) of each packed episode.
    """

    def __init__(self, episodes: Episodes, use: torch.Tensor):
        seg = episodes.segment.reshape(-1)
        keep = use & (episodes.length >= 2)  # [S]
        self.segment = keep.nonzero().squeeze(-1)
        packed_id = torch.cumsum(keep.long(), 0) - 1
        is_input = keep[seg] & (episodes.position.reshape(-1) < episodes.length[seg] - 1)
        self.step = is_input.nonzero().squeeze(-1)
        self.episode = packed_id[seg[self.step]]
        self.position = episodes.position.reshape(-1)[self.step]
        self.lengths = episodes.length[self.segment] - 1

    @property
    def num_episodes(self) -> int:
        return self.segment.shape[0]


@dataclass
class _Inputs:
    """Prepared model inputs of a batch, flattened to ``N*T`` steps."""

    obs: torch.Tensor  # [N*T, *obs_shape]
    action: torch.Tensor  # [N*T, A]
    distinct: torch.Tensor | None  # [U, *obs_shape] distinct observations, or None
    inverse: torch.Tensor | None  # [N*T] index into ``distinct``


@dataclass
class Job:
    """One batch's work for a :class:`TransitionTrainer`: score the chosen episodes and,
    if ``train``, train on them. Built in the caller, run inline or in a worker."""

    inputs: _Inputs
    transitions: Transitions
    num_segments: int  # S, the length of the returned per-segment scores
    train: bool


class _EpisodeSlices:
    """Per-episode slices of a batch's transitions, gathered once so that each of the
    per-episode training steps only runs the model.

    Attributes:
        bounds: ``E + 1`` offsets of each episode's transitions in ``action`` / ``target``.
        action: ``float[M, A]``; target: ``float[M, *obs_shape]`` (the next observations).
        enc_in: encoder inputs ``[P, *obs_shape]``, episode by episode (``enc_bounds``).
        local: ``int64[M]`` index of each transition's input in its episode's slice of
            ``enc_in``, or ``None`` when ``enc_in`` holds one row per transition.
    """

    def __init__(self, inputs: _Inputs, tr: Transitions):
        self.bounds = [0, *torch.cumsum(tr.lengths, 0).tolist()]
        self.action = inputs.action[tr.step]
        self.target = inputs.obs[tr.step + 1]
        if inputs.distinct is None:
            self.enc_in, self.enc_bounds, self.local = inputs.obs[tr.step], self.bounds, None
            return
        # encode each distinct view once per episode: the sorted (episode, view) pairs
        # group every episode's views together, in episode order
        u = inputs.distinct.shape[0]
        pair, local = torch.unique(tr.episode * u + inputs.inverse[tr.step], return_inverse=True)
        count = torch.bincount(pair // u, minlength=tr.num_episodes)
        end = torch.cumsum(count, 0)
        self.enc_in = inputs.distinct[pair % u]
        self.local = local - (end - count)[tr.episode]
        self.enc_bounds = [0, *end.tolist()]


TRAIN_STEPS = ("batch", "episode")


class TransitionTrainer:
    """The transition model, its AdamW optimizer and the score-then-train rule.

    It knows nothing about tensordicts or workers: :class:`TransitionPredictionLoss`
    prepares a :class:`Job` and runs it with :meth:`run` inline, in its worker thread, or
    on a copy of this object in a child process (``worker.ProcessWorker``), so all three
    give the same numbers.

    Args:
        model: the transition model; loss: ``"l1"`` or ``"mse"``.
        train_steps: ``"batch"`` (``steps_per_batch`` steps on the whole batch, all episodes
            scored by the pre-batch model) or ``"episode"`` (the official code: one step per
            episode, each episode scored by the model trained on the episodes before it).
        Other arguments: as :class:`TransitionPredictionLoss`.
    """

    def __init__(self, model: _TransitionModel, *, loss: str, lr: float, weight_decay: float,
                 max_grad_norm: float | None, steps_per_batch: int, train_steps: str,
                 autocast_dtype: torch.dtype | None, fused_optimizer: bool = False):
        self.model = model
        # fused: one kernel for all 16 parameters instead of torch's per-parameter loop (13-20% of a
        # per-episode step on the CPU), other rounding (docs/benchmarks.md, issue 41)
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay,
                                           fused=True if fused_optimizer else None)
        self.loss, self.max_grad_norm, self.autocast_dtype = loss, max_grad_norm, autocast_dtype
        self.steps_per_batch, self.train_steps = steps_per_batch, train_steps
        self.last_train_loss: float | None = None

    def _autocast(self, device: torch.device) -> contextlib.AbstractContextManager:
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device.type, dtype=self.autocast_dtype)

    def _errors(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Per-transition loss, the mean over elements: ``[M, *obs_shape]`` x 2 -> ``float[M]``."""
        err = pred.float() - target
        err = err.abs() if self.loss == "l1" else err.square()
        return err.flatten(1).mean(-1)

    # ------------------------------------------------------------------ model passes
    def transition_losses(self, inputs: _Inputs, tr: Transitions) -> torch.Tensor:
        """Per-transition loss of all episodes in one pass, ``float[M]``, differentiable."""
        if tr.step.numel() == 0:
            return inputs.obs.new_zeros(0)
        m = tr.step.numel()
        with self._autocast(inputs.obs.device):
            # every model input is padded to a bucketed size, so that a run meets a bounded
            # set of shapes (traced_rl.shapes: oneDNN keeps a kernel per shape, issue 13)
            if inputs.distinct is None:
                emb = self.model.encode(pad_rows(inputs.obs[tr.step]))[:m]
            else:
                emb = self.model.encode(pad_rows(inputs.distinct))[inputs.inverse[tr.step]]
            feat = torch.cat([emb, inputs.action[tr.step]], -1)  # [M, D]
            # the LSTM's shape has two free dims (episodes, steps): powers of two keep the
            # pairs few (44 in 1168 jobs of the maze soak, 209 with 4 sizes per octave)
            padded = feat.new_zeros(bucket(tr.num_episodes, 1), bucket(int(tr.lengths.max()), 1), feat.shape[-1])
            padded[tr.episode, tr.position] = feat
            # padding sits after each episode's end (and in extra all-zero episodes) and the
            # LSTM is causal, so the padded run gives the packed result at every real step;
            # its backward is ~7x faster on CPU
            out, _ = self.model.rnn(padded)
            pred = self.model.decode(pad_rows(out[tr.episode, tr.position]))[:m]  # [M, *obs_shape]
            return self._errors(pred, inputs.obs[tr.step + 1])

    def _episode_loss(self, s: _EpisodeSlices, e: int) -> torch.Tensor:
        """Mean loss of packed episode ``e`` alone (a 0-dim tensor), differentiable."""
        a, b = s.bounds[e], s.bounds[e + 1]
        with self._autocast(s.target.device):
            enc_in = s.enc_in[s.enc_bounds[e]:s.enc_bounds[e + 1]]
            emb = self.model.encode(pad_rows(enc_in))[:enc_in.shape[0]]
            if s.local is not None:
                emb = emb[s.local[a:b]]
            feat = torch.cat([emb, s.action[a:b]], -1)  # [L, D]
            # one sequence, zero initial state; padded after its end (causal: the real steps
            # are unchanged) to a bucketed length, as in transition_losses
            out, _ = self.model.rnn(pad_rows(feat).unsqueeze(0))
            return self._errors(self.model.decode(out[0])[:b - a], s.target[a:b]).mean()

    # ------------------------------------------------------------------ jobs
    def run(self, job: Job, scores_ready: Future) -> None:
        """Score the job's episodes, publish ``float[S]`` per-segment scores on
        ``scores_ready`` (0 for segments not scored), and train if ``job.train``.

        Errors before the scores exist go to ``scores_ready``; errors of the batch mode's
        training step (after the scores are out) are raised.
        """
        tr = job.transitions
        if job.train and self.train_steps == "episode" and tr.num_episodes:
            self._run_per_episode(job, scores_ready)
            return
        try:
            with torch.set_grad_enabled(job.train):
                losses = self.transition_losses(job.inputs, tr)
            scores = self._segment_scores(job, torch.zeros(tr.num_episodes, device=losses.device).index_add_(
                0, tr.episode, losses.detach()) / tr.lengths.clamp_min(1).to(losses.device))
        except BaseException as err:  # surface in the caller, not the worker
            scores_ready.set_exception(err)
            return
        scores_ready.set_result(scores)
        if job.train and losses.numel():
            for k in range(self.steps_per_batch):
                if k:  # later steps need a fresh forward
                    losses = self.transition_losses(job.inputs, tr)
                self._step(losses.mean())
            self.last_train_loss = float(losses.detach().mean())

    def _run_per_episode(self, job: Job, scores_ready: Future) -> None:
        # inherently sequential: episode e is scored by the model after e optimizer steps
        try:
            slices = _EpisodeSlices(job.inputs, job.transitions)
            losses = []
            for e in range(job.transitions.num_episodes):
                loss = self._episode_loss(slices, e)
                losses.append(loss.detach())
                self._step(loss)
            per_episode = torch.stack(losses)
            scores = self._segment_scores(job, per_episode)
        except BaseException as err:
            scores_ready.set_exception(err)
            return
        self.last_train_loss = float(per_episode.mean())
        scores_ready.set_result(scores)

    @staticmethod
    def _segment_scores(job: Job, per_episode: torch.Tensor) -> torch.Tensor:
        """Packed-episode scores ``[E]`` -> per-segment scores ``[S]`` (0 elsewhere)."""
        scores = torch.zeros(job.num_segments, device=per_episode.device)
        scores[job.transitions.segment.to(per_episode.device)] = per_episode
        return scores

    def _step(self, loss: torch.Tensor) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.max_grad_norm is not None and math.isfinite(self.max_grad_norm):
            nn.utils.clip_grad_norm_(self.model.parameters(), self.max_grad_norm)
        self.optimizer.step()

    # ------------------------------------------------------------------ state
    def training_state(self) -> dict:
        """A copy of ``{"model": ..., "optimizer": ...}`` state dicts."""
        # a copy: state_dict()s reference the live tensors, which later steps change
        return copy.deepcopy({"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict()})

    def load_training_state(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        fused = self.optimizer.defaults.get("fused")
        self.optimizer.load_state_dict(state["optimizer"])
        for group in self.optimizer.param_groups:  # the saved groups carry the kernel they ran; keep this one's
            group["fused"] = fused
