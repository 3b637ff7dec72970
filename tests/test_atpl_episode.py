"""Per-episode ATPL training (``train_steps="episode"``) and last-episode level scores
(``level_score="last"``), the official code's rules (spec §1.4 step 5, §2.1), checked
against a plain loop written from the spec and against hand-computed numbers."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from traced_rl.precision import bf16_supported
from traced_rl.scoring import (
    ImageTransitionModel,
    RegretScore,
    TransitionPredictionLoss,
    VectorTransitionModel,
    find_episodes,
    per_level_last,
    per_level_mean,
)

# 3 rows x 8 steps. Segments in row-major order (row, steps, level, complete?):
#   0: row 0, t 0-2, level 0, complete     1: row 0, t 3, level 1, complete, length 1
#   2: row 0, t 4-7, level 2, complete     3: row 1, t 0-4, level 0, complete
#   4: row 1, t 5-7, level 3, cut          5: row 2, t 0-1, level 2, complete
#   6: row 2, t 2-5, level 0, complete     7: row 2, t 6-7, level 1, cut
DONE = [[0, 0, 1, 1, 0, 0, 0, 1], [0, 0, 0, 0, 1, 0, 0, 0], [0, 1, 0, 0, 0, 1, 0, 0]]
LEVEL = [[0, 0, 0, 1, 2, 2, 2, 2], [0, 0, 0, 0, 0, 3, 3, 3], [2, 2, 0, 0, 0, 0, 1, 1]]
TRAINED = [0, 2, 3, 5, 6]  # complete segments with >= 2 steps, in the order they train
TRAINED_WITH_CUT = [0, 2, 3, 4, 5, 6, 7]


def _batch(obs: torch.Tensor, action: torch.Tensor) -> TensorDict:
    return TensorDict({"obs": obs, "action": action, "level_id": torch.tensor(LEVEL),
                       ("next", "done"): torch.tensor(DONE, dtype=torch.bool).unsqueeze(-1)}, [3, 8])


def vector_batch(seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return _batch(torch.randn(3, 8, 3, generator=g), torch.randn(3, 8, 2, generator=g))


def image_batch(seed: int = 0) -> TensorDict:
    # few distinct values, so views repeat inside and across episodes (the encoder's dedup path)
    g = torch.Generator().manual_seed(seed)
    views = torch.randint(0, 3, (4, 5, 5, 3), generator=g, dtype=torch.uint8)
    pick = torch.randint(0, 4, (3, 8), generator=g)
    return _batch(views[pick], torch.randint(0, 7, (3, 8), generator=g))


def reference_loop(model, batch: TensorDict, segments: list[int], loss: str,
                   autocast: torch.dtype | None = None, fused: bool = False) -> tuple[dict[int, float], torch.nn.Module]:
    """The official schedule, written out: for each episode in segment order, score it with
    the current model (the mean per-element loss of its transitions), then one AdamW step
    on that loss. Uses the model's own ``forward`` on one episode at a time."""
    model = copy.deepcopy(model)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-5, fused=True if fused else None)
    ep = find_episodes(batch)
    scores = {}
    for s in segments:
        row, start, length = int(ep.row[s]), int(ep.start[s]), int(ep.length[s])
        obs = model.prepare_obs(batch["obs"][row, start:start + length])
        act = model.prepare_action(batch["action"][row, start:start + length])
        with torch.autocast("cpu", dtype=autocast, enabled=autocast is not None):
            pred = model(obs[None, :-1], act[None, :-1])[0].float()
        err = (pred - obs[1:]).abs() if loss == "l1" else (pred - obs[1:]).square()
        episode_loss = err.mean()
        scores[s] = float(episode_loss.detach())
        opt.zero_grad()
        episode_loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.5)
        opt.step()
    return scores, model


def assert_same_params(a: torch.nn.Module, b: torch.nn.Module, atol: float = 1e-6) -> None:
    for (name, p), q in zip(a.named_parameters(), b.parameters(), strict=True):
        assert torch.allclose(p, q, atol=atol, rtol=0), name


def optimizer_steps(atpl: TransitionPredictionLoss) -> set[int]:
    return {int(s["step"]) for s in atpl.optimizer.state.values()}


@pytest.mark.parametrize("kind", ["vector", "image"])
def test_episode_mode_equals_the_reference_loop(kind):
    torch.manual_seed(0)
    model = VectorTransitionModel(3, 2) if kind == "vector" else ImageTransitionModel()
    b = vector_batch() if kind == "vector" else image_batch()
    expected, trained = reference_loop(model, b, TRAINED, model.loss)
    atpl = TransitionPredictionLoss(copy.deepcopy(model), obs_key="obs", train_steps="episode")
    scores = atpl.episode_scores(b)
    assert scores.shape == (8,)
    for s in range(8):  # the length-1 episode and the cut ones score 0
        assert float(scores[s]) == pytest.approx(expected.get(s, 0.0), abs=1e-6), s
    # later episodes are scored by a trained model: not what the frozen model gives them
    frozen = TransitionPredictionLoss(copy.deepcopy(model), obs_key="obs", train=False).episode_scores(b)
    assert float(scores[0]) == pytest.approx(float(frozen[0]), abs=1e-6)
    assert float(scores[6]) != pytest.approx(float(frozen[6]), abs=1e-7)
    assert_same_params(atpl.model, trained)
    assert optimizer_steps(atpl) == {len(TRAINED)}


@pytest.mark.parametrize("kind", ["vector", "image"])
def test_the_fused_optimizer_is_the_reference_loop_with_fused_adamw(kind):
    """scores.atpl_fused_adamw (issue 41): the same schedule with AdamW's fused kernel, so
    the reference loop with ``fused=True`` is its oracle; it stays near the default's."""
    torch.manual_seed(3)
    model = VectorTransitionModel(3, 2) if kind == "vector" else ImageTransitionModel()
    b = vector_batch(3) if kind == "vector" else image_batch(3)
    expected, trained = reference_loop(model, b, TRAINED, model.loss, fused=True)
    atpl = TransitionPredictionLoss(copy.deepcopy(model), obs_key="obs", train_steps="episode", fused_optimizer=True)
    assert atpl.optimizer.param_groups[0]["fused"] is True
    scores = atpl.episode_scores(b)
    for s in range(8):
        assert float(scores[s]) == pytest.approx(expected.get(s, 0.0), abs=1e-6), s
    assert_same_params(atpl.model, trained)
    plain = TransitionPredictionLoss(copy.deepcopy(model), obs_key="obs", train_steps="episode")
    assert not plain.optimizer.param_groups[0]["fused"]
    assert torch.allclose(plain.episode_scores(b), scores, rtol=1e-4, atol=1e-6)
    # a state saved by either kernel loads into a trainer of the other and keeps the loader's kernel
    atpl.load_training_state(plain.training_state())
    plain.load_training_state(atpl.training_state())
    assert atpl.optimizer.param_groups[0]["fused"] is True and not plain.optimizer.param_groups[0]["fused"]


def test_episode_mode_trains_cut_episodes_in_segment_order_without_scoring_them():
    torch.manual_seed(1)
    model = VectorTransitionModel(3, 2)
    b = vector_batch(1)
    expected, trained = reference_loop(model, b, TRAINED_WITH_CUT, "mse")
    atpl = TransitionPredictionLoss(copy.deepcopy(model), obs_key="obs", train_steps="episode",
                                    train_on_incomplete=True)
    out = atpl(b)
    # per level: the mean over its complete episodes only (level 3 has only a cut one)
    level0 = (expected[0] + expected[3] + expected[6]) / 3
    level2 = (expected[2] + expected[5]) / 2
    got = dict(zip(out["level_id"].tolist(), out["score"].tolist(), strict=True))
    assert got == pytest.approx({0: level0, 1: 0.0, 2: level2}, abs=1e-6)
    assert_same_params(atpl.model, trained)
    assert optimizer_steps(atpl) == {len(TRAINED_WITH_CUT)}


def test_one_step_per_episode_and_none_without_training():
    torch.manual_seed(2)
    b = vector_batch(2)
    atpl = TransitionPredictionLoss(VectorTransitionModel(3, 2), obs_key="obs", train_steps="episode")
    atpl(b, train=False)
    assert optimizer_steps(atpl) == set()  # no state: never stepped
    atpl(b)
    atpl(b)
    assert optimizer_steps(atpl) == {2 * len(TRAINED)}
    assert atpl.last_train_loss is not None
    per_batch = TransitionPredictionLoss(VectorTransitionModel(3, 2), obs_key="obs")
    per_batch(b)
    per_batch(b)
    assert optimizer_steps(per_batch) == {2}


@pytest.mark.skipif(not bf16_supported("cpu"), reason="this CPU has no native bfloat16 (AVX-512 BF16 / AMX)")
def test_episode_mode_with_bfloat16_autocast():
    torch.manual_seed(3)
    model = VectorTransitionModel(3, 2)
    b = vector_batch(3)
    expected, trained = reference_loop(model, b, TRAINED, "mse", autocast=torch.bfloat16)
    atpl = TransitionPredictionLoss(copy.deepcopy(model), obs_key="obs", train_steps="episode",
                                    autocast_dtype=torch.bfloat16)
    scores = atpl.episode_scores(b)
    assert scores.dtype == torch.float32
    for s in TRAINED:
        assert float(scores[s]) == pytest.approx(expected[s], rel=2e-2)
    assert_same_params(atpl.model, trained, atol=1e-4)
    assert optimizer_steps(atpl) == {len(TRAINED)}


def test_episode_mode_thread_and_process_equal_inline():
    torch.manual_seed(4)
    model = ImageTransitionModel()
    batches = [image_batch(10), image_batch(11)]
    modes = {m: TransitionPredictionLoss(copy.deepcopy(model), obs_key="obs", train_steps="episode", background=m)
             for m in (False, "thread", "process")}
    try:
        for b in batches:
            inline = modes[False].episode_scores(b)
            for m in ("thread", "process"):
                assert torch.equal(modes[m].submit_episode_scores(b).result(), inline), m
        inline_state = modes[False].training_state()
        for m in ("thread", "process"):
            state = modes[m].training_state()
            assert all(torch.equal(state["model"][k], v) for k, v in inline_state["model"].items()), m
            assert optimizer_steps(modes[m]) == {2 * len(TRAINED)}, m
    finally:
        for atpl in modes.values():
            atpl.close()


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_episode_mode_on_cuda_matches_cpu():
    torch.manual_seed(5)
    model = ImageTransitionModel()
    cpu = TransitionPredictionLoss(copy.deepcopy(model), obs_key="obs", train_steps="episode")
    gpu = TransitionPredictionLoss(copy.deepcopy(model).cuda(), obs_key="obs", train_steps="episode")
    for seed in (20, 21):
        b = image_batch(seed)
        assert torch.allclose(cpu.episode_scores(b), gpu.episode_scores(b.to("cuda")).cpu(), atol=1e-4)
    assert optimizer_steps(gpu) == {2 * len(TRAINED)}


def test_train_steps_argument_is_validated():
    with pytest.raises(ValueError, match="train_steps must be one of"):
        TransitionPredictionLoss(VectorTransitionModel(3, 2), train_steps="step")
    with pytest.raises(ValueError, match="steps_per_batch applies to train_steps='batch' only"):
        TransitionPredictionLoss(VectorTransitionModel(3, 2), train_steps="episode", steps_per_batch=2)


# ---------------------------------------------------------------------- level_score="last"
def last_batch() -> TensorDict:
    """Level 7: episodes in row 0 (t 0-2), row 1 (t 2-4) and twice in row 2 (t 0-1, t 2-4);
    level 8: row 0 at t 3-4 and row 1 at t 0-1 (earlier in time, later in row-major order);
    level 9 is cut in every row."""
    adv = torch.tensor([[1.0, 3.0, 0.0, 2.0, 2.0, 5.0],
                        [4.0, 2.0, 1.0, 1.0, 1.0, 6.0],
                        [5.0, 1.0, 2.0, 0.0, 0.0, 9.0]])
    done = torch.tensor([[0, 0, 1, 0, 1, 0], [0, 1, 0, 0, 1, 0], [0, 1, 0, 0, 1, 0]], dtype=torch.bool)
    level = torch.tensor([[7, 7, 7, 8, 8, 9], [8, 8, 7, 7, 7, 9], [7, 7, 7, 7, 7, 9]])
    t = torch.arange(6, dtype=torch.float32).expand(3, 6)
    return TensorDict({"advantage": adv.unsqueeze(-1), "level_id": level, ("next", "done"): done.unsqueeze(-1),
                       "observation": torch.stack([t, t], -1), "action": torch.zeros(3, 6, 1)}, [3, 6])


def zero_model() -> VectorTransitionModel:
    model = VectorTransitionModel(2, 1)
    torch.nn.init.zeros_(model.head.weight)
    torch.nn.init.zeros_(model.head.bias)  # predicts 0: ATPL = mean of target^2
    return model


def test_level_score_last_takes_the_last_episode_in_row_major_order():
    atpl = TransitionPredictionLoss(zero_model(), obs_key="observation", train=False)
    out = RegretScore("pvl", atpl, alpha=0.5, level_score="last")(last_batch())
    got = {k: dict(zip(out["level_id"].tolist(), out[k].tolist(), strict=True))
           for k in ("score", "value_score", "atpl", "num_episodes")}
    # level 7's last: row 2, t 2-4: PVL (2+0+0)/3, ATPL targets t=3, 4 -> (9+16)/2
    # level 8's last: row 1, t 0-1: PVL (4+2)/2, ATPL target t=1 -> 1
    assert got["value_score"] == pytest.approx({7: 2 / 3, 8: 3.0})
    assert got["atpl"] == pytest.approx({7: 12.5, 8: 1.0})
    assert got["score"] == pytest.approx({7: 2 / 3 + 0.5 * 12.5, 8: 3.0 + 0.5 * 1.0})
    assert got["num_episodes"] == {7: 4, 8: 2}
    summed = RegretScore("pvl", atpl, alpha=0.5, reduction="episode_sum", level_score="last")(last_batch())
    assert summed["score"].tolist() == pytest.approx([3 * (2 / 3 + 6.25), 2 * 3.5])
    mean = RegretScore("pvl", atpl, alpha=0.0)(last_batch())  # the paper's rule, for contrast
    assert mean["score"].tolist() == pytest.approx([(4 / 3 + 1.0 + 3.0 + 2 / 3) / 4, (2.0 + 3.0) / 2])


def test_per_level_last_keeps_maxima_and_counts():
    level = torch.tensor([5, 6, 5, 5, 6])
    value = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    best = torch.tensor([0.9, 0.1, 0.2, 0.3, 0.4])
    mask = torch.tensor([True, True, True, False, True])  # segment 3 is cut
    out = per_level_last(level, value, mask, extra={"m": (value, "mean"), "best": (best, "amax")})
    assert out["level_id"].tolist() == [5, 6]
    assert out["score"].tolist() == [3.0, 5.0] and out["m"].tolist() == [3.0, 5.0]
    assert out["best"].tolist() == pytest.approx([0.9, 0.4])
    assert out["num_episodes"].tolist() == [2, 2]
    assert per_level_mean(level, value, mask)["score"].tolist() == [2.0, 3.5]
    empty = per_level_last(level, value, torch.zeros(5, dtype=torch.bool))
    assert empty.shape == (0,)


def test_level_score_argument_is_validated():
    with pytest.raises(ValueError, match="level_score must be one of"):
        RegretScore("pvl", alpha=0.0, level_score="first")


def test_bfloat16_is_refused_where_the_cpu_cannot_run_it(monkeypatch):
    import traced_rl.precision as precision
    monkeypatch.setattr(precision.torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)
    with pytest.raises(ValueError, match="TransitionPredictionLoss: bfloat16 was asked for, but this CPU has neither"):
        TransitionPredictionLoss(VectorTransitionModel(3, 2), obs_key="obs", autocast_dtype=torch.bfloat16)
    with pytest.raises(ValueError, match="autocast dtype must be torch.bfloat16 or None"):
        TransitionPredictionLoss(VectorTransitionModel(3, 2), obs_key="obs", autocast_dtype=torch.float16)
    TransitionPredictionLoss(VectorTransitionModel(3, 2), obs_key="obs")  # float32 always works
