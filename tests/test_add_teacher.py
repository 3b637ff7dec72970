"""ADD phase 2 (issue 40): the generator file, the teacher, and ``algo=add`` in the maze recipe."""

from __future__ import annotations

import copy

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from traced_rl.curriculum.add import ReturnCritic, sample_levels, two_hot_returns
from traced_rl.curriculum.add_teacher import (
    ADDTeacher,
    distinct_levels,
    file_digest,
    level_statistics,
    load_generator,
    pretrain_generator,
    save_generator,
    total_variation,
)
from traced_rl.curriculum.diffusion import Denoiser, LevelDiffusion, NoiseSchedule
from traced_rl.curriculum.level_codec import NUM_CHANNELS, encode_levels
from traced_rl.envs.maze.level import MazeLevel

from .recipes import recipe_exit_here, run_recipe_here

SIZE = 9  # a 7x7 interior


def _diffusion(seed: int = 0, sample_steps: int = 5) -> LevelDiffusion:
    torch.manual_seed(seed)
    return LevelDiffusion((NUM_CHANNELS, SIZE - 2, SIZE - 2), NoiseSchedule(100), Denoiser(NUM_CHANNELS, 16, 3),
                          sample_steps)


@pytest.fixture(scope="module")
def generator_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("add") / "maze9.pt"
    save_generator(path, _diffusion(), domain="maze", size=SIZE, info={"note": "untrained"})
    return path


def _teacher(path, weight: float = 5.0, seed: int = 0, **kw) -> ADDTeacher:
    torch.manual_seed(seed)
    diffusion = load_generator(path, domain="maze", size=SIZE)
    return ADDTeacher(diffusion, ReturnCritic(NUM_CHANNELS, num_bins=10, hidden=8, time_dim=8), guidance_weight=weight,
                      max_walls=20, critic_capacity=8, critic_batch=4, critic_iterations=2,
                      generator_digest=file_digest(path), seed=seed, **kw)


# ---------------------------------------------------------------------------- the generator file
def test_a_saved_generator_loads_and_samples_the_same(generator_file):
    mine = _diffusion()
    loaded = load_generator(generator_file, domain="maze", size=SIZE)
    assert loaded.shape == mine.shape and loaded.sample_steps == mine.sample_steps
    a = mine.sample(4, generator=torch.Generator().manual_seed(1))
    b = loaded.sample(4, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    assert not any(p.requires_grad for p in loaded.parameters())  # frozen: only the critic learns


def test_a_generator_without_global_context_round_trips(tmp_path):
    torch.manual_seed(0)
    plain = LevelDiffusion((NUM_CHANNELS, SIZE - 2, SIZE - 2), NoiseSchedule(100),
                           Denoiser(NUM_CHANNELS, 16, 3, global_context=False), 5)
    path = save_generator(tmp_path / "plain.pt", plain, domain="maze", size=SIZE)
    obj = torch.load(path, weights_only=False)
    assert obj["denoiser"]["global_context"] is False
    del obj["denoiser"]["global_context"]  # as the files written before the key existed
    torch.save(obj, path)
    loaded = load_generator(path, domain="maze", size=SIZE)
    assert loaded.denoiser.context is None
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    assert torch.equal(plain.sample(3, generator=g()), loaded.sample(3, generator=g()))


def test_a_wrong_or_missing_generator_is_refused_by_name(generator_file, tmp_path):
    with pytest.raises(ValueError, match=rf"{generator_file}.*size 9 .*needs domain 'maze', size 15"):
        load_generator(generator_file, domain="maze", size=15)
    with pytest.raises(ValueError, match="is for domain 'maze'.*needs domain 'bipedal'"):
        load_generator(generator_file, domain="bipedal", size=SIZE)
    missing = tmp_path / "nope.pt"
    with pytest.raises(FileNotFoundError, match=rf"{missing}: no such file.*pretrain --size 9"):
        load_generator(missing, domain="maze", size=SIZE)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="truncated or not a torch file"):
        load_generator(junk, domain="maze", size=SIZE)
    other = tmp_path / "other.pt"
    torch.save({"state": {}}, other)
    with pytest.raises(ValueError, match="format None, expected 'traced_rl/add-generator/1'"):
        load_generator(other, domain="maze", size=SIZE)


def test_pretraining_fits_dr_levels():
    # a few steps of the real pre-training loop: the denoising loss falls from its start
    losses = []
    diffusion, info = pretrain_generator(SIZE, max_walls=10, steps=60, batch_size=32, hidden=16, depth=2,
                                         progress=lambda step, steps, loss: losses.append(loss))
    assert info["steps"] == 60 and len(losses) == 1  # progress every 100 steps and at the end
    _, first = pretrain_generator(SIZE, max_walls=10, steps=1, batch_size=32, hidden=16, depth=2)
    assert info["final_loss"] < 0.8 * first["final_loss"]  # the mean of the 60 against the first step's
    assert diffusion.shape == (NUM_CHANNELS, SIZE - 2, SIZE - 2)


def test_level_statistics_by_hand():
    level = MazeLevel.from_text("#######\n#A.#..#\n#..#.G#\n#.....#\n#######\n")
    walled = MazeLevel.from_text("#####\n#A#G#\n#####\n")
    s = level_statistics(torch.stack([level]))
    assert s["walls"].tolist() == [2] and s["solvable"].tolist() == [True] and s["path"].tolist() == [7]
    s = level_statistics(torch.stack([walled]))
    assert s["walls"].tolist() == [1] and s["solvable"].tolist() == [False] and s["path"].tolist() == [-1]


def test_distinct_levels_and_total_variation_by_hand():
    a = MazeLevel.from_text("#####\n#A.G#\n#####\n")
    b = MazeLevel.from_text("#####\n#G.A#\n#####\n")  # the same cells, agent and goal swapped
    turned = MazeLevel.from_text("#####\n#A.G#\n#####\n", agent_dir=1)
    assert distinct_levels(torch.stack([a, a, a])) == 1
    assert distinct_levels(torch.stack([a, b, a, turned])) == 3
    # {0, 0, 1, 2} against {0, 2, 2, 2}: |1/2 - 1/4| + |1/4 - 0| + |1/4 - 3/4|, halved
    assert total_variation(torch.tensor([0, 0, 1, 2]), torch.tensor([0, 2, 2, 2])) == pytest.approx(0.5)
    assert total_variation(torch.tensor([3, 1]), torch.tensor([1, 3])) == 0.0
    assert total_variation(torch.tensor([0, 0]), torch.tensor([5])) == 1.0


# ---------------------------------------------------------------------------- the teacher
@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), weight=st.sampled_from([0.0, 5.0, 50.0]))
def test_every_proposed_level_is_valid(generator_file, seed, weight):
    teacher = _teacher(generator_file, weight=weight, seed=seed)
    levels, metrics = teacher.propose(6, 0)
    assert levels.shape == (6,)
    levels.validate(expected_shape=(SIZE, SIZE))
    assert (levels.walls[..., 1:-1, 1:-1].flatten(1).sum(-1) <= 20).all()  # max_walls
    assert 0.0 <= metrics["teacher/add_repaired"] <= 1.0


def test_weight_zero_proposes_the_pretrained_distribution(generator_file):
    teacher = _teacher(generator_file, weight=0.0, seed=3)
    levels, _ = teacher.propose(5, 0)
    plain, _, _ = sample_levels(load_generator(generator_file, domain="maze", size=SIZE), 5,
                                generator=torch.Generator().manual_seed(3), max_walls=20)
    assert torch.equal(levels.walls, plain.walls) and torch.equal(levels.agent_pos, plain.agent_pos)


def _batch(done: list[list[int]], reward: list[list[float]]) -> TensorDict:
    n, t = len(done), len(done[0])
    return TensorDict({"level_id": torch.arange(n)[:, None].expand(n, t),
                       ("next", "done"): torch.tensor(done, dtype=torch.bool)[..., None],
                       ("next", "reward"): torch.tensor(reward)[..., None]}, [n, t])


def test_observe_trains_the_critic_on_each_levels_returns(generator_file):
    teacher = _teacher(generator_file, seed=1)
    levels, _ = teacher.propose(3, 0)
    x0 = teacher._x0.clone()
    assert torch.equal(x0, encode_levels(levels))  # critic_rows="decoded": the levels the env builds, encoded
    # row 0: two episodes, returns 0.55 and 0.25; row 1: none complete; row 2: one, 0.9
    b = _batch([[0, 1, 0, 1], [0, 0, 0, 0], [0, 0, 1, 0]],
               [[0.0, 0.55, 0.0, 0.25], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.9, 0.0]])
    metrics = teacher.observe(None, b, 1)
    assert metrics["teacher/add_levels_with_returns"] == 2.0 and metrics["teacher/add_critic_rows"] == 2.0
    assert "teacher/add_critic_loss" not in metrics  # below min_rows (capacity 8): no step yet
    want = two_hot_returns(torch.tensor([[0.55, 0.25], [0.9, 0.0]]), torch.tensor([[True, True], [True, False]]), 10)
    assert torch.allclose(teacher.trainer.targets[:2], want)
    assert torch.equal(teacher.trainer.levels[:2], x0[[0, 2]])
    before = copy.deepcopy(teacher.critic.state_dict())
    for _ in range(3):  # 2 rows per batch: full at the 4th
        teacher.propose(3, 0)
        metrics = teacher.observe(None, b, 1)
    assert teacher.trainer.rows == 8 and "teacher/add_critic_loss" in metrics
    assert any(not torch.equal(before[k], v) for k, v in teacher.critic.state_dict().items())


class WallSumCritic(torch.nn.Module):
    """2 bins, P(high) rising with the wall channel's sum whatever its one weight learns."""

    num_bins = 2

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(()))

    def forward(self, x, t):
        s = (torch.nn.functional.softplus(self.w) + 0.1) * x[:, 0].sum((-2, -1))
        return torch.stack([torch.zeros_like(s), s], -1)


@pytest.mark.parametrize("sign", [1, -1])
def test_observe_logs_how_the_critic_ranks_the_new_levels(generator_file, sign):
    # returns ordered as the critic's predictions (sign 1) or against them (-1): Spearman +-1,
    # logged once the ring is full (and before the critic trains on that batch)
    torch.manual_seed(0)
    teacher = ADDTeacher(load_generator(generator_file, domain="maze", size=SIZE), WallSumCritic(), guidance_weight=0.0,
                         max_walls=20, critic_capacity=8, critic_batch=4, critic_iterations=2,
                         generator_digest=file_digest(generator_file), seed=0, critic_rows="raw")
    for i in range(3):
        teacher.propose(4, i)
        rank = teacher._x0[:, 0].sum((-2, -1)).argsort().argsort().float()  # 0..3 by wall sum
        r = 0.1 + 0.2 * (rank if sign > 0 else 3 - rank)
        metrics = teacher.observe(None, _batch([[0, 1]] * 4, [[0.0, float(v)] for v in r]), i)
        assert ("teacher/add_critic_spearman" in metrics) == (i == 2)
    assert metrics["teacher/add_critic_spearman"] == pytest.approx(float(sign))


def test_state_dict_round_trip_continues_bit_for_bit(generator_file):
    b = _batch([[0, 1, 0, 1]] * 4, [[0.0, 0.5, 0.0, 0.5]] * 4)
    a = _teacher(generator_file, seed=2)
    for _ in range(2):
        a.propose(4, 0)
        a.observe(None, b, 0)
    state = copy.deepcopy(a.state_dict())
    c = _teacher(generator_file, seed=99)
    c.load_state_dict(state)
    for _ in range(3):
        la, _ = a.propose(4, 0)
        lc, _ = c.propose(4, 0)
        assert torch.equal(la.walls, lc.walls) and torch.equal(la.goal_pos, lc.goal_pos)
        ma, mc = a.observe(None, b, 0), c.observe(None, b, 0)
        assert ma == mc
    state["generator_digest"] = "0" * 64
    with pytest.raises(ValueError, match="resume with the run's own generator file"):
        c.load_state_dict(state)


def test_observe_without_its_proposal_is_refused(generator_file):
    teacher = _teacher(generator_file)
    with pytest.raises(RuntimeError, match="needs the batch of its last propose"):
        teacher.observe(None, _batch([[0, 1]], [[0.0, 1.0]]), 0)


# ---------------------------------------------------------------------------- the recipe
TINY_ADD = ["collector.num_envs=4", "collector.rollout_length=16", "env.size=9", "env.max_steps=12",
            "env.max_walls=10", "agent.hidden_size=32", "agent.heads=[16]", "loss.epochs=1", "eval.interval=0",
            "logger.backend=none", "checkpoint.interval=0", "algo=add", "add.sample_steps=4",
            "add.critic_capacity=8", "add.critic_batch=4", "add.num_bins=10"]


def test_add_recipe_resumes_bit_for_bit(generator_file, tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    args = (*TINY_ADD, f"add.generator={generator_file}")
    run_recipe_here("traced_maze", *args, "updates=6", f"hydra.run.dir={straight}")
    run_recipe_here("traced_maze", *args, "updates=3", f"hydra.run.dir={split}")
    run_recipe_here("traced_maze", "updates=6", f"resume={split}")
    sa = torch.load(straight / "checkpoint.pt", weights_only=False)["state"]
    sb = torch.load(split / "checkpoint.pt", weights_only=False)["state"]
    assert all(torch.equal(sa["agent"][k], sb["agent"][k]) for k in sa["agent"])
    assert all(torch.equal(sa["teacher"]["critic"][k], sb["teacher"]["critic"][k]) for k in sa["teacher"]["critic"])
    assert sa["teacher"]["rows"] == sb["teacher"]["rows"] == 8  # the critic trained (4 rows per update at most)
    assert sa["teacher"]["generator_digest"] == file_digest(generator_file)


def test_a_run_from_before_add_critic_resumes_with_its_conv_critic_and_raw_rows(generator_file, tmp_path):
    # a run stored before the key existed (no add.critic, no critic_kind) had the conv critic:
    # a plain resume rebuilds that one (MAZE_SCHEMA.legacy), not the newer default; asking for
    # the other critic is refused by name, before the run changes
    run = tmp_path / "old"
    run_recipe_here("traced_maze", *TINY_ADD, f"add.generator={generator_file}", "add.critic=conv", "updates=2",
                    f"hydra.run.dir={run}")
    path = run / "checkpoint.pt"
    saved = torch.load(path, weights_only=False)
    del saved["config"]["add"]["critic"], saved["state"]["teacher"]["critic_kind"]
    del saved["config"]["add"]["critic_rows"], saved["state"]["teacher"]["critic_rows"]
    torch.save(saved, path)
    before = path.read_bytes()
    code, err = recipe_exit_here("traced_maze", "updates=3", "add.critic=path", f"resume={run}")
    assert code not in (None, 0) and "add.critic=conv" in err and path.read_bytes() == before
    run_recipe_here("traced_maze", "updates=3", f"resume={run}")
    after = torch.load(path, weights_only=False)
    assert after["updates"] == 3 and after["state"]["teacher"]["critic_kind"] == "conv"
    assert after["config"]["add"]["critic"] == "conv"
    assert after["config"]["add"]["critic_rows"] == after["state"]["teacher"]["critic_rows"] == "raw"
    code, err = recipe_exit_here("traced_maze", "updates=4", "add.critic_rows=decoded", f"resume={run}")
    assert code not in (None, 0) and "add.critic_rows=raw" in err


def test_add_recipe_refuses_a_missing_or_mismatched_generator_before_any_work(generator_file, tmp_path):
    run = tmp_path / "run"
    code, err = recipe_exit_here("traced_maze", *TINY_ADD, f"hydra.run.dir={run}")
    assert code not in (None, 0) and "add.generator: algo=add needs a pre-trained generator file" in err
    code, err = recipe_exit_here("traced_maze", *TINY_ADD, "env.size=11", f"add.generator={generator_file}",
                                 f"hydra.run.dir={run}")
    assert code not in (None, 0)
    assert f"add.generator={generator_file}" in err and "size 9" in err and "needs domain 'maze', size 11" in err
    assert not run.exists()


def test_add_levels_recipe_rows_are_the_generators_samples(generator_file, tmp_path, capsys):
    """recipes/add_levels.py on a 3-update run: the ω = 0 row is the statistics of the
    generator's own samples at the same seed (recomputed here), DR's row is DR's; a run dir
    without an ADD state is refused by name."""
    from .recipes import load_recipe

    run = tmp_path / "run"
    run_recipe_here("traced_maze", *TINY_ADD, f"add.generator={generator_file}", "updates=3", f"hydra.run.dir={run}")
    main = load_recipe("add_levels").main
    assert main([str(run), "--samples", "6", "--episodes", "1", "--weights", "0", "2"]) == 0
    rows = {line.split(" | ")[0].lstrip("| "): line.split(" | ")[1:] for line in capsys.readouterr().out.splitlines()
            if line.startswith("| ADD") or line.startswith("| DR")}
    assert list(rows) == ["ADD, ω = 0", "ADD, ω = 2", "DR"]
    levels, repaired, _ = sample_levels(load_generator(generator_file, domain="maze", size=SIZE, sample_steps=4), 6,
                                        generator=torch.Generator().manual_seed(0), max_walls=9)
    s = level_statistics(levels)
    got = rows["ADD, ω = 0"]
    assert float(got[0]) == pytest.approx(float(repaired.float().mean()), abs=5e-4)
    assert float(got[1]) == pytest.approx(float(s["solvable"].float().mean()), abs=5e-4)
    assert got[2].startswith(f"{s['walls'].float().mean():.1f} (")
    assert 0.0 <= float(got[5]) <= 1.0 and rows["DR"][0] == "-"
    with pytest.raises(SystemExit):
        main([str(tmp_path / "nowhere")])
    assert "no checkpoint.pt" in capsys.readouterr().err
    other = tmp_path / "accel"
    other.mkdir()
    torch.save({"domain": "maze", "config": {"algo": "accel"}, "updates": 3, "state": {}}, other / "checkpoint.pt")
    with pytest.raises(SystemExit):
        main([str(other)])
    assert "a maze run of algo=accel, not a maze run of algo=add" in capsys.readouterr().err
