"""ATPL: the Average Transition-Prediction Loss of a learned recurrent dynamics model.

TRACED (paper §3.1, eq. 2) adds to PVL how badly a learned model predicts the next
observation: per episode, ``ATPL = (1/(T_ep - 1)) Σ_k ℓ(ŝ_{k+1}, s_{k+1})`` with ``ŝ`` the
prediction from ``(s_0..s_k, a_0..a_k)``, ``ℓ`` the per-element mean L1 error (maze
images) or squared error (state vectors). As in the official code (spec §2.1):

* inputs ``(s_k, a_k)`` for ``k = 0..T_ep-2``, targets ``s_{k+1}``: the episode's last
  transition (into the terminal state, which the reference's storage has already
  replaced by the reset observation) is excluded; an episode with ``T_ep < 2`` has ATPL 0;
* the recurrent state starts at zero for every episode;
* an episode's score is the loss *before* the model trains on it; training is AdamW
  (lr 1e-4, weight decay 1e-5) with grad-norm clipping 0.5.

Two training schedules (``train_steps``): ``"batch"`` scores the whole batch with the
pre-batch model and then takes one step (``steps_per_batch`` to change) on all its
training episodes, a single forward and backward pass; ``"episode"`` is the official
code's: one step per episode, in segment order, each episode scored just before its step.

Episodes of different lengths in one ``[N, T]`` batch are laid out as a padded
``[episodes, steps]`` tensor: the encoder and decoder see only real transitions (the
encoder each distinct maze view once), the LSTM runs once over all episodes, and no
Python loop over episodes is needed (except for the inherently sequential ``"episode"``
training, which loops over episodes and runs the model on one episode at a time).

:class:`~traced_rl.scoring.transition.TransitionTrainer` holds the model and optimizer and
does the work (:mod:`traced_rl.scoring.transition`); :class:`TransitionPredictionLoss`
prepares batches and runs the trainer inline, in a worker thread or (a copy of it) in a
child process (``worker.ProcessWorker``).
"""

from __future__ import annotations

import copy
import weakref
from concurrent.futures import Future, ThreadPoolExecutor

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from traced_rl.precision import check_autocast
from traced_rl.scoring.episodes import (
    Episodes,
    MissingKeyError,
    check_finite,
    find_episodes,
    per_level_mean,
)
from traced_rl.scoring.transition import (
    TRAIN_STEPS,
    ImageTransitionModel,
    Job,
    Transitions,
    TransitionTrainer,
    VectorTransitionModel,
    _Inputs,
    _TransitionModel,
)
from traced_rl.scoring.worker import ProcessWorker

# the models and the trainer live in scoring.transition; they stay importable from here
__all__ = ["ImageTransitionModel", "VectorTransitionModel", "TransitionPredictionLoss", "TransitionTrainer",
           "Transitions", "Job", "TRAIN_STEPS"]


class TransitionPredictionLoss(TensorDictModuleBase):
    """ATPL as a score module, with the model's online training built in.

    ``atpl(batch)`` returns a ``[num_levels]`` tensordict (``level_id``, ``score``,
    ``num_episodes``) of ATPL over complete episodes, averaged per level, and, with
    ``train=True``, trains the model on the batch. With ``train_steps="batch"`` every
    episode is scored by the model as it was before the batch, then ``steps_per_batch``
    optimizer steps on the whole batch follow (one forward pass serves the score and the
    first step). With ``train_steps="episode"`` (the official code, spec §2.1) the
    batch's training episodes are taken one by one in segment order (env row by env row,
    chronologically within a row): each is scored by the current model, then one AdamW
    step on that episode's mean loss follows, so episode ``e`` is scored after ``e`` steps.

    With ``background="thread"`` (or ``True``) the model runs in one worker thread, with
    ``background="process"`` in a child process: a call returns as soon as the scores are
    computed and the backward pass and optimizer step go on behind it, overlapping
    whatever the caller does next (the next rollout, the PPO update). (With
    ``train_steps="episode"`` scores and steps alternate, so the scores are ready only
    after the training; :meth:`submit` still lets the caller overlap it.) Work is queued in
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
            official code trains on complete episodes only). Scores never use them; with
            ``train_steps="episode"`` they take their place in segment order.
        train_steps: ``"batch"`` (default) or ``"episode"`` (one step per training episode
            with >= 2 steps, as the official code), see above.
        steps_per_batch: optimizer steps per training call (each on the whole batch);
            ``train_steps="batch"`` only.
        autocast_dtype: run the model under ``torch.autocast`` with this dtype (e.g.
            ``torch.bfloat16``: ~2x faster on CPUs with AMX and on GPUs; refused where the
            device has no native bfloat16, see :mod:`traced_rl.precision`); default ``None``
            keeps float32, as the official code. Losses are always float32.
        fused_optimizer: AdamW's fused kernel (``fused=True``) instead of torch's
            per-parameter loop: the AdamW step 2.5-3x faster, per-episode training 13-20% on the
            CPU, but other rounding, so scores drift from the default's; default ``False``.
        background: ``False`` (inline), ``"thread"`` / ``True`` or ``"process"`` (see above).
    """

    def __init__(self, model: _TransitionModel, *, obs_key: NestedKey = "image",
                 action_key: NestedKey = "action", loss: str | None = None, lr: float = 1e-4,
                 weight_decay: float = 1e-5, max_grad_norm: float = 0.5, train: bool = True,
                 train_on_incomplete: bool = False, train_steps: str = "batch", steps_per_batch: int = 1,
                 autocast_dtype: torch.dtype | None = None, fused_optimizer: bool = False,
                 background: bool | str = False,
                 done_key: NestedKey = ("next", "done"), level_id_key: NestedKey = "level_id",
                 is_init_key: NestedKey = "is_init"):
        super().__init__()
        loss = model.loss if loss is None else loss
        if loss not in ("l1", "mse"):
            raise ValueError(f"loss must be 'l1' or 'mse', got {loss!r}")
        if train_steps not in TRAIN_STEPS:
            raise ValueError(f"train_steps must be one of {TRAIN_STEPS}, got {train_steps!r}")
        if steps_per_batch < 1:
            raise ValueError(f"steps_per_batch must be >= 1, got {steps_per_batch}")
        if train_steps == "episode" and steps_per_batch != 1:
            raise ValueError(f"steps_per_batch applies to train_steps='batch' only (train_steps='episode' takes "
                             f"one step per episode), got steps_per_batch={steps_per_batch}")
        if lr <= 0 or weight_decay < 0:
            raise ValueError(f"need lr > 0 and weight_decay >= 0, got lr={lr}, weight_decay={weight_decay}")
        mode = {False: None, None: None, True: "thread", "thread": "thread", "process": "process"}.get(background, "?")
        if mode == "?":
            raise ValueError(f"background must be False, 'thread' or 'process', got {background!r}")
        device = next(model.parameters()).device
        check_autocast(autocast_dtype, device, "TransitionPredictionLoss")
        self.model = model
        self.trainer = TransitionTrainer(model, loss=loss, lr=lr, weight_decay=weight_decay,
                                         max_grad_norm=max_grad_norm, steps_per_batch=steps_per_batch,
                                         train_steps=train_steps, autocast_dtype=autocast_dtype,
                                         fused_optimizer=fused_optimizer)
        self.optimizer = self.trainer.optimizer
        self.loss, self.train_default = loss, train
        self.train_on_incomplete, self.steps_per_batch = train_on_incomplete, steps_per_batch
        self.train_steps, self.max_grad_norm, self.autocast_dtype = train_steps, max_grad_norm, autocast_dtype
        self.obs_key, self.action_key = obs_key, action_key
        self.done_key, self.level_id_key, self.is_init_key = done_key, level_id_key, is_init_key
        self.in_keys = [obs_key, action_key, done_key, level_id_key]
        self.out_keys = ["level_id", "score", "num_episodes"]
        self.background = mode
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="atpl") if mode == "thread" else None
        self._pending: Future | None = None  # the last queued job (scores + training)
        self._process: ProcessWorker | None = None
        if mode == "process":
            # the child gets a copy: sending the live trainer would move its tensors to shared
            # memory, and the parent's model would then change under it while the child trains
            self._process = ProcessWorker(copy.deepcopy(self.trainer))
            weakref.finalize(self, self._process.close)

    @property
    def last_train_loss(self) -> float | None:
        """Training loss of the last finished training call (a float), for logging; ``None``
        with ``background="process"`` (the child keeps it)."""
        return self.trainer.last_train_loss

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

    def transition_losses(self, inputs: _Inputs, tr: Transitions) -> torch.Tensor:
        """Per-transition loss (mean over elements) of all episodes in one pass, ``float[M]``."""
        return self.trainer.transition_losses(inputs, tr)

    # ------------------------------------------------------------------ public API
    def submit_episode_scores(self, batch: TensorDictBase, episodes: Episodes | None = None,
                              train: bool | None = None) -> Future:
        """Queue scoring (and training) of a batch; a future of ``float[S]`` per-segment ATPL
        (0 for segments with < 2 steps). Inputs are copied before this returns."""
        episodes = self.episodes(batch) if episodes is None else episodes
        train = self.train_default if train is None else train
        inputs = self._inputs(batch)
        tr = Transitions(episodes, episodes.complete | (train and self.train_on_incomplete))
        job = Job(inputs, tr, episodes.num_segments, train)
        if self._process is not None:
            return self._process.submit(job)
        scores_ready: Future = Future()
        if self._worker is None:
            self.trainer.run(job, scores_ready)
            return scores_ready
        self._raise_training_error()
        self._pending = self._worker.submit(self.trainer.run, job, scores_ready)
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
            self.trainer.load_training_state(state)
            return state
        self.wait()
        return self.trainer.training_state()

    def load_training_state(self, state: dict) -> None:
        """Restore what :meth:`training_state` returned (model and optimizer)."""
        self.wait()
        self.trainer.load_training_state(state)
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
