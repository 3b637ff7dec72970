"""One UED loop for DR, PLR⊥, ACCEL, ACCEL+ATPL, TRACED−ATPL, TRACED, ACCEL-CENIE, SFL and PAIRED (spec §3.1).

Algorithms are configurations of the same cycle, not code paths:

| algo | new levels | buffer | editor | α (ATPL) | β (CL) | novelty (CENIE) | gradient on new levels |
|---|---|---|---|---|---|---|---|
| ``dr`` | clutter | – | – | 0 | 0 | – | yes |
| ``plr`` | clutter | yes | – | 0 | 0 | – | no (PLR⊥) |
| ``accel`` | empty rooms | yes | yes | 0 | 0 | – | no |
| ``accel_atpl`` | empty rooms | yes | yes | 1 | 0 | – | no |
| ``traced_no_atpl`` | empty rooms | yes | yes | 0 | 1 | – | no |
| ``traced`` | empty rooms | yes | yes | 1 | 1 | – | no |
| ``accel_cenie`` | empty rooms | yes | yes | 0 | 0 | yes | no |
| ``sfl`` | clutter + learnability pool | – | – | 0 | 0 | – | yes |
| ``paired`` | a learned adversary | – | – | 0 | 0 | – | yes (and the antagonist) |
| ``add`` | a regret-guided diffusion model | – | – | 0 | 0 | – | yes |

With novelty, the scores carry each level's CENIE novelty (a
:class:`~traced_rl.scoring.novelty.NoveltyScore` inside the :class:`RegretScore`) and the
buffer ranks it beside the regret (its ``novelty_weight``).

The buffer-less algorithms (DR, SFL) train on every batch; their levels come from a
*teacher*: the generator itself (DR), or a teacher object with ``propose(n, updates) ->
(levels, metrics)``, ``observe(levels, batch, updates) -> metrics`` (after the student's
update on ``batch``) and ``state_dict`` / ``load_state_dict``. SFL's is a
:class:`~traced_rl.curriculum.learnability.LearnabilityPool` (half the slots from the most
learnable of a large pool of random levels, rescored every ``interval`` updates); PAIRED's a
:class:`~traced_rl.curriculum.paired.PairedTeacher` (an adversary policy builds the levels,
an antagonist student plays them too, and the adversary learns from their regret).

A cycle: the teacher decides (new levels | replay). New levels: generate ``num_envs``
levels, roll out without a gradient step, score, offer them to the buffer. Replay: draw
levels by Task Priority, roll out, PPO update (the scores are computed meanwhile), update
the buffer's scores, Co-Learnability, then (ACCEL family) edit the selected levels, roll
out the children without gradient, score them and put them in the buffer (replacing their
parents, or competing like new levels: the buffer config's ``children`` switch).

In a replay rollout a slot either keeps its level for the whole rollout
(``replay_draws="rollout"``, paper Alg. 1) or draws a new one from the buffer at every
episode end (``"episode"``, the official runner; :class:`~traced_rl.curriculum.replay.BufferLevelSource`).
New-level and child rollouts always restart their own level.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type

from traced_rl.agents.ppo import PPO
from traced_rl.curriculum.buffer import LevelBuffer
from traced_rl.curriculum.editing import reference_edit_statistic, select_for_editing
from traced_rl.curriculum.learnability import Teacher
from traced_rl.curriculum.replay import REPLAY_DRAWS, BufferLevelSource
from traced_rl.envs.level_source import LevelSource, level_env, use_level_source
from traced_rl.scoring.episodes import find_episodes
from traced_rl.scoring.regret import RegretScore

__all__ = ["ALGORITHMS", "AlgorithmSpec", "UEDLoop"]


@dataclass(frozen=True)
class AlgorithmSpec:
    # "clutter": the domain's full random distribution (maze walls, BipedalWalker FULL
    # ranges); "empty": its simplest levels (empty rooms, EASY terrain)
    generator: str  # "clutter" | "empty"
    buffer: bool
    editor: bool
    alpha: float
    beta: float
    novelty: bool = False  # CENIE: levels also ranked by the novelty of the student's behaviour
    # buffer-less algorithms: where levels come from; "generator" (DR) or a teacher object:
    # "learnability" (SFL's LearnabilityPool), "adversary" (PAIRED's PairedTeacher) or
    # "diffusion" (ADD's ADDTeacher)
    teacher: str = "generator"
    # the algorithm's own replay probability, which a null level_buffer.replay_prob takes
    # (PLR⊥: 0.5, as in the official code's configs); None: the recipe's (maze 0.8, BipedalWalker 0.9)
    replay_prob: float | None = None
    summary: str = ""  # one line, the paper's name first: what the recipes' --help says of it


ALGORITHMS: dict[str, AlgorithmSpec] = {
    "dr": AlgorithmSpec("clutter", buffer=False, editor=False, alpha=0.0, beta=0.0,
                        summary="DR: every level fresh from the random generator, no level buffer"),
    "plr": AlgorithmSpec("clutter", buffer=True, editor=False, alpha=0.0, beta=0.0, replay_prob=0.5,
                         summary="PLR⊥: random levels; the highest-regret ones kept in the buffer and replayed"),
    "accel": AlgorithmSpec("empty", buffer=True, editor=True, alpha=0.0, beta=0.0,
                           summary="ACCEL: PLR⊥ from the simplest levels, replayed levels edited into new ones"),
    "accel_atpl": AlgorithmSpec("empty", buffer=True, editor=True, alpha=1.0, beta=0.0,
                                summary="ACCEL+ATPL: ACCEL, the regret plus scores.alpha x the transition-prediction "
                                        "loss"),
    "traced_no_atpl": AlgorithmSpec("empty", buffer=True, editor=True, alpha=0.0, beta=1.0,
                                    summary="TRACED−ATPL: ACCEL, replay ranked with scores.beta x Co-Learnability"),
    "traced": AlgorithmSpec("empty", buffer=True, editor=True, alpha=1.0, beta=1.0,
                            summary="TRACED: ACCEL with both ATPL (scores.alpha) and Co-Learnability (scores.beta)"),
    "accel_cenie": AlgorithmSpec("empty", buffer=True, editor=True, alpha=0.0, beta=0.0, novelty=True,
                                 summary="ACCEL-CENIE: ACCEL, replay also ranked by the novelty of the student's "
                                         "behaviour (novelty.*)"),
    "sfl": AlgorithmSpec("clutter", buffer=False, editor=False, alpha=0.0, beta=0.0, teacher="learnability",
                         summary="SFL: sfl.share of each batch from the most learnable, p(1 - p), of a pool of "
                                 "random levels"),
    "paired": AlgorithmSpec("clutter", buffer=False, editor=False, alpha=0.0, beta=0.0, teacher="adversary",
                            summary="PAIRED: an adversary (paired.*) learns to build levels of high regret, "
                                    "student vs antagonist"),
    "add": AlgorithmSpec("clutter", buffer=False, editor=False, alpha=0.0, beta=0.0, teacher="diffusion",
                         summary="ADD: each batch from a pre-trained diffusion model, guided by a critic's "
                                 "regret (add.*)"),
}

_FRESH_ID_BASE = 1 << 40  # ids of levels not (yet) in the buffer, far from the buffer's own


@dataclass
class _Admission:
    """Levels scored in a cycle, waiting to enter the buffer.

    ``kind``: ``"new"`` or ``"edit"``; ``scores``: a future of (or) the per-level scores of
    the rollout; ``levels``: the played levels (``[num_envs]``, new levels and competing
    children) or the children (``[num_parents]``, ``children="replace"``, indexed by the
    scores' rows); ``observed``: the staleness clock at their draw (``int64[num_envs]``, or
    ``None`` for replaced children); ``parents``: ``int64[num_parents]`` buffer slots the
    children replace, or ``None``.
    """

    kind: str
    scores: Any
    levels: Any
    observed: torch.Tensor | None
    parents: torch.Tensor | None = None

    def result(self) -> TensorDictBase:
        """The scores, waited for once."""
        if isinstance(self.scores, Future):
            self.scores = self.scores.result()
        return self.scores


@dataclass
class LoopCounters:
    cycles: int = 0
    new_cycles: int = 0
    replay_cycles: int = 0
    edit_cycles: int = 0
    env_steps: int = 0
    unsolvable_rejected: int = 0  # new levels and children kept out by ``reject_unsolvable``


class UEDLoop:
    """The curriculum cycle around a student.

    Args:
        env: a batched level env (``reset(levels=, level_ids=)``) wrapped with ``InitTracker``
            and the student's recurrent-state primer.
        actor: the student's policy for rollouts (a TorchRL ``ProbabilisticActor`` or any module
            writing the same keys, e.g. :class:`~traced_rl.agents.MazeActorStep`); it samples.
        ppo: the :class:`~traced_rl.agents.ppo.PPO` of the student.
        algo: a key of :data:`ALGORITHMS`.
        generator: new levels, ``sample(n)``; editor: ``mutate(levels)`` (ACCEL family).
        buffer: the :class:`LevelBuffer` (not used by ``dr``).
        regret: the :class:`RegretScore` (its ``alpha`` must match the algorithm's).
        rollout_length: T.
        num_parents: levels edited per replay cycle (4 in the paper).
        return_key: the reward that episode returns are summed from, for ``train/`` metrics and
            the reference edit selection (``("next", "reward_raw")`` behind a
            :class:`~traced_rl.envs.transforms.ReturnScaling`: returns in the env's units).
        solved_threshold: an episode is solved iff its return exceeds this (0 mazes, 230 BipedalWalker).
        buffer_metrics: ``buffer -> {name: float}``, more ``level_buffer/`` metrics every cycle.
        replay_draws: ``"rollout"`` (one level per slot and replay rollout) or ``"episode"``
            (a new Task-Priority draw at every episode end of a replay rollout).
        teacher: the teacher object of an algorithm whose ``teacher`` is not ``"generator"``
            (SFL's :class:`~traced_rl.curriculum.learnability.LearnabilityPool`).
        rollout: ``(steps, reset_td) -> [N, steps] batch``, a drop-in for
            ``env.rollout(steps, actor, tensordict=reset_td, break_when_any_done=False,
            auto_reset=False)`` such as :class:`~traced_rl.envs.maze.rollout.MazeRollout`
            (the same batch without TorchRL's per-step overhead); default ``None``: TorchRL's.
        defer_admissions: admit new levels and children at the next cycle (before its own
            buffer writes) instead of waiting for their scores now, so that a background
            transition model scores them while the next rollout and PPO update run. The
            buffer's writes keep their order; what changes is that the next cycle's draws
            (replay decision, replay levels, staleness) see the buffer without them. Off in
            both presets; :meth:`pending_state` is what a checkpoint keeps of them.

    ``env`` may have a batch of several dims (a ``ParallelEnv`` of ``[workers, envs]``): its
    slots are numbered row-major, and rollouts are flattened to ``[num_envs, T]``.
    """

    def __init__(self, env, actor, ppo: PPO, *, algo: str, generator, editor=None,
                 buffer: LevelBuffer | None = None, regret: RegretScore, rollout_length: int = 256,
                 num_parents: int = 4, return_key: NestedKey = ("next", "reward"), solved_threshold: float = 0.0,
                 buffer_metrics: Callable[[LevelBuffer], dict[str, float]] | None = None,
                 replay_draws: str = "rollout", teacher: Teacher | None = None,
                 rollout: Callable[[int, TensorDictBase], TensorDictBase] | None = None,
                 defer_admissions: bool = False):
        if algo not in ALGORITHMS:
            raise ValueError(f"unknown algo {algo!r}; choose from {sorted(ALGORITHMS)}")
        if replay_draws not in REPLAY_DRAWS:
            raise ValueError(f"replay_draws must be one of {REPLAY_DRAWS}, got {replay_draws!r}")
        self.spec = spec = ALGORITHMS[algo]
        self.algo = algo
        if spec.buffer and buffer is None:
            raise ValueError(f"algo {algo!r} needs a level buffer")
        if spec.editor and editor is None:
            raise ValueError(f"algo {algo!r} needs a level editor")
        if (regret.alpha != 0) != (spec.alpha != 0):
            raise ValueError(f"algo {algo!r} has alpha={spec.alpha}, the RegretScore has alpha={regret.alpha}")
        if buffer is not None and (buffer.config.beta != 0) != (spec.beta != 0):
            raise ValueError(f"algo {algo!r} has beta={spec.beta}, the buffer has beta={buffer.config.beta}")
        if (regret.novelty is not None) != spec.novelty:
            raise ValueError(f"algo {algo!r} {'needs' if spec.novelty else 'has no'} a novelty score, "
                             f"the RegretScore has {'one' if regret.novelty is not None else 'none'}")
        if (teacher is not None) != (spec.teacher != "generator"):
            raise ValueError(f"algo {algo!r} {'needs a ' + spec.teacher if spec.teacher != 'generator' else 'takes no'}"
                             f" teacher object")
        if buffer is not None and (buffer.config.novelty_weight > 0) != spec.novelty:
            raise ValueError(f"algo {algo!r} {'ranks' if spec.novelty else 'does not rank'} novelty, the buffer "
                             f"has novelty_weight={buffer.config.novelty_weight}")
        self.env, self.actor, self.ppo = env, actor, ppo
        self.generator, self.editor, self.buffer, self.regret = generator, editor, buffer, regret
        self.teacher = teacher
        self.rollout_length, self.num_parents = rollout_length, num_parents
        self.return_key, self.solved_threshold, self.buffer_metrics = return_key, float(solved_threshold), buffer_metrics
        self.replay_draws = replay_draws
        self._rollout = rollout
        # a start direction drawn at load (spec §4.5) belongs to the level that was played;
        # vars(), not getattr: a ParallelEnv would forward the lookup to its workers
        self._reads_levels = bool(vars(level_env(env)).get("randomize_start_dir", False))
        self.num_envs = env.batch_size.numel()
        if spec.editor and self.num_envs % num_parents:
            raise ValueError(f"num_envs ({self.num_envs}) must be a multiple of num_parents ({num_parents})")
        self.defer_admissions = bool(defer_admissions)
        self._deferred: _Admission | None = None
        self.counters = LoopCounters()
        self._seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def _timed(self, phase: str):
        tic = time.perf_counter()
        try:
            yield
        finally:
            self._seconds[phase] += time.perf_counter() - tic

    # ------------------------------------------------------------------ pieces
    def rollout(self, levels, level_ids: torch.Tensor, source: LevelSource | None = None) -> TensorDictBase:
        """``[num_envs, T]`` batch of the actor on ``levels``: done slots replay their level,
        or load one from ``source`` when given."""
        with self._timed("rollout"):
            td = self.env.reset(levels=levels, level_ids=level_ids)
            with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM), use_level_source(self.env, source):
                if self._rollout is not None:
                    batch = self._rollout(self.rollout_length, td)
                else:
                    batch = self.env.rollout(self.rollout_length, self.actor, tensordict=td,
                                             break_when_any_done=False, auto_reset=False)
            if batch.batch_dims > 2:  # [W, E, T] from a ParallelEnv
                batch = batch.reshape(self.num_envs, self.rollout_length)
        self.counters.env_steps += batch.numel()
        return batch

    def _played(self, levels):
        """``levels`` as the env loaded them (with the start direction it drew, if it draws one)."""
        return self.env.levels.reshape(-1) if self._reads_levels else levels

    def _fresh_ids(self) -> torch.Tensor:
        return _FRESH_ID_BASE + torch.arange(self.num_envs)

    def _scored_rows(self, scores: TensorDictBase) -> torch.Tensor:
        return scores["level_id"] - _FRESH_ID_BASE  # env row of each scored fresh level

    # ------------------------------------------------------------------ cycle
    def cycle(self) -> dict[str, float]:
        """One teacher decision and what follows; returns the cycle's metrics."""
        self.counters.cycles += 1
        self._seconds.clear()
        metrics: dict[str, float] = {}
        if not self.spec.buffer:  # DR, SFL: train on every new batch
            if self.teacher is None:
                levels = self.generator.sample(self.num_envs)
            else:
                with self._timed("teacher"):
                    levels, proposed = self.teacher.propose(self.num_envs, self.ppo.num_updates)
                metrics.update(proposed)
            batch = self.rollout(levels, self._fresh_ids())
            with self._timed("advantages"):
                self.ppo.advantages(batch)
            with self._timed("update"):
                metrics.update({f"train/{k}": v for k, v in self.ppo.update(batch).items()})
            metrics.update(self._episode_metrics(batch))
            if self.teacher is not None:
                with self._timed("teacher"):
                    metrics.update(self.teacher.observe(levels, batch, self.ppo.num_updates))
            self.counters.new_cycles += 1
        elif self.buffer.sample_replay_decision():
            metrics.update(self._replay_cycle())
        else:
            metrics.update(self._new_levels_cycle())
        metrics.update({f"loop/{k}": float(v) for k, v in vars(self.counters).items()})
        metrics["loop/ppo_updates"] = float(self.ppo.num_updates)
        if self.buffer is not None:
            metrics.update({f"level_buffer/{k}": v for k, v in self.buffer.stats().items()})
            # cumulative: replay decisions, levels inserted / rejected / evicted / replaced by children
            metrics.update({f"level_buffer/{k}": float(v) for k, v in self.buffer.counters.items()})
            if self.buffer_metrics is not None:
                metrics.update({f"level_buffer/{k}": v for k, v in self.buffer_metrics(self.buffer).items()})
        metrics.update(self.regret.metrics())
        metrics.update({f"time/{k}_s": v for k, v in self._seconds.items()})
        return metrics

    def _new_levels_cycle(self) -> dict[str, float]:
        levels = self.generator.sample(self.num_envs)
        observed = self.buffer.observe(self.num_envs)  # staleness clock of unseen levels (spec §1.5)
        batch = self.rollout(levels, self._fresh_ids())
        levels = self._played(levels)
        with self._timed("advantages"):
            self.ppo.advantages(batch)  # no gradient step on new levels (PLR⊥)
        with self._timed("score"):
            ready = self.regret.submit(batch, rollout_kind="new")
        self.counters.new_cycles += 1
        metrics = self._admit_deferred()  # the previous cycle's levels go in first
        return {**metrics, **self._admit_or_defer(_Admission("new", ready, levels, observed))}

    def _admit_or_defer(self, admission: _Admission) -> dict[str, float]:
        if not self.defer_admissions:
            return self._admit(admission)
        self._deferred = admission
        return {}

    def _admit_deferred(self) -> dict[str, float]:
        """Admit the levels of the previous cycle (``defer_admissions``; nothing otherwise)."""
        admission, self._deferred = self._deferred, None
        return {} if admission is None else self._admit(admission)

    def _admit(self, a: _Admission) -> dict[str, float]:
        """Wait for ``a``'s scores and put its levels into the buffer."""
        with self._timed("score"):
            scores = a.result()
        buf = self.buffer
        rows = self._scored_rows(scores)  # env row (new, compete) or child index (replace)
        keep = self._admissible(a.levels[rows])  # a rejected child leaves its parent in place
        scored = rows.numel()
        rows, scores = rows[keep], scores[keep]
        if a.kind == "new":
            before = buf.counters["inserted"]
            slots = buf.insert_batch(a.levels[rows], scores["score"], self._extras(scores), kind="new",
                                     observed=a.observed[rows])
            return {"teacher/new_levels": float(scored), "teacher/inserted": float((slots >= 0).sum()),
                    "teacher/unsolvable_rejected": float(scored - rows.numel()),
                    "level_buffer/newcomers_admitted": float(buf.counters["inserted"] - before)}
        before = buf.counters["inserted"] + buf.counters["replaced"]
        if a.parents is not None:
            placed = buf.replace_batch(a.parents[rows], a.levels[rows], scores["score"], self._extras(scores))
        else:
            placed = buf.insert_batch(a.levels[rows], scores["score"], self._extras(scores), kind="edit",
                                      observed=a.observed[rows])
        return {"teacher/children": float(scored), "teacher/children_placed": float((placed >= 0).sum()),
                "teacher/unsolvable_rejected": float(scored - rows.numel()),
                "level_buffer/children_admitted": float(buf.counters["inserted"] + buf.counters["replaced"] - before)}

    def pending_state(self) -> dict | None:
        """The levels scored but not yet admitted (``defer_admissions``), their scores waited
        for: what a checkpoint keeps so that a resume admits them where the run would have."""
        a = self._deferred
        if a is None:
            return None
        return {"kind": a.kind, "scores": a.result(), "levels": a.levels, "observed": a.observed, "parents": a.parents}

    def load_pending_state(self, state: dict | None) -> None:
        self._deferred = None if state is None else _Admission(
            state["kind"], state["scores"], state["levels"], state["observed"], state["parents"])

    def _replay_cycle(self) -> dict[str, float]:
        buf = self.buffer
        if self.replay_draws == "episode":
            source = BufferLevelSource(buf)
            idx, levels, ids = source.start(self.num_envs)  # idx: each slot's first level
            batch = self.rollout(levels, ids, source)
            draws = source.num_draws
        else:
            idx, levels = buf.sample_replay_levels(self.num_envs)
            batch = self.rollout(levels, buf.level_ids(idx))
            draws = self.num_envs
        replayed = {"level_buffer/draws": float(draws),
                    "level_buffer/distinct_replayed": float(batch["level_id"].unique().numel())}
        with self._timed("advantages"):
            self.ppo.advantages(batch)
        with self._timed("score"):
            pending = self.regret.submit(batch, rollout_kind="replay")  # overlaps the update
        with self._timed("update"):
            metrics = {f"train/{k}": v for k, v in self.ppo.update(batch, step=True).items()}
        metrics.update(self._episode_metrics(batch))
        with self._timed("score"):
            scores = pending.result()
        metrics.update(self._admit_deferred())  # the previous cycle's levels go in first
        slots = buf.slots_of(scores["level_id"])
        keep = slots >= 0
        buf.update_batch(slots[keep], scores["score"][keep],
                         {k: v[keep] for k, v in self._extras(scores).items()})
        metrics.update({f"colearnability/{k}": v for k, v in buf.end_replay_cycle().items()})
        metrics.update(replayed)
        self.counters.replay_cycles += 1
        if self.spec.editor:
            metrics.update(self._edit(idx, batch, slots[keep], scores["score"][keep]))
        return metrics

    def _edit(self, idx: torch.Tensor, batch: TensorDictBase, scored_slots: torch.Tensor,
              scored: torch.Tensor) -> dict[str, float]:
        buf = self.buffer
        if buf.config.edit_selection == "paper":  # the n smallest regrets among the replayed levels
            parents = select_for_editing(scored_slots, scored, self.num_parents)
        else:  # per env: mean return − clipped value error, attributed to the env's first level
            parents = select_for_editing(idx, reference_edit_statistic(*self._rollout_stats(batch)),
                                         self.num_parents, unique=False)
        if parents.numel() == 0:
            return {}
        k = parents.numel()
        reps = -(-self.num_envs // k)  # env slots per parent
        if buf.config.children == "replace":
            # one child per parent, each evaluated on `reps` env slots, then put in its parent's slot
            children = self.editor.mutate(buf.levels(parents))
            env_child = torch.arange(self.num_envs) // reps
            cbatch = self.rollout(children[env_child], _FRESH_ID_BASE + env_child)
            observed = None
        else:
            # every env slot gets its own child of a parent copy; children compete like new levels
            children = self.editor.mutate(buf.levels(parents.repeat_interleave(reps)[: self.num_envs]))
            observed = buf.observe(self.num_envs)
            cbatch = self.rollout(children, self._fresh_ids())
            children = self._played(children)
        with self._timed("advantages"):
            self.ppo.advantages(cbatch)
        with self._timed("score"):
            ready = self.regret.submit(cbatch, rollout_kind="edit")
        self.counters.edit_cycles += 1
        return self._admit_or_defer(_Admission("edit", ready, children, observed,
                                               parents if buf.config.children == "replace" else None))

    def _admissible(self, levels) -> torch.Tensor:
        """``bool[B]``: which of ``levels`` may enter the buffer (all, unless the buffer's
        ``reject_unsolvable`` keeps the unsolvable ones out); counts the rejected."""
        n = levels.shape[0]
        if not self.buffer.config.reject_unsolvable:
            return torch.ones(n, dtype=torch.bool)
        if not hasattr(levels, "is_solvable"):
            raise TypeError(f"reject_unsolvable needs levels with is_solvable() (MazeLevel); "
                            f"{type(levels).__name__} has none")
        keep = levels.is_solvable().reshape(n).cpu()
        self.counters.unsolvable_rejected += int((~keep).sum())
        return keep

    def _episode_metrics(self, batch: TensorDictBase) -> dict[str, float]:
        """Returns (of ``return_key``), lengths and solved rate of the training batch's complete episodes."""
        ep = find_episodes(batch)
        done = ep.complete
        if not bool(done.any()):
            return {"train/episodes": 0.0}
        returns = ep.sum(batch[self.return_key].squeeze(-1))[done]
        return {"train/episodes": float(done.sum()), "train/episode_return": float(returns.mean()),
                "train/solved_rate": float((returns > self.solved_threshold).float().mean()),
                "train/episode_length": float(ep.length[done].float().mean())}

    @staticmethod
    def _extras(scores: TensorDictBase) -> dict[str, torch.Tensor]:
        """The per-level values the buffer keeps beside the score (MaxMC's best return, CENIE's novelty)."""
        return {k: scores[k] for k in ("max_return", "novelty") if k in scores.keys()}

    def _rollout_stats(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Per env row: mean return of its complete episodes (0 if none) and mean |R − V|
        over the rollout (spec §3.1; the official code's returns are the monitor's, raw)."""
        ep = find_episodes(batch)
        returns = ep.sum(batch[self.return_key].squeeze(-1))
        n = batch.shape[0]
        total = torch.zeros(n).index_add_(0, ep.row, torch.where(ep.complete, returns, 0.0))
        count = torch.zeros(n).index_add_(0, ep.row, ep.complete.float())
        value_error = (batch["value_target"] - batch["state_value"]).abs().squeeze(-1).mean(1)
        return total / count.clamp_min(1), value_error
