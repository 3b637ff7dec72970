"""The UED loop: each algorithm does what it says (tiny sizes: 4 envs, T = 16)."""

from __future__ import annotations

import math

import pytest
import torch
from torchrl.envs import Compose, InitTracker, TransformedEnv

from traced_rl.agents import MazeAgentConfig, make_maze_agent
from traced_rl.agents.ppo import PPO, PPOConfig
from traced_rl.curriculum import LevelBuffer
from traced_rl.curriculum.learnability import LearnabilityPool
from traced_rl.curriculum.loop import ALGORITHMS, UEDLoop
from traced_rl.envs.maze import (
    NUM_ACTIONS,
    ClutterGenerator,
    EmptyRoomGenerator,
    MazeEditor,
    MazeEnv,
    MazeLevel,
)
from traced_rl.scoring import ImageTransitionModel, RegretScore, TransitionPredictionLoss
from traced_rl.scoring.novelty import NoveltyScore


def make_loop(algo: str, preset: str = "paper", seed: int = 0, capacity: int = 8, *, reject_unsolvable: bool = False,
              generator=None, editor=None) -> UEDLoop:
    torch.manual_seed(seed)
    spec = ALGORITHMS[algo]
    agent = make_maze_agent(MazeAgentConfig(hidden_size=32, heads=(16,)))
    env = TransformedEnv(MazeEnv(4, 9, max_steps=12, seed=seed), Compose(InitTracker(), agent.primer()))
    gen = ClutterGenerator(9, max_walls=10, seed=seed + 1) if spec.generator == "clutter" \
        else EmptyRoomGenerator(9, seed=seed + 1)
    gen = gen if generator is None else generator
    buf = LevelBuffer(capacity=capacity, beta=spec.beta, novelty_weight=0.5 if spec.novelty else 0.0, preset=preset,
                      reject_unsolvable=reject_unsolvable, seed=seed + 2) if spec.buffer else None
    if spec.editor and editor is None:
        editor = MazeEditor(seed=seed + 3)
    atpl = TransitionPredictionLoss(ImageTransitionModel()) if spec.alpha else None
    novelty = NoveltyScore(num_actions=NUM_ACTIONS, components=2, pairs_per_level=16) if spec.novelty else None
    teacher = None
    if spec.teacher == "learnability":  # every level half-solved: learnability 1/4, the first 4 kept
        teacher = LearnabilityPool(gen, lambda lv, s: (torch.full((lv.shape[0],), 0.5), 7), pool=8, keep=4,
                                   interval=3, seed=seed + 4)
    return UEDLoop(env, agent.actor, PPO(agent.actor, agent.critic, PPOConfig(epochs=1)), algo=algo,
                   generator=gen, editor=editor, buffer=buf,
                   regret=RegretScore("pvl", atpl, alpha=spec.alpha, novelty=novelty), rollout_length=16,
                   num_parents=2, teacher=teacher)


def run(loop: UEDLoop, cycles: int = 8) -> list[dict]:
    return [loop.cycle() for _ in range(cycles)]


def test_dr_trains_on_every_batch_and_has_no_buffer():
    loop = make_loop("dr")
    metrics = run(loop)
    assert loop.buffer is None and loop.ppo.num_updates == 8
    assert not any(k.startswith("level_buffer/") for k in metrics[-1])
    assert metrics[-1]["loop/env_steps"] == 8 * 4 * 16


@pytest.mark.parametrize("algo", ["plr", "accel", "accel_atpl", "traced_no_atpl", "traced", "accel_cenie"])
def test_no_gradient_step_on_new_level_cycles(algo):
    loop = make_loop(algo)
    run(loop)
    c = loop.counters
    assert c.new_cycles > 0 and c.replay_cycles > 0
    assert loop.ppo.num_updates == c.replay_cycles  # PLR⊥: only replay cycles step the optimizer
    assert loop.buffer.counters["inserted"] > 0 and len(loop.buffer) > 0


def test_plr_never_edits_and_accel_edits():
    plr, accel = make_loop("plr"), make_loop("accel")
    run(plr)
    run(accel)
    assert plr.counters.edit_cycles == 0 and plr.buffer.counters["replaced"] == 0
    assert accel.counters.edit_cycles == accel.counters.replay_cycles > 0
    assert accel.buffer.counters["replaced"] > 0  # paper preset: children replace parents
    # edits add walls to the empty rooms ACCEL starts from
    assert float(accel.buffer.sampler.extras["num_blocks"].max()) > 0


def test_traced_has_nonzero_colearnability_and_trains_the_transition_model():
    loop = make_loop("traced", capacity=64)  # room for levels that keep their CL
    metrics = run(loop, 10)
    cl = [m["colearnability/cl"] for m in metrics if "colearnability/cl" in m]
    assert cl and any(v != 0 for v in cl)
    assert loop.regret.transition.last_train_loss is not None
    # CL reaches the buffer's levels (children later replace some parents, resetting theirs)
    assert any(m["level_buffer/co_learnability_mean"] != 0 for m in metrics)


def test_reference_preset_children_compete_and_selection_uses_env_statistics():
    loop = make_loop("accel", preset="reference")
    run(loop, 10)
    assert loop.buffer.counters["replaced"] == 0  # children go through insert_batch
    assert loop.counters.edit_cycles > 0


def test_mismatched_algorithm_and_components_fail_fast():
    loop = make_loop("traced")
    with pytest.raises(ValueError, match="unknown algo 'ppo'"):
        UEDLoop(loop.env, loop.actor, loop.ppo, algo="ppo", generator=loop.generator, regret=loop.regret)
    with pytest.raises(ValueError, match="alpha"):
        UEDLoop(loop.env, loop.actor, loop.ppo, algo="traced", generator=loop.generator, editor=loop.editor,
                buffer=loop.buffer, regret=RegretScore("pvl", alpha=0.0))


def test_rollouts_sample_the_policy_rather_than_take_its_mode():
    # TorchRL actors default to the mode; the loop must explore
    loop = make_loop("dr")
    batch = loop.rollout(loop.generator.sample(4), loop._fresh_ids())
    greedy = (batch["action"] == batch["logits"].argmax(-1)).float().mean()
    assert greedy < 0.5  # near-uniform initial policy over 7 actions: about 1/7 agree


def test_replay_cycles_report_ppo_statistics_episode_returns_and_phase_times():
    loop = make_loop("accel")
    metrics = [m for m in run(loop, 10) if "train/loss_objective" in m]
    assert metrics
    m = metrics[-1]
    for key in ("train/loss_critic", "train/kl_approx", "train/clip_fraction", "train/explained_variance",
                "train/grad_norm", "train/episodes", "time/rollout_s", "time/update_s", "time/score_s",
                "time/advantages_s", "level_buffer/inserted", "level_buffer/replaced",
                "level_buffer/weighted_num_blocks", "level_buffer/weighted_shortest_path_length"):
        assert key in m, key
    assert 0 <= m["train/clip_fraction"] <= 1 and m["time/update_s"] > 0
    # the discrete student's action entropy and I(S;A) over the batch's states, in nats
    assert 0 < m["train/action_entropy"] <= math.log(7) and 0 <= m["train/action_information"] <= math.log(7)
    if m["train/episodes"]:
        assert 0 <= m["train/solved_rate"] <= 1 and 1 <= m["train/episode_length"] <= 12


def test_explained_variance_by_hand():
    from traced_rl.agents.ppo import explained_variance

    target = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(target, target) == 1.0
    assert explained_variance(torch.full((4,), 2.5), target) == pytest.approx(0.0)
    # residual [1, 0, 1, 0] - var 1/3 over var(target) 5/3
    assert explained_variance(target - torch.tensor([1.0, 0.0, 1.0, 0.0]), target) == pytest.approx(0.8)


def test_action_information_by_hand():
    from traced_rl.agents.ppo import action_information

    blind = torch.tensor([[0.25, 0.75]]).expand(2, 3, 2)  # [..., A]: the same in every state
    entropy, information = action_information(blind)
    assert entropy == pytest.approx(-(0.25 * math.log(0.25) + 0.75 * math.log(0.75))) and information == 0.0
    # [1, 0] and [0.5, 0.5]: mean entropy ln2 / 2; the mix [0.75, 0.25] has entropy 0.5623
    entropy, information = action_information(torch.tensor([[1.0, 0.0], [0.5, 0.5]]))
    assert entropy == pytest.approx(math.log(2) / 2)
    assert information == pytest.approx(-(0.75 * math.log(0.75) + 0.25 * math.log(0.25)) - math.log(2) / 2)
    assert action_information(torch.eye(4)) == (0.0, pytest.approx(math.log(4)))  # the state decides


def _walled_in(n: int, size: int = 9) -> MazeLevel:
    """Empty rooms whose far-corner goal has both open neighbours walled: unsolvable."""
    levels = MazeLevel.empty(size, batch_size=(n,))
    levels.walls[:, size - 2, size - 3] = True
    levels.walls[:, size - 3, size - 2] = True
    return levels


class _OddRowsWalledIn:
    """New levels: empty rooms (solvable) in even rows, walled-in goals in odd rows."""

    def sample(self, n: int) -> MazeLevel:
        levels = MazeLevel.empty(9, batch_size=(n,))
        levels.walls[1::2] = _walled_in(n).walls[1::2]
        return levels


class _WallInEditor:
    """Every child is unsolvable."""

    def mutate(self, levels: MazeLevel) -> MazeLevel:
        return _walled_in(levels.shape[0])


@pytest.mark.parametrize("reject", [False, True])
def test_reject_unsolvable_keeps_unsolvable_new_levels_out_of_the_buffer(reject):
    loop = make_loop("plr", capacity=64, reject_unsolvable=reject, generator=_OddRowsWalledIn())
    metrics = [m for m in run(loop, 4) if "teacher/new_levels" in m]
    buf = loop.buffer
    solvable = buf.sampler.extras["solvable"][buf.sampler.valid].bool()
    assert len(metrics) == loop.counters.new_cycles == 4  # capacity 64: never warm enough to replay
    if reject:  # rows 1 and 3 of the 4 are walled in: played and scored, not admitted
        assert bool(solvable.all()) and len(buf) == 2 * 4
        assert [m["teacher/unsolvable_rejected"] for m in metrics] == [2.0] * 4
        assert loop.counters.unsolvable_rejected == 8
    else:
        assert int((~solvable).sum()) == 8 and len(buf) == 16
        assert loop.counters.unsolvable_rejected == 0
    assert all(m["teacher/new_levels"] == 4 for m in metrics)


@pytest.mark.parametrize("preset", ["paper", "reference"])
def test_reject_unsolvable_leaves_the_parents_when_every_child_is_unsolvable(preset):
    loop = make_loop("accel", preset=preset, capacity=8, reject_unsolvable=True, editor=_WallInEditor())
    edits = [m for m in run(loop, 12) if "teacher/children" in m]
    buf = loop.buffer
    assert edits and loop.counters.edit_cycles == len(edits)
    for m in edits:  # every child played and scored, none placed
        assert m["teacher/children"] > 0 and m["teacher/unsolvable_rejected"] == m["teacher/children"]
        assert m["teacher/children_placed"] == 0 and m["level_buffer/children_admitted"] == 0
    assert buf.counters["replaced"] == 0
    blocks = buf.sampler.extras["num_blocks"][buf.sampler.valid]
    assert float(blocks.max()) == 0  # only the generator's empty rooms
    assert loop.counters.unsolvable_rejected == sum(m["teacher/children"] for m in edits)


def test_reject_unsolvable_must_be_a_bool():
    with pytest.raises(ValueError, match="reject_unsolvable must be a bool, got 'yes'"):
        LevelBuffer(capacity=4, reject_unsolvable="yes")
