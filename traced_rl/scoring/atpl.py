"""ATPL: the Average Transition-Prediction Loss of a learned recurrent dynamics model.

TRACED (paper §3.1, eq. 2) adds to PVL how badly a learned model predicts the next
observation: per episode, ``ATPL = (1/(T_ep - 1)) Σ_k ℓ(ŝ_{k+1}, s_{k+1})`` with ``ŝ`` the
prediction from ``(s_0..s_k, a_0..a_k)``, ``ℓ`` the per-element mean L1 error (maze
images) or squared error (state vectors). As in the official code (spec §2.1):

* inputs ``(s_k, a_k)`` for ``k = 0..T_ep-2``, targets ``s_{k+1}``: the episode's last
  transition (into the terminal state, which the reference's storage has already
  replaced by the reset observation) is excluded; an episode with ``T_ep < 2`` has ATPL 0;
* the recurrent state starts at zero for every episode;
* the score of a batch is the loss *before* the model trains on that batch; training is
  AdamW (lr 1e-4, weight decay 1e-5) with grad-norm clipping 0.5.

One difference, on purpose: the official code takes one optimizer step per episode; here
one step covers all the batch's training episodes (``steps_per_batch`` to change), so the
whole batch is a single forward and backward pass.

Episodes of different lengths in one ``[N, T]`` batch are laid out as a padded
``[episodes, steps]`` tensor: the encoder and decoder see only real transitions (the
encoder each distinct maze view once), the LSTM runs once over all episodes, and no
Python loop over episodes is needed.
"""

from __future__ import annotations

import copy
import math
import weakref
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from traced_rl.scoring.episodes import (
    Episodes,
    MissingKeyError,
    check_finite,
    find_episodes,
    per_level_mean,
)

__all__ = ["ImageTransitionModel", "VectorTransitionModel", "TransitionPredictionLoss", "Transitions"]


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

    Attributes:
        step: ``int64[M]`` flat batch index of each transition's input step (its target is
            ``step + 1``, in the same row and episode).
        episode: ``int64[M]`` packed-episode index ``e`` of each transition.
        position: ``int64[M]`` index of the transition inside its episode.
        lengths: ``int64[E]`` transitions per packed episode (``T_ep - 1 >= 1``).
        segment: ``int64[E]`` segment id (in :class:`Episodes`) of each packed episode.
    """

    def __init__(self, episodes: Episodes, use: torch.Tensor):
        n, t = episodes.segment.shape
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


class TransitionPredictionLoss(TensorDictModuleBase):
    """ATPL as a score module, with the model's online training built in.

    ``atpl(batch)`` returns a ``[num_levels]`` tensordict (``level_id``, ``score``,
    ``num_episodes``) of pre-update ATPL over complete episodes and, with ``train=True``,
    then takes an optimizer step on the same forward pass.

    With ``background="thread"`` (or ``True``) the model runs in one worker thread, with
    ``background="process"`` in a child process: a call returns as soon as the scores are
    computed and the backward pass and optimizer step go on behind it, overlapping
    whatever the caller does next (the next rollout, the PPO update). Work is queued in
    call order, so each batch is still scored by the model trained on all earlier batches
    and results are identical to ``background=False``. :meth:`submit` returns a future
    instead of blocking at all; :meth:`wait` waits for pending training. A thread shares
    Python's GIL with the caller (on 2 cores it slows the student's PPO update by ~18%);
    a process does not, but costs a few seconds to start and keeps its own copy of the
    model: use :meth:`training_state` / :meth:`load_training_state` (or ``state_dict``,
    which syncs first) to checkpoint. Keep ``torch.set_num_threads(1)`` on 2-core
    machines so the two workers use one core each.

    Args:
        model: an :class:`ImageTransitionModel` or :class:`VectorTransitionModel`.
        obs_key / action_key: where observations and actions are read (``[N, T, ...]``).
        loss: ``"l1"`` or ``"mse"``; defaults to the model's (L1 images, MSE vectors).
        lr / weight_decay / max_grad_norm: AdamW and clipping (spec §2.1 defaults).
        train: default for whether a call trains the model (overridable per call).
        train_on_incomplete: also train on episodes cut by the batch (default False: the
            official code trains on complete episodes only). Scores never use them.
        steps_per_batch: optimizer steps per training call (each on the whole batch).
        autocast_dtype: run the model under ``torch.autocast`` with this dtype (e.g.
            ``torch.bfloat16``: ~2x faster on CPUs with AMX and on GPUs); default ``None``
            keeps float32, as the official code. Losses are always float32.
        background: ``False`` (inline), ``"thread"`` / ``True`` or ``"process"`` (see above).
    """

    def __init__(self, model: _TransitionModel, *, obs_key: NestedKey = "image",
                 action_key: NestedKey = "action", loss: str | None = None, lr: float = 1e-4,
                 weight_decay: float = 1e-5, max_grad_norm: float = 0.5, train: bool = True,
                 train_on_incomplete: bool = False, steps_per_batch: int = 1,
                 autocast_dtype: torch.dtype | None = None, background: bool | str = False,
                 done_key: NestedKey = ("next", "done"), level_id_key: NestedKey = "level_id",
                 is_init_key: NestedKey = "is_init"):
        super().__init__()
        loss = model.loss if loss is None else loss
        if loss not in ("l1", "mse"):
            raise ValueError(f"loss must be 'l1' or 'mse', got {loss!r}")
        if steps_per_batch < 1:
            raise ValueError(f"steps_per_batch must be >= 1, got {steps_per_batch}")
        if lr <= 0 or weight_decay < 0:
            raise ValueError(f"need lr > 0 and weight_decay >= 0, got lr={lr}, weight_decay={weight_decay}")
        self.model = model
        self.loss, self.train_default = loss, train
        self.train_on_incomplete, self.steps_per_batch = train_on_incomplete, steps_per_batch
        self.max_grad_norm = max_grad_norm
        self.autocast_dtype = autocast_dtype
        self.obs_key, self.action_key = obs_key, action_key
        self.done_key, self.level_id_key, self.is_init_key = done_key, level_id_key, is_init_key
        self.in_keys = [obs_key, action_key, done_key, level_id_key]
        self.out_keys = ["level_id", "score", "num_episodes"]
        self.optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
        #: training loss of the last finished training call (a float), for logging
        self.last_train_loss: float | None = None
        mode = {False: None, None: None, True: "thread", "thread": "thread", "process": "process"}.get(background, "?")
        if mode == "?":
            raise ValueError(f"background must be False, 'thread' or 'process', got {background!r}")
        self.background = mode
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="atpl") if mode == "thread" else None
        self._pending: Future | None = None  # the last queued job (scores + training)
        self._process = None
        if mode == "process":
            from traced_rl.scoring.worker import ProcessWorker

            config = dict(obs_key=obs_key, action_key=action_key, loss=loss, lr=lr, weight_decay=weight_decay,
                          max_grad_norm=max_grad_norm, train=train, train_on_incomplete=train_on_incomplete,
                          steps_per_batch=steps_per_batch, autocast_dtype=autocast_dtype, done_key=done_key,
                          level_id_key=level_id_key, is_init_key=is_init_key)
            self._process = ProcessWorker(model, config)
            weakref.finalize(self, self._process.close)

    # ------------------------------------------------------------------ inputs
    def episodes(self, batch: TensorDictBase) -> Episodes:
        return find_episodes(batch, done_key=self.done_key, level_id_key=self.level_id_key,
                             is_init_key=self.is_init_key)

    def _inputs(self, batch: TensorDictBase) -> _Inputs:
        """Model inputs as new tensors (the batch may be reused by a collector afterwards)."""
        device = next(self.model.parameters()).device
        obs, action = batch.get(self.obs_key, None), batch.get(self.action_key, None)
        for key, value in ((self.obs_key, obs), (self.action_key, action)):
            if value is None:
                raise MissingKeyError(f"ATPL needs {key!r} in the batch")
            if tuple(value.shape[:2]) != tuple(batch.shape):
                raise ValueError(f"{key!r} must start with the batch shape {tuple(batch.shape)}, "
                                 f"got {tuple(value.shape)}")
            check_finite(key, value)
        obs = obs.to(device).flatten(0, 1)
        action = self.model.prepare_action(action.to(device)).flatten(0, 1)  # [N*T, A]
        if not obs.is_floating_point():
            # discrete observations (maze views) repeat a lot: encode each distinct one once
            distinct, inverse = torch.unique(obs.flatten(1), dim=0, return_inverse=True)
            distinct = self.model.prepare_obs(distinct.view(-1, *obs.shape[1:]))
            return _Inputs(distinct[inverse], action, distinct, inverse)
        return _Inputs(self.model.prepare_obs(obs).clone(), action, None, None)

    # ------------------------------------------------------------------ model pass
    def transition_losses(self, inputs: _Inputs, tr: Transitions) -> torch.Tensor:
        """Per-transition loss (mean over elements), ``float[M]``, differentiable."""
        if tr.step.numel() == 0:
            return inputs.obs.new_zeros(0)
        if self.autocast_dtype is None:
            return self._transition_losses(inputs, tr)
        with torch.autocast(inputs.obs.device.type, dtype=self.autocast_dtype):
            return self._transition_losses(inputs, tr)

    def _transition_losses(self, inputs: _Inputs, tr: Transitions) -> torch.Tensor:
        if inputs.distinct is None:
            emb = self.model.encode(inputs.obs[tr.step])
        else:
            emb = self.model.encode(inputs.distinct)[inputs.inverse[tr.step]]
        feat = torch.cat([emb, inputs.action[tr.step]], -1)  # [M, D]
        padded = feat.new_zeros(tr.num_episodes, int(tr.lengths.max()), feat.shape[-1])
        padded[tr.episode, tr.position] = feat
        # padding sits after each episode's end and the LSTM is causal, so the padded run
        # gives the packed result at every real step; its backward is ~7x faster on CPU
        out, _ = self.model.rnn(padded)
        pred = self.model.decode(out[tr.episode, tr.position]).float()  # [M, *obs_shape]
        err = pred - inputs.obs[tr.step + 1]
        err = err.abs() if self.loss == "l1" else err.square()
        return err.flatten(1).mean(-1)

    def _run(self, inputs: _Inputs, tr: Transitions, num_segments: int, train: bool,
             scores_ready: Future) -> None:
        """Score (pre-update), publish the scores, then train. Runs inline or in the worker."""
        try:
            with torch.set_grad_enabled(train):
                losses = self.transition_losses(inputs, tr)
            per_episode = torch.zeros(tr.num_episodes, device=losses.device).index_add_(
                0, tr.episode, losses.detach()) / tr.lengths.clamp_min(1).to(losses.device)
            scores = torch.zeros(num_segments, device=losses.device)
            scores[tr.segment] = per_episode
        except BaseException as err:  # surface in the caller, not the worker
            scores_ready.set_exception(err)
            return
        scores_ready.set_result(scores)
        if train and losses.numel():
            for k in range(self.steps_per_batch):
                if k:  # later steps need a fresh forward
                    losses = self.transition_losses(inputs, tr)
                self._step(losses.mean())

    def _step(self, loss: torch.Tensor) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.max_grad_norm is not None and math.isfinite(self.max_grad_norm):
            nn.utils.clip_grad_norm_(self.model.parameters(), self.max_grad_norm)
        self.optimizer.step()
        self.last_train_loss = float(loss.detach())

    # ------------------------------------------------------------------ public API
    def submit_episode_scores(self, batch: TensorDictBase, episodes: Episodes | None = None,
                              train: bool | None = None) -> Future:
        """Queue scoring (and training) of a batch; a future of ``float[S]`` per-segment ATPL
        (0 for segments with < 2 steps). Inputs are copied before this returns."""
        episodes = self.episodes(batch) if episodes is None else episodes
        train = self.train_default if train is None else train
        inputs = self._inputs(batch)
        tr = Transitions(episodes, episodes.complete | (train and self.train_on_incomplete))
        if self._process is not None:
            return self._process.submit(inputs, tr, episodes.num_segments, train)
        scores_ready: Future = Future()
        if self._worker is None:
            self._run(inputs, tr, episodes.num_segments, train, scores_ready)
            return scores_ready
        self._raise_training_error()
        self._pending = self._worker.submit(self._run, inputs, tr, episodes.num_segments, train, scores_ready)
        return scores_ready

    def episode_scores(self, batch: TensorDictBase, episodes: Episodes | None = None,
                       train: bool | None = None) -> torch.Tensor:
        """Pre-update ATPL of every segment, ``float[S]`` (0 for segments with < 2 steps);
        training (if ``train``) follows, in the background with ``background=True``."""
        episodes = self.episodes(batch) if episodes is None else episodes
        return self.submit_episode_scores(batch, episodes, train).result().to(episodes.length.device)

    def submit(self, batch: TensorDictBase, train: bool | None = None) -> Future:
        """Like calling the module, but returns a future of the per-level tensordict."""
        episodes = self.episodes(batch)
        seg_scores = self.submit_episode_scores(batch, episodes, train)
        out: Future = Future()

        def finish(done: Future) -> None:
            try:
                out.set_result(per_level_mean(episodes.level_id, done.result().to(episodes.length.device),
                                              episodes.complete))
            except BaseException as err:
                out.set_exception(err)

        seg_scores.add_done_callback(finish)
        return out

    def forward(self, batch: TensorDictBase, train: bool | None = None) -> TensorDict:
        return self.submit(batch, train).result()

    def wait(self) -> None:
        """Block until all queued scoring and training has finished (re-raising its errors)."""
        if self._process is not None:
            self._process.barrier()
            return
        if self._pending is not None:
            self._pending.result()
        self._raise_training_error()

    def _raise_training_error(self) -> None:
        if self._pending is not None and self._pending.done() and self._pending.exception() is not None:
            err, self._pending = self._pending.exception(), None
            raise RuntimeError("background training of the transition model failed") from err

    # ------------------------------------------------------------------ checkpoints
    def training_state(self) -> dict:
        """A copy of the model and optimizer state after all queued work:
        ``{"model": ..., "optimizer": ...}``. With a process worker the parent's copy of the
        model is refreshed too."""
        if self._process is not None:
            state = self._process.get_state()
            self.model.load_state_dict(state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
            return state
        self.wait()
        # a copy: state_dict()s reference the live tensors, which later steps change
        return copy.deepcopy({"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict()})

    def load_training_state(self, state: dict) -> None:
        """Restore what :meth:`training_state` returned (model and optimizer)."""
        self.wait()
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self._process is not None:
            self._process.set_state(state)

    def state_dict(self, *args, **kwargs):
        if self._process is not None:
            self.training_state()  # pull the child's parameters into self.model
        else:
            self.wait()  # never save a half-applied optimizer step
        return super().state_dict(*args, **kwargs)

    def close(self) -> None:
        """Stop a background worker (idempotent); the module is unusable afterwards."""
        if self._worker is not None:
            self._worker.shutdown(wait=True)
        if self._process is not None:
            self._process.close()
