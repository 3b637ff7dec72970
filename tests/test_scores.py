"""Regret scores on tiny hand-built batches with known answers (minimax-style)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from traced_rl.scoring import (
    SCORES,
    MaxMC,
    PolicyEntropy,
    PositiveValueLoss,
    RegretScore,
    TransitionPredictionLoss,
    ValueL1,
    VectorTransitionModel,
    find_episodes,
    make_score,
)


def batch(advantage, done, level_id, *, truncated=None, **more) -> TensorDict:
    """A [N, T] batch from nested lists; ``done`` marks the last step of each episode."""
    adv = torch.tensor(advantage, dtype=torch.float32)
    n, t = adv.shape
    done = torch.tensor(done, dtype=torch.bool)
    trunc = torch.zeros_like(done) if truncated is None else torch.tensor(truncated, dtype=torch.bool)
    td = TensorDict(
        {
            "advantage": adv.unsqueeze(-1),
            "level_id": torch.tensor(level_id, dtype=torch.int64),
            ("next", "done"): done.unsqueeze(-1),
            ("next", "terminated"): (done & ~trunc).unsqueeze(-1),
            ("next", "truncated"): trunc.unsqueeze(-1),
        },
        batch_size=[n, t],
    )
    for key, value in more.items():
        td[key] = torch.as_tensor(value, dtype=torch.float32).reshape(n, t, -1).squeeze(-1).unsqueeze(-1) \
            if key != "logits" else torch.as_tensor(value, dtype=torch.float32)
    return td


def as_dict(out: TensorDict, key: str = "score") -> dict[int, float]:
    return {int(i): float(v) for i, v in zip(out["level_id"], out[key], strict=True)}


# ---------------------------------------------------------------------- episodes
def test_episode_segmentation_and_completeness():
    b = batch([[0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0]],
              [[0, 0, 1, 0, 0, 1, 0], [0, 0, 0, 0, 0, 0, 0]],
              [[1, 1, 1, 2, 2, 2, 3], [4, 4, 4, 4, 4, 4, 4]])
    ep = find_episodes(b)
    assert ep.segment.tolist() == [[0, 0, 0, 1, 1, 1, 2], [3, 3, 3, 3, 3, 3, 3]]
    assert ep.length.tolist() == [3, 3, 1, 7]
    assert ep.complete.tolist() == [True, True, False, False]  # cut at the rollout's end
    assert ep.level_id.tolist() == [1, 2, 3, 4]
    assert ep.position[0].tolist() == [0, 1, 2, 0, 1, 2, 0]
    assert ep.row.tolist() == [0, 0, 0, 1] and ep.start.tolist() == [0, 3, 6, 0]


def test_is_init_marks_a_row_that_continues_an_earlier_episode():
    b = batch([[0, 0, 0, 0]], [[0, 1, 0, 1]], [[7, 7, 7, 7]])
    b["is_init"] = torch.tensor([[False, False, True, False]]).unsqueeze(-1)
    ep = find_episodes(b)
    # the first segment began before the batch: it ends here but is not complete
    assert ep.complete.tolist() == [False, True]


# ---------------------------------------------------------------------- value scores
PVL_BATCH = dict(
    advantage=[[0.5, -1.0, 2.0, 1.0, -0.5, 3.0, 7.0], [1.0, 1.0, -2.0, -2.0, 4.0, 0.0, 0.0]],
    done=[[0, 0, 1, 0, 0, 1, 0], [0, 1, 0, 1, 0, 0, 1]],
    level_id=[[3, 3, 3, 4, 4, 4, 5], [3, 3, 6, 6, 4, 4, 4]],
)


def test_pvl_hand_computed_several_levels_and_rows():
    out = PositiveValueLoss()(batch(**PVL_BATCH))
    # episodes: L3 (0.5+0+2)/3, L4 (1+0+3)/3, L5 cut (no score), L3 (1+1)/2, L6 (0+0)/2, L4 (4+0+0)/3
    expected = {3: (2.5 / 3 + 1.0) / 2, 4: (4 / 3 + 4 / 3) / 2, 6: 0.0}
    assert as_dict(out) == pytest.approx(expected)
    assert as_dict(out, "num_episodes") == {3: 2, 4: 2, 6: 1}
    assert 5 not in as_dict(out)
    assert out["level_id"].tolist() == sorted(out["level_id"].tolist())


def test_value_l1_hand_computed():
    out = ValueL1()(batch(**PVL_BATCH))
    expected = {3: (3.5 / 3 + 1.0) / 2, 4: (4.5 / 3 + 4 / 3) / 2, 6: 2.0}
    assert as_dict(out) == pytest.approx(expected)


def test_truncated_episode_counts_as_complete():
    b = batch([[1.0, -1.0, 3.0]], [[0, 0, 1]], [[2, 2, 2]], truncated=[[0, 0, 1]])
    assert as_dict(PositiveValueLoss()(b)) == pytest.approx({2: 4.0 / 3})


def test_rollout_without_a_completed_episode_scores_nothing():
    out = PositiveValueLoss()(batch([[1.0, 2.0, 3.0]], [[0, 0, 0]], [[9, 9, 9]]))
    assert out.shape == (0,) and out["score"].numel() == 0


def test_maxmc_hand_computed_with_and_without_prior():
    rewards = [[0.0, 0.0, 0.8, 0.0, 0.5], [0.0, 0.0, 0.0, 0.0, 0.0]]
    values = [[0.2, 0.3, 0.9, 0.1, 0.1], [0.4, 0.4, 0.4, 0.4, 0.4]]
    b = batch([[0.0] * 5] * 2, [[0, 0, 1, 0, 1], [0, 0, 0, 0, 1]], [[1, 1, 1, 1, 1], [2, 2, 2, 2, 2]])
    b["next", "reward"] = torch.tensor(rewards).unsqueeze(-1)
    b["state_value"] = torch.tensor(values).unsqueeze(-1)
    out = MaxMC()(b)
    # level 1: returns 0.8 and 0.5 -> G* = 0.8; episodes (0.6+0.5+0)/3 and (0.7+0.7)/2
    # level 2: G* = 0 -> max(0 - 0.4, 0) = 0
    assert as_dict(out) == pytest.approx({1: ((1.1 / 3) + 0.7) / 2, 2: 0.0})
    assert as_dict(out, "max_return") == pytest.approx({1: 0.8, 2: 0.0})
    b["max_return"] = torch.tensor([[1.0] * 5, [0.0] * 5]).unsqueeze(-1)  # the buffer's record
    out = MaxMC()(b)
    assert as_dict(out) == pytest.approx({1: ((0.8 + 0.7 + 0.1) / 3 + 0.9) / 2, 2: 0.0})
    assert as_dict(out, "max_return") == pytest.approx({1: 1.0, 2: 0.0})


def test_policy_entropy_from_logits_and_from_entropy_key():
    b = batch([[0.0, 0.0]], [[0, 1]], [[4, 4]])
    b["logits"] = torch.zeros(1, 2, 7)  # uniform over 7 actions
    assert as_dict(PolicyEntropy()(b)) == pytest.approx({4: math.log(7)})
    b["entropy"] = torch.tensor([[0.5, 1.5]]).unsqueeze(-1)
    assert as_dict(PolicyEntropy()(b)) == pytest.approx({4: 1.0})


def test_registry():
    assert set(SCORES) == {"pvl", "maxmc", "value_l1", "entropy"}
    assert isinstance(make_score("pvl"), PositiveValueLoss)
    assert make_score("pvl", advantage_key="adv").advantage_key == "adv"
    with pytest.raises(ValueError, match="unknown score 'regret'"):
        make_score("regret")


@pytest.mark.parametrize(
    "edit,error,match",
    [
        (lambda b: b.set("advantage", b["advantage"].index_fill(1, torch.tensor([1]), float("nan"))),
         ValueError, "'advantage' has NaN"),
        (lambda b: b.set("advantage", torch.ones(2, 7, 2)), ValueError, "must have shape"),
        (lambda b: b.exclude("advantage"), KeyError, "no 'advantage' entry"),
        (lambda b: b.exclude("level_id"), KeyError, "no 'level_id' entry"),
        (lambda b: b[0], ValueError, r"need a \[N, T\] batch"),
        (lambda b: b.set("advantage", torch.ones(2, 7, 1, dtype=torch.int64)), ValueError, "floating"),
    ],
)
def test_bad_inputs_raise_clear_errors(edit, error, match):
    with pytest.raises(error, match=match):
        PositiveValueLoss()(edit(batch(**PVL_BATCH)))


# ---------------------------------------------------------------------- ATPL
def zero_vector_model(obs_dim: int = 2, action_dim: int = 1) -> VectorTransitionModel:
    """A model that always predicts 0 (zeroed output layer)."""
    model = VectorTransitionModel(obs_dim, action_dim)
    torch.nn.init.zeros_(model.head.weight)
    torch.nn.init.zeros_(model.head.bias)
    return model


def vector_batch(observation, done, level_id) -> TensorDict:
    obs = torch.tensor(observation, dtype=torch.float32)
    n, t = obs.shape[:2]
    td = batch([[0.0] * t] * n, done, level_id)
    td["observation"] = obs
    td["action"] = torch.zeros(n, t, 1)
    return td


def test_atpl_hand_computed_mse_excludes_terminal_and_cut_transitions():
    obs = [[[1, 2], [3, 4], [5, 6], [7, 8], [9, 9]]]
    b = vector_batch(obs, [[0, 0, 1, 0, 0]], [[0, 0, 0, 1, 1]])
    atpl = TransitionPredictionLoss(zero_vector_model(), obs_key="observation", train=False)
    out = atpl(b)
    # episode 0: targets s1 = (3, 4) -> 12.5, s2 = (5, 6) -> 30.5; s2 -> s3 (the next
    # episode's first obs) is not a transition of this episode; episode 1 is cut: no score
    assert as_dict(out) == pytest.approx({0: (12.5 + 30.5) / 2})
    assert as_dict(out, "num_episodes") == {0: 1}


def test_atpl_short_episode_scores_zero():
    b = vector_batch([[[1, 1], [2, 2], [3, 3]]], [[1, 0, 1]], [[5, 6, 6]])
    atpl = TransitionPredictionLoss(zero_vector_model(), obs_key="observation", train=False)
    assert as_dict(atpl(b)) == pytest.approx({5: 0.0, 6: 9.0})


def test_atpl_l1_for_images_with_a_constant_model():
    from traced_rl.scoring import ImageTransitionModel

    model = ImageTransitionModel()
    last = model.decoder[-2]  # the final ConvTranspose2d
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)  # sigmoid(0) = 0.5 everywhere
    image = torch.zeros(1, 3, 5, 5, 3, dtype=torch.uint8)
    image[0, 1] = 2  # target obs/10 = 0.2 -> |0.5 - 0.2| = 0.3
    image[0, 2] = 10  # target 1.0 -> 0.5
    b = batch([[0.0, 0.0, 0.0]], [[0, 0, 1]], [[1, 1, 1]])
    b["image"] = image
    b["action"] = torch.tensor([[2, 0, 1]])
    out = TransitionPredictionLoss(model, train=False)(b)
    assert as_dict(out) == pytest.approx({1: (0.3 + 0.5) / 2})


def test_atpl_of_an_episode_does_not_depend_on_its_batch_mates():
    torch.manual_seed(0)
    model = VectorTransitionModel(3, 2)
    atpl = TransitionPredictionLoss(model, obs_key="observation", train=False)
    g = torch.Generator().manual_seed(1)
    alone = TensorDict({"observation": torch.randn(1, 6, 3, generator=g), "action": torch.randn(1, 6, 2, generator=g),
                        "level_id": torch.zeros(1, 6, dtype=torch.int64),
                        ("next", "done"): torch.tensor([[0, 0, 0, 0, 0, 1]]).bool().unsqueeze(-1)}, [1, 6])
    # the same episode padded with episodes of other lengths around it, in another row
    other = TensorDict({"observation": torch.randn(2, 9, 3, generator=g), "action": torch.randn(2, 9, 2, generator=g),
                        "level_id": torch.tensor([[1] * 9, [2, 2, 2, 0, 0, 0, 0, 0, 0]]),
                        ("next", "done"): torch.tensor([[0, 1, 0, 0, 0, 0, 0, 0, 1],
                                                        [0, 0, 1, 0, 0, 0, 0, 0, 1]]).bool().unsqueeze(-1)}, [2, 9])
    other["observation"][1, 3:] = alone["observation"][0]
    other["action"][1, 3:] = alone["action"][0]
    a, b = as_dict(atpl(alone)), as_dict(atpl(other))
    assert b[0] == pytest.approx(a[0], rel=1e-5, abs=1e-6)
    assert set(b) == {0, 1, 2}


def _maze_rollout(num_envs: int = 4, steps: int = 64) -> TensorDict:
    from traced_rl.envs.maze import ClutterGenerator, MazeEnv

    env = MazeEnv(num_envs, 9, max_steps=20, seed=0)
    env.reset(levels=ClutterGenerator(9, max_walls=10, seed=0).sample(num_envs))
    torch.manual_seed(0)
    return env.rollout(steps, break_when_any_done=False, tensordict=env.reset())


def test_atpl_scores_before_training_and_the_loss_falls():
    from traced_rl.scoring import ImageTransitionModel

    ro = _maze_rollout()
    torch.manual_seed(0)
    atpl = TransitionPredictionLoss(ImageTransitionModel(), lr=1e-3)
    frozen = as_dict(atpl(ro, train=False))
    first = as_dict(atpl(ro, train=True))
    assert first == pytest.approx(frozen)  # the score is the pre-update loss
    second = as_dict(atpl(ro, train=False))
    assert second != pytest.approx(frozen)
    for _ in range(40):
        atpl(ro)
    final = as_dict(atpl(ro, train=False))
    assert sum(final.values()) < 0.6 * sum(frozen.values())


def test_background_training_gives_identical_results():
    from traced_rl.scoring import ImageTransitionModel

    ro = _maze_rollout()
    torch.manual_seed(3)
    inline = TransitionPredictionLoss(ImageTransitionModel())
    torch.manual_seed(3)
    background = TransitionPredictionLoss(ImageTransitionModel(), background=True)
    for _ in range(3):
        a, b = inline(ro), background.submit(ro).result()
        assert torch.equal(a["score"], b["score"])
    background.wait()
    assert all(torch.equal(p, q) for p, q in zip(inline.model.parameters(), background.model.parameters(),
                                                  strict=True))
    assert background.state_dict().keys() == inline.state_dict().keys()


def test_atpl_bad_inputs():
    atpl = TransitionPredictionLoss(zero_vector_model(), obs_key="observation")
    b = vector_batch([[[1, 2], [3, 4]]], [[0, 1]], [[0, 0]])
    with pytest.raises(KeyError, match="ATPL needs 'image'"):
        TransitionPredictionLoss(zero_vector_model())(b)
    bad = b.clone()
    bad["observation"][0, 1, 0] = float("nan")
    with pytest.raises(ValueError, match="'observation' has NaN"):
        atpl(bad)
    with pytest.raises(ValueError, match=r"state observations must be \[..., 2\]"):
        atpl(b.set("observation", torch.ones(1, 2, 3)))
    with pytest.raises(ValueError, match="loss must be"):
        TransitionPredictionLoss(zero_vector_model(), loss="huber")


# ---------------------------------------------------------------------- RegretScore
def test_regret_score_is_value_plus_alpha_atpl_per_episode():
    obs = [[[1, 2], [3, 4], [5, 6], [0, 1], [1, 0]]]
    b = vector_batch(obs, [[0, 0, 1, 0, 1]], [[0, 0, 0, 1, 1]])
    b["advantage"] = torch.tensor([[1.0, -1.0, 2.0, 0.5, 0.5]]).unsqueeze(-1)
    atpl = TransitionPredictionLoss(zero_vector_model(), obs_key="observation", train=False)
    out = RegretScore("pvl", atpl, alpha=0.5)(b)
    # level 0: PVL 1, ATPL 21.5; level 1: PVL 0.5, ATPL (1 + 0) / 2 = 0.5
    assert as_dict(out) == pytest.approx({0: 1.0 + 0.5 * 21.5, 1: 0.5 + 0.5 * 0.5})
    assert as_dict(out, "value_score") == pytest.approx({0: 1.0, 1: 0.5})
    assert as_dict(out, "atpl") == pytest.approx({0: 21.5, 1: 0.5})
    summed = RegretScore("pvl", atpl, alpha=0.5, reduction="episode_sum")(b)
    assert as_dict(summed) == pytest.approx({0: 3 * (1.0 + 0.5 * 21.5), 1: 2 * (0.5 + 0.5 * 0.5)})


def test_alpha_zero_never_calls_the_transition_model():
    class Exploding(TransitionPredictionLoss):
        def submit_episode_scores(self, *args, **kwargs):
            raise AssertionError("transition model called with alpha=0")

    b = batch(**PVL_BATCH)
    out = RegretScore("pvl", Exploding(zero_vector_model(), obs_key="observation"), alpha=0.0)(b)
    assert as_dict(out) == pytest.approx(as_dict(PositiveValueLoss()(b)))
    assert (out["atpl"] == 0).all()
    assert as_dict(RegretScore("pvl", alpha=0.0)(b)) == as_dict(out)


def test_rollout_kind_decides_whether_the_model_trains():
    b = vector_batch([[[1, 2], [3, 4], [5, 6]]], [[0, 0, 1]], [[0, 0, 0]])
    torch.manual_seed(0)
    atpl = TransitionPredictionLoss(VectorTransitionModel(2, 1), obs_key="observation")
    score = RegretScore(PositiveValueLoss(), atpl, alpha=1.0, train_transition_on=("replay",))
    before = [p.clone() for p in atpl.model.parameters()]
    score(b, rollout_kind="new")
    assert all(torch.equal(p, q) for p, q in zip(before, atpl.model.parameters(), strict=True))
    score(b, rollout_kind="replay")
    assert not all(torch.equal(p, q) for p, q in zip(before, atpl.model.parameters(), strict=True))


def test_regret_score_bad_config():
    with pytest.raises(ValueError, match="needs a transition model"):
        RegretScore("pvl", None, alpha=1.0)
    with pytest.raises(ValueError, match="reduction must be one of"):
        RegretScore("pvl", alpha=0.0, reduction="sum")
    with pytest.raises(ValueError, match="unknown rollout kinds"):
        RegretScore("pvl", alpha=0.0, train_transition_on=("warmup",))
    with pytest.raises(ValueError, match="rollout_kind must be one of"):
        RegretScore("pvl", alpha=0.0)(batch(**PVL_BATCH), rollout_kind="eval")


def test_process_worker_gives_identical_results_and_checkpoints():
    from traced_rl.scoring import ImageTransitionModel

    ro = _maze_rollout()
    torch.manual_seed(5)
    inline = TransitionPredictionLoss(ImageTransitionModel())
    torch.manual_seed(5)
    remote = TransitionPredictionLoss(ImageTransitionModel(), background="process")
    try:
        for _ in range(2):
            a, b = inline(ro), remote(ro)
            assert torch.equal(a["score"], b["score"])
        state = remote.training_state()  # waits for the child's training, refreshes .model
        assert all(torch.equal(p, q) for p, q in zip(inline.model.parameters(), remote.model.parameters(),
                                                      strict=True))
        # restoring an earlier state in the child changes what it scores next
        fresh = TransitionPredictionLoss(ImageTransitionModel())
        remote.load_training_state(fresh.training_state())
        assert torch.equal(remote(ro, train=False)["score"], fresh(ro, train=False)["score"])
        remote.load_training_state(state)
        assert torch.equal(remote(ro, train=False)["score"], inline(ro, train=False)["score"])
    finally:
        remote.close()


def test_background_mode_is_validated():
    with pytest.raises(ValueError, match="background must be"):
        TransitionPredictionLoss(zero_vector_model(), background="gpu")


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_atpl_and_regret_on_cuda_match_cpu():
    from traced_rl.scoring import ImageTransitionModel

    ro = _maze_rollout()
    ro["advantage"] = torch.randn(*ro.shape, 1, generator=torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    cpu = RegretScore("pvl", TransitionPredictionLoss(ImageTransitionModel()), alpha=1.0)
    torch.manual_seed(0)
    gpu = RegretScore("pvl", TransitionPredictionLoss(ImageTransitionModel().cuda()), alpha=1.0)
    for _ in range(2):
        a, b = cpu(ro), gpu(ro.to("cuda"))
        assert torch.allclose(a["score"], b["score"].cpu(), atol=1e-4)
        assert torch.equal(a["level_id"], b["level_id"].cpu())
