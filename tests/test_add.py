"""ADD phase 1: the level codec, the diffusion model, the critic's regret and the guided sampler."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from traced_rl.curriculum.add import (
    CriticTrainer,
    PathCritic,
    RegretGuidance,
    ReturnCritic,
    cvar_regret,
    discounted_walks,
    make_critic,
    sample_levels,
    two_hot_returns,
)
from traced_rl.curriculum.diffusion import Denoiser, LevelDiffusion, NoiseSchedule
from traced_rl.curriculum.level_codec import NUM_CHANNELS, decode_levels, encode_levels
from traced_rl.envs.maze.generators import ClutterGenerator
from traced_rl.envs.maze.level import MazeLevel

MAZE = """\
######
#A.#.#
#.##G#
######
"""


def _one(text: str, agent_dir: int) -> MazeLevel:
    return torch.stack([MazeLevel.from_text(text, agent_dir=agent_dir)])


# ---------------------------------------------------------------- codec
def test_encode_hand_built_maze():
    x = encode_levels(_one(MAZE, agent_dir=1))  # facing south: (dx, dy) = (0, 1)
    assert x.shape == (1, NUM_CHANNELS, 2, 4)
    # interior rows "A.#." and ".##G"
    assert x[0, 0].tolist() == [[-1, -1, 1, -1], [-1, 1, 1, -1]]
    assert x[0, 1].tolist() == [[1, -1, -1, -1], [-1, -1, -1, -1]]
    assert x[0, 2].tolist() == [[-1, -1, -1, -1], [-1, -1, -1, 1]]
    assert x[0, 3].tolist() == [[0, 0, 0, 0], [0, 0, 0, 0]]
    assert x[0, 4].tolist() == [[1, 0, 0, 0], [0, 0, 0, 0]]


@pytest.mark.parametrize("agent_dir", [0, 1, 2, 3])
def test_round_trip_hand_built(agent_dir):
    level = _one(MAZE, agent_dir)
    back, repaired = decode_levels(encode_levels(level))
    assert not repaired.any()
    assert torch.equal(back.walls, level.walls)
    assert back.agent_pos.tolist() == [[1, 1]] and back.goal_pos.tolist() == [[4, 2]]
    assert back.agent_dir.tolist() == [agent_dir]


def test_round_trip_dr_levels():
    levels = ClutterGenerator(size=9, max_walls=20, seed=3).sample(16)
    back, repaired = decode_levels(encode_levels(levels))
    assert not repaired.any()
    for name in ("walls", "agent_pos", "agent_dir", "goal_pos"):
        assert torch.equal(getattr(back, name), getattr(levels, name)), name


def test_decode_repairs():
    x = -torch.ones(1, NUM_CHANNELS, 2, 2)
    x[0, 0] = torch.tensor([[0.9, 0.5], [0.3, -1.0]])  # three walls, strongest first
    x[0, 1, 0, 0] = 1.0  # agent on the strongest wall cell: the wall goes
    x[0, 2, 0, 0] = 1.0  # goal's argmax is the agent's cell: next best goal score wins
    x[0, 2, 1, 1] = 0.5
    levels, repaired = decode_levels(x)
    assert repaired.tolist() == [True]
    assert levels.agent_pos.tolist() == [[1, 1]] and levels.goal_pos.tolist() == [[2, 2]]
    assert levels.walls[0, 1:-1, 1:-1].tolist() == [[False, True], [True, False]]
    capped, rep = decode_levels(x, max_walls=1)  # keeps (x=2, y=1), score 0.5 > 0.3
    assert rep.tolist() == [True]
    assert capped.walls[0, 1:-1, 1:-1].tolist() == [[False, True], [False, False]]


floats = st.floats(allow_nan=True, allow_infinity=True, width=32)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 4), st.integers(1, 4), st.integers(0, 2**31 - 1), st.lists(floats, min_size=8, max_size=8))
def test_decode_any_tensor_is_valid(h, w, seed, specials):
    if h * w < 2:
        h = 2
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(3, NUM_CHANNELS, h, w, generator=g) * 3
    flat = x.view(-1)
    idx = torch.randint(0, flat.numel(), (8,), generator=g)
    flat[idx] = torch.tensor(specials, dtype=torch.float32)  # NaN, inf, huge values in random cells
    levels, repaired = decode_levels(x, max_walls=int(seed % 3))
    levels.validate(expected_shape=(h + 2, w + 2))
    assert repaired.shape == (3,)
    assert int(levels.walls[:, 1:-1, 1:-1].flatten(1).sum(-1).max()) <= seed % 3


# ---------------------------------------------------------------- schedule
def test_schedule_default_values():
    s = NoiseSchedule(1000)
    assert float(s.alpha_bar[0]) == pytest.approx(1 - 1e-4, abs=1e-12)
    prod = 1.0
    for i in range(1000):  # the linear schedule, in plain Python
        prod *= 1 - (1e-4 + (0.02 - 1e-4) * i / 999)
    assert float(s.alpha_bar[-1]) == pytest.approx(prod, rel=1e-9)
    assert 4.0e-5 < prod < 4.1e-5
    assert s.ddim_steps(50).tolist() == list(range(0, 1000, 20))


def test_q_sample_by_hand():
    s = NoiseSchedule(2, beta_start=0.1, beta_end=0.5)
    assert s.alpha_bar.tolist() == pytest.approx([0.9, 0.45])
    x0 = torch.tensor([[1.0, -1.0]])
    noise = torch.tensor([[2.0, 0.5]])
    out = s.q_sample(x0, torch.tensor([1]), noise)
    assert out.tolist()[0] == pytest.approx([math.sqrt(0.45) + 2 * math.sqrt(0.55), -math.sqrt(0.45) + 0.5 * math.sqrt(0.55)])
    with pytest.raises(ValueError, match="betas"):
        NoiseSchedule(10)  # 0.02 * 100 = 2 > 1


def test_denoiser_training_reduces_loss():
    torch.manual_seed(0)
    levels = ClutterGenerator(size=7, max_walls=10, seed=1).sample(32)
    x0 = encode_levels(levels)
    diff = LevelDiffusion(x0.shape[1:], NoiseSchedule(100), Denoiser(NUM_CHANNELS, hidden=32, depth=3), 10)
    opt = torch.optim.Adam(diff.parameters(), lr=3e-3)

    def fixed_loss() -> float:
        with torch.no_grad():
            return float(diff.loss(x0, torch.Generator().manual_seed(5)))

    before = fixed_loss()
    for i in range(30):
        loss = diff.loss(x0, torch.Generator().manual_seed(100 + i))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert fixed_loss() < 0.7 * before


# ---------------------------------------------------------------- critic and regret
def test_global_context_sees_the_whole_level():
    # depth 4: three 3x3 convs before the output one see a 9x9 neighbourhood; the pooled
    # context carries a change in one corner to the opposite corner, and only it
    torch.manual_seed(0)
    x, t = torch.randn(1, NUM_CHANNELS, 13, 13), torch.tensor([7])
    far = x.clone()
    far[0, :, 0, 0] += 1.0
    for context, moves in ((False, False), (True, True)):
        d = Denoiser(NUM_CHANNELS, hidden=8, depth=4, global_context=context)
        with torch.no_grad():
            near_out, far_out = d(x, t), d(far, t)
        assert bool((near_out[0, :, 12, 12] != far_out[0, :, 12, 12]).any()) is moves
        assert not torch.equal(near_out[0, :, 0, 0], far_out[0, :, 0, 0])  # the corner itself always moves


def test_cvar_regret_by_hand():
    # 4 bins on [0, 1): half the mass in [0, .25), half in [.75, 1); the best half averages .875
    p = torch.tensor([[0.5, 0.0, 0.0, 0.5], [1.0, 0.0, 0.0, 0.0]])
    assert cvar_regret(p[:1], 0.5).tolist() == pytest.approx([0.875 - 0.5])
    # all mass in [0, .25): the best 15% is uniform on [.2125, .25), mean .23125; mean .125
    assert cvar_regret(p[1:], 0.15).tolist() == pytest.approx([0.23125 - 0.125])
    # alpha 1: the tail is everything, regret 0
    assert cvar_regret(p, 1.0).tolist() == pytest.approx([0.0, 0.0], abs=1e-7)


class SumCritic(nn.Module):
    """2 bins; logits ``[0, scale * sum(wall channel) + shift]``: P(high return) = sigmoid(that)."""

    def __init__(self, scale: float = 1.0, shift: float = 0.0):
        super().__init__()
        self.scale, self.shift = scale, shift

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        s = self.scale * x[:, 0].sum((-2, -1)) + self.shift
        return torch.stack([torch.zeros_like(s), s], -1)


def test_regret_gradient_by_hand():
    # 2 bins on [0, 1), alpha .5, q = P(bin 1) = .25: regret(q) = tail(q) - .25 - q / 2 with
    # tail(q) = (.5 - q) - (.5 - q)^2 / (2 (1 - q)) + 1.5 q; d regret / dq = 5/18 at q = .25,
    # dq / dlogit = q (1 - q) = 3/16, dlogit / dx = 1 on every wall-channel cell.
    x = torch.zeros(1, NUM_CHANNELS, 1, 2)
    x[0, 0] = -math.log(3) / 2  # sum = -ln 3, so q = 1 / (1 + 3) = .25
    guide = RegretGuidance(SumCritic(), alpha=0.5)
    t = torch.zeros(1, dtype=torch.int64)
    tail = 0.25 - 0.25**2 / 1.5 + 0.375
    assert guide.regret(x, t).tolist() == pytest.approx([tail - 0.25 - 0.125])
    grad = guide(x, t)
    assert grad[0, 0, 0].tolist() == pytest.approx([5 / 18 * 3 / 16] * 2)
    assert grad[0, 1:].abs().max() == 0


def test_two_hot_by_hand():
    r = torch.tensor([[0.3, 1.0], [0.0, 0.0]])
    m = torch.tensor([[True, True], [True, False]])
    out = two_hot_returns(r, m, num_bins=4)
    # 0.3: bin 1 (.25-.5), fraction .2 -> .8 / .2 on bins 1, 2; 1.0 clips into bin 3; each weighs 1/2
    assert out[0].tolist() == pytest.approx([0.0, 0.4, 0.1, 0.5])
    assert out[1].tolist() == pytest.approx([1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="no episode"):
        two_hot_returns(r, torch.zeros(2, 2, dtype=torch.bool), 4)


def test_critic_trainer_ring_and_learning():
    torch.manual_seed(0)
    # a near-noiseless schedule, so that the critic can fit its six rows
    sched = NoiseSchedule(2, beta_start=1e-4, beta_end=1e-4)
    diff = LevelDiffusion((NUM_CHANNELS, 3, 3), sched, Denoiser(NUM_CHANNELS, 8, 2), 2)
    critic = ReturnCritic(NUM_CHANNELS, num_bins=4, hidden=16)
    tr = CriticTrainer(critic, diff, capacity=6, batch_size=4, iterations=5, lr=1e-2)
    x = torch.randn(4, NUM_CHANNELS, 3, 3).clamp(-1, 1)
    target = torch.eye(4)
    tr.add(x, target)
    assert tr.update() is None  # 4 rows < 6
    tr.add(x[:3] + 10, target[:3])  # rows 4, 5, then wraps onto row 0
    assert (tr.rows, tr.next) == (6, 1)
    assert torch.equal(tr.levels[0], x[2] + 10) and torch.equal(tr.levels[1], x[1])
    g = torch.Generator().manual_seed(1)

    def fixed_loss() -> float:
        with torch.no_grad():
            return float(tr.loss(tr.levels, tr.targets, torch.Generator().manual_seed(9)))

    before = fixed_loss()
    for _ in range(8):
        assert isinstance(tr.update(g), float)
    assert fixed_loss() < 0.7 * before


# ---------------------------------------------------------------- the path critic's search
def _maps(text: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """0/1 free, goal and agent maps ``[1, 1, h, w]`` of a level's interior, from its encoding."""
    x = encode_levels(_one(text, 0))
    return (x[:, :1] < 0).float(), (x[:, 2:3] > 0).float(), (x[:, 1:2] > 0).float()


def test_discounted_walks_by_hand():
    # a corridor A . G: v after k steps at A = sum over walks G -> A of j <= k moves of s^j, s = gamma/4;
    # the walks of 2 moves: 1 (G . A); of 4: 2 (G . G . A, G . A . A); 3 moves: none (odd)
    free, goal, agent = _maps("#####\n#A.G#\n#####\n")
    s = 0.8 / 4
    for k, want in ((1, 0.0), (2, s**2), (3, s**2), (4, s**2 + 2 * s**4)):
        got = discounted_walks(free, goal, agent, torch.tensor([0.8]), k)
        assert float(got[0, 0]) == pytest.approx(want, rel=1e-6), k
    # a wall between them: the goal is out of reach, so exactly 0 at any depth
    free, goal, agent = _maps("#####\n#A#G#\n#####\n")
    assert discounted_walks(free, goal, agent, torch.tensor([0.5, 1.0]), 20).tolist() == [[0.0, 0.0]]


def test_discounted_walks_match_the_matrix_oracle_and_bound_the_path():
    # v = sum_{j <= k} (s F A)^j g over the grid's cells (A: 4-adjacency, F: free cells), the
    # walk count of DR levels by dense matrix powers; and v >= s^d at the BFS path length d
    levels = ClutterGenerator(9, max_walls=20, seed=3).sample(12)
    m = levels.metrics()
    x = encode_levels(levels)
    free, goal, agent = (x[:, :1] < 0).float(), (x[:, 2:3] > 0).float(), (x[:, 1:2] > 0).float()
    k, gamma = 20, 0.9
    got = discounted_walks(free, goal, agent, torch.tensor([gamma]), k)[:, 0].double()
    n = 7
    cells = torch.arange(n * n)
    r, c = cells // n, cells % n
    adj = (((r[:, None] - r[None]).abs() + (c[:, None] - c[None]).abs()) == 1).double()
    for i in range(len(levels)):
        step = gamma / 4 * free[i].flatten().double()[:, None] * adj
        v, term = goal[i].flatten().double(), goal[i].flatten().double()
        for _ in range(k):
            term = step @ term
            v = v + term
        assert float(got[i]) == pytest.approx(float(agent[i].flatten().double() @ v), rel=1e-5)
        if bool(m["solvable"][i]):
            assert float(got[i]) >= (gamma / 4) ** int(m["shortest_path_length"][i]) * (1 - 1e-5)
        else:
            assert float(got[i]) == 0.0


def test_path_critic_learns_path_length_that_the_conv_critic_cannot_see():
    # deterministic returns falling with the shortest path: after the same few steps on clean
    # levels the path critic ranks held-out levels by path far better than the conv critic
    torch.manual_seed(0)
    gen = ClutterGenerator(15, max_walls=40, seed=5)

    def batch(n):
        lv = gen.sample(n)
        m = lv.metrics()
        keep = m["solvable"]
        path = m["shortest_path_length"][keep].float()
        r = (1 - path / 40).clamp(0.0, 0.99)
        return encode_levels(lv)[keep], two_hot_returns(r[:, None], torch.ones(len(r), 1, dtype=torch.bool), 20), path
    train_x, train_t, _ = batch(400)
    test_x, _, test_path = batch(150)
    sched = NoiseSchedule(2, beta_start=1e-4, beta_end=1e-4)  # near noiseless
    diff = LevelDiffusion((NUM_CHANNELS, 13, 13), sched, Denoiser(NUM_CHANNELS, 8, 2), 2)
    corr = {}
    for name in ("conv", "path"):
        torch.manual_seed(1)
        critic = make_critic(name, NUM_CHANNELS, 20)
        tr = CriticTrainer(critic, diff, capacity=len(train_x), batch_size=64, iterations=100, lr=3e-3)
        tr.add(train_x, train_t)
        tr.update(torch.Generator().manual_seed(2))
        with torch.no_grad():
            p = torch.softmax(critic(test_x, torch.zeros(len(test_x), dtype=torch.int64)), -1)
        mean = (p * torch.arange(20)).sum(-1)
        corr[name] = float(torch.corrcoef(torch.stack([mean, -test_path]))[0, 1])
    assert corr["path"] > 0.6 and corr["path"] > corr["conv"] + 0.4, corr


def test_path_critic_guidance_is_finite_on_noise():
    # guidance differentiates the critic at pure-noise inputs: no NaN / inf from the log of tiny values
    torch.manual_seed(0)
    critic = PathCritic(NUM_CHANNELS, num_bins=10)
    x = torch.randn(8, NUM_CHANNELS, 13, 13) * 3
    grad = RegretGuidance(critic, alpha=0.15)(x, torch.full((8,), 999, dtype=torch.int64))
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    with pytest.raises(ValueError, match="add.critic: unknown critic 'unet'"):
        make_critic("unet", NUM_CHANNELS, 10)
    with pytest.raises(ValueError, match="gammas"):
        PathCritic(NUM_CHANNELS, gammas=(0.0,))
    with pytest.raises(ValueError, match="map_scale"):
        PathCritic(NUM_CHANNELS, map_scale=(5.0, 0.0, 5.0))


# ---------------------------------------------------------------- guided sampler
def _small_diffusion() -> LevelDiffusion:
    torch.manual_seed(0)
    return LevelDiffusion((NUM_CHANNELS, 3, 3), NoiseSchedule(100), Denoiser(NUM_CHANNELS, 16, 2), 10)


def test_weight_zero_is_the_unguided_sampler():
    diff = _small_diffusion()
    plain = diff.sample(8, generator=torch.Generator().manual_seed(4))
    guided = diff.sample(8, generator=torch.Generator().manual_seed(4), guidance=RegretGuidance(SumCritic()), weight=0.0)
    assert torch.equal(plain, guided)
    assert plain.abs().max() <= 1 + 1e-5


def test_large_weight_raises_predicted_regret():
    # regret rises with the wall channel's sum while P(bin 1) < .5, i.e. scale * sum + shift < 0
    guide = RegretGuidance(SumCritic(scale=0.1, shift=-1.5), alpha=0.5)
    diff = _small_diffusion()
    t0 = torch.zeros(32, dtype=torch.int64)
    regret = {}
    for w in (0.0, 200.0):
        levels, _, x0 = sample_levels(diff, 32, torch.Generator().manual_seed(2), guide, weight=w)
        levels.validate()
        regret[w] = float(guide.regret(x0, t0).mean())
    assert regret[200.0] > regret[0.0] + 0.01


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="one batch dim"):
        encode_levels(MazeLevel.from_text(MAZE))
    with pytest.raises(ValueError, match=r"x must be \[B, 5, h, w\]"):
        decode_levels(torch.zeros(2, 3, 4, 4))
    with pytest.raises(ValueError, match="alpha"):
        cvar_regret(torch.ones(1, 2) / 2, 0.0)
