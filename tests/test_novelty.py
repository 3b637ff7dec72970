"""CENIE's novelty: the GMM score on hand-checkable points, its coverage window and state,
the sampler's second ranking, and algo=accel_cenie in the loop and the recipe."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("sklearn")

from traced_rl.curriculum import LevelBuffer  # noqa: E402
from traced_rl.curriculum.sampler import TaskPrioritySampler  # noqa: E402
from traced_rl.scoring import RegretScore  # noqa: E402
from traced_rl.scoring.novelty import NoveltyScore  # noqa: E402

from .recipes import run_recipe, run_recipe_here  # noqa: E402
from .test_recipe import TINY  # noqa: E402

LOG_2PI = math.log(2 * math.pi)


def batch_of(states, actions, level_ids, done=None) -> TensorDict:
    """A ``[N, T]`` batch: ``states`` / ``actions`` ``[N, T]`` floats (1-D each), one episode
    per row ending at the last step unless ``done`` says otherwise."""
    states, actions = torch.as_tensor(states, dtype=torch.float32), torch.as_tensor(actions, dtype=torch.float32)
    n, t = states.shape
    if done is None:
        done = torch.zeros(n, t, dtype=torch.bool)
        done[:, -1] = True
    ids = torch.as_tensor(level_ids).reshape(n, 1).expand(n, t)
    return TensorDict({"observation": states[..., None], "action": actions[..., None], "level_id": ids,
                       "next": {"done": done[..., None]}}, batch_size=[n, t])


def square(level: int = 0, reps: int = 4) -> TensorDict:
    """One level visiting the corners (±1, ±1) of the (state, action) plane, ``reps`` times each."""
    s = torch.tensor([-1.0, -1.0, 1.0, 1.0]).repeat(reps)
    a = torch.tensor([-1.0, 1.0, -1.0, 1.0]).repeat(reps)
    return batch_of(s[None], a[None], [level])


def one_gaussian(**kw) -> NoveltyScore:
    return NoveltyScore(state_key="observation", components=1, reg_covar=1e-6, pairs_per_level=1000, **kw)


# ----------------------------------------------------------------------------- the score
def test_no_coverage_no_novelty():
    score = one_gaussian()
    out = score(batch_of([[0.0, 5.0]], [[0.0, 0.0]], [3]))
    assert out["level_id"].tolist() == [3] and out["score"].tolist() == [0.0] and score.fits == 0


def test_novelty_is_the_mean_nll_under_the_fitted_gaussian():
    # the corners (±1, ±1): mean (0, 0), variance 1 per dim, so -log p(x) = log 2π + |x|² / 2
    score = one_gaussian()
    score.observe(square())
    assert score.fits == 1 and score.coverage_pairs == 16
    assert torch.allclose(torch.from_numpy(score.gmm.means_).float(), torch.zeros(1, 2), atol=1e-6)
    # level 7 stays at (0, 0); level 9 goes (2, 0) then (0, 0): mean NLL log 2π + (2 + 0) / 2
    out = score(batch_of([[0.0, 0.0], [2.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]], [7, 9]))
    assert out["level_id"].tolist() == [7, 9]
    assert out["score"].tolist() == pytest.approx([LOG_2PI, LOG_2PI + 1.0], abs=1e-4)


def test_an_episode_that_explores_is_more_novel_than_one_that_revisits():
    score = NoveltyScore(state_key="observation", components=2, pairs_per_level=1000)
    seen = torch.linspace(-1, 1, 32)
    score.observe(batch_of(seen[None], torch.zeros(1, 32), [0]))
    revisit = seen[torch.randperm(32)][:8]
    explore = torch.linspace(3, 6, 8)
    out = score(batch_of(torch.stack([revisit, explore]), torch.zeros(2, 8), [1, 2]))
    revisited, explored = out["score"].tolist()
    assert explored > revisited + 5


def test_only_complete_episodes_are_scored_and_levels_average_their_episodes():
    score = one_gaussian()
    score.observe(square())
    done = torch.tensor([[True, False, True, False]])  # episodes (0), (1, 2), then (3) cut by the batch
    out = score(batch_of([[0.0, 2.0, 0.0, 9.0]], [[0.0] * 4], [5], done=done))
    # episode NLLs: log 2π, log 2π + (4 + 0) / 4; the cut step at 9 counts for nothing
    assert out["num_episodes"].tolist() == [2]
    assert out["score"].item() == pytest.approx(LOG_2PI + 0.5, abs=1e-4)


def test_discrete_actions_are_one_hot_and_checked():
    score = NoveltyScore(state_key="observation", num_actions=3)
    td = batch_of([[0.5, 0.25]], [[0, 2]], [0])
    td["action"] = torch.tensor([[0, 2]])
    pairs = score.pairs(td)
    assert pairs.shape == (1, 2, 4)
    assert pairs[0].tolist() == [[0.5, 1.0, 0.0, 0.0], [0.25, 0.0, 0.0, 1.0]]
    td["action"] = torch.tensor([[0, 3]])
    with pytest.raises(ValueError, match="outside 0..2"):
        score.pairs(td)


def test_the_window_keeps_the_last_levels_and_at_most_pairs_per_level_each():
    score = NoveltyScore(state_key="observation", components=2, window=3, pairs_per_level=5)
    for first in range(0, 8, 2):  # 4 batches of 2 levels x 8 steps
        states = torch.arange(16.0).reshape(2, 8) + 100 * first
        score.observe(batch_of(states, torch.zeros(2, 8), [first, first + 1]))
    assert score.fits == 4 and score.coverage_pairs == 3 * 5
    kept = [p[:, 0] for p in score._coverage]
    # the last three levels (5, 6, 7): each a draw of 5 of its own 8 distinct states
    assert [int(k.min()) // 100 for k in kept] == [4, 6, 6]
    assert all(k.unique().numel() == 5 for k in kept)


def test_training_state_restores_scores_and_the_next_fits():
    def make():
        return NoveltyScore(state_key="observation", components=2, window=4, pairs_per_level=6, seed=3)

    a = make()
    a.observe(batch_of(torch.randn(2, 10), torch.randn(2, 10), [0, 1]))
    b = make()
    b.load_training_state(a.training_state())
    probe = batch_of(torch.randn(3, 5), torch.randn(3, 5), [4, 5, 6])
    assert torch.equal(a.step_nll(probe), b.step_nll(probe))
    more = batch_of(torch.randn(2, 10), torch.randn(2, 10), [2, 3])
    a.observe(more)
    b.observe(more)
    assert torch.equal(a.step_nll(probe), b.step_nll(probe)) and a.fits == b.fits == 2
    with pytest.raises(ValueError, match="another config"):
        NoveltyScore(state_key="observation", components=3).load_training_state(a.training_state())


def test_regret_score_carries_novelty_and_observes_replays_only():
    novelty = one_gaussian()
    regret = RegretScore("value_l1", alpha=0.0, novelty=novelty)
    batch = square(level=4)
    batch["advantage"] = -torch.ones(1, 16, 1)  # value_l1: mean |advantage| = 1
    out = regret(batch, rollout_kind="new")
    assert novelty.fits == 0 and out["novelty"].tolist() == [0.0]  # scored, not observed
    regret(batch, rollout_kind="replay")
    assert novelty.fits == 1
    out = regret(batch, rollout_kind="edit")  # the corners: mean NLL log 2π + 1
    assert out["score"].tolist() == [1.0] and out["novelty"].item() == pytest.approx(LOG_2PI + 1.0, abs=1e-4)
    assert regret.metrics()["novelty/fits"] == 1.0


# ----------------------------------------------------------------------------- the sampler
def _full_sampler(novelty_weight: float, difficulty, novelty, seed: int = 0) -> TaskPrioritySampler:
    s = TaskPrioritySampler(len(difficulty), temperature=1.0, staleness_coef=0.0, beta=0.0,
                            novelty_weight=novelty_weight, generator=torch.Generator().manual_seed(seed))
    s.valid[:] = True
    s.difficulty[:] = torch.tensor(difficulty)
    s.extra("novelty")[:] = torch.tensor(novelty)
    return s


def test_the_two_rankings_mix_as_cenie_says():
    # T = 1: h ∝ 1 / rank. regret ranks (1, 2, 3) -> (6, 3, 2) / 11; novelty ranks (3, 2, 1) -> (2, 3, 6) / 11
    s = _full_sampler(0.5, [3.0, 2.0, 1.0], [1.0, 2.0, 3.0])
    assert s.weights().tolist() == pytest.approx([4 / 11, 3 / 11, 4 / 11], abs=1e-6)
    draws = s.sample(None, 30000)[0]
    freq = torch.bincount(draws, minlength=3).double() / draws.numel()
    assert freq.tolist() == pytest.approx([4 / 11, 3 / 11, 4 / 11], abs=0.01)
    assert _full_sampler(1.0, [3.0, 2.0, 1.0], [1.0, 2.0, 3.0]).weights().tolist() == \
        pytest.approx([2 / 11, 3 / 11, 6 / 11], abs=1e-6)


def test_without_novelty_weight_the_draws_are_those_of_a_plain_sampler():
    plain = TaskPrioritySampler(5, generator=torch.Generator().manual_seed(1))
    mixed = TaskPrioritySampler(5, generator=torch.Generator().manual_seed(1), novelty_weight=0.0)
    for s in (plain, mixed):
        s.valid[:] = True
        s.difficulty[:] = torch.tensor([0.3, 0.1, 0.5, 0.2, 0.4])
        s.extra("novelty")[:] = torch.tensor([9.0, 0.0, 0.0, 0.0, 0.0])
    assert torch.equal(plain.sample(None, 50)[0], mixed.sample(None, 50)[0])


def test_reference_eviction_takes_the_lowest_mixed_probability():
    # full buffer, difficulties (3, 2, 1), novelty (0, 0, 5), ρ = 0, T = 1:
    # ψ = 0: P = (6, 3, 2) / 11 -> victim slot 2;  ψ = 0.5: P = (4.5, 2.5, 4) / 11 -> victim slot 1
    def buffer(weight: float) -> LevelBuffer:
        buf = LevelBuffer(capacity=3, temperature=1.0, staleness_coef=0.0, beta=0.0, novelty_weight=weight,
                          preset="reference", dedup=False, seed=0, level_metrics=None)
        levels = TensorDict({"x": torch.arange(3.0)}, batch_size=[3])
        buf.insert_batch(levels, torch.tensor([3.0, 2.0, 1.0]), {"novelty": torch.tensor([0.0, 0.0, 5.0])})
        return buf

    newcomer = TensorDict({"x": torch.tensor([7.0])}, batch_size=[1])
    score, nov = torch.tensor([2.5]), {"novelty": torch.tensor([1.0])}
    assert buffer(0.0).insert_batch(newcomer, score, nov).tolist() == [2]
    mixed = buffer(0.5)
    assert mixed.insert_batch(newcomer, score, nov).tolist() == [1]
    assert mixed.sampler.extra("novelty").tolist() == [0.0, 1.0, 5.0]
    with pytest.raises(ValueError, match="'novelty' extra"):
        mixed.insert_batch(newcomer, score)
    assert mixed.sampler.difficulty.tolist() == [3.0, 2.5, 1.0]  # the refused batch changed nothing


# ----------------------------------------------------------------------------- the loop and the recipe
def test_accel_cenie_scores_novelty_into_the_buffer():
    from .test_loop import make_loop, run

    loop = make_loop("accel_cenie")
    metrics = run(loop, 10)
    assert loop.counters.replay_cycles > 0 and loop.regret.novelty.fits == loop.counters.replay_cycles
    assert metrics[-1]["novelty/fits"] == loop.counters.replay_cycles
    novelty = loop.buffer.sampler.extra("novelty")[loop.buffer.sampler.valid]
    assert bool((novelty != 0).any())  # levels scored after the first fit
    assert "level_buffer/weighted_novelty" in metrics[-1]


def test_the_loop_refuses_a_cenie_without_novelty():
    from traced_rl.curriculum.loop import UEDLoop

    from .test_loop import make_loop

    loop = make_loop("accel_cenie")
    with pytest.raises(ValueError, match="needs a novelty score"):
        UEDLoop(loop.env, loop.actor, loop.ppo, algo="accel_cenie", generator=loop.generator, editor=loop.editor,
                buffer=loop.buffer, regret=RegretScore("pvl", alpha=0.0), rollout_length=16, num_parents=2)
    with pytest.raises(ValueError, match="does not rank novelty"):
        UEDLoop(loop.env, loop.actor, loop.ppo, algo="accel", generator=loop.generator, editor=loop.editor,
                buffer=loop.buffer, regret=RegretScore("pvl", alpha=0.0), rollout_length=16, num_parents=2)


def test_recipe_accel_cenie_resumes_bit_for_bit(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    run_recipe_here("traced_maze", *TINY, "algo=accel_cenie", "updates=4", f"hydra.run.dir={straight}")
    run_recipe_here("traced_maze", *TINY, "algo=accel_cenie", "updates=2", f"hydra.run.dir={split}")
    run_recipe("traced_maze", "updates=4", f"resume={split}")  # in a new process
    a, b = (torch.load(d / "checkpoint.pt", weights_only=False)["state"] for d in (straight, split))
    assert a["novelty"]["fits"] == b["novelty"]["fits"] > 0
    assert all(torch.equal(a["agent"][k], b["agent"][k]) for k in a["agent"])
    assert torch.equal(a["novelty"]["gmm"]["means_"], b["novelty"]["gmm"]["means_"])
    sa, sb = a["buffer"]["sampler"], b["buffer"]["sampler"]
    assert torch.equal(sa["extras"]["novelty"], sb["extras"]["novelty"]) and bool((sa["extras"]["novelty"] != 0).any())
