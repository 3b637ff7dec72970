"""ADD over BipedalWalker's 8 terrain parameters (issue 40, point 5): the codec, the vector
denoiser and critic, the generator file, the teacher's return bins, and ``algo=add`` in the
BipedalWalker recipe."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from traced_rl.curriculum.add import (
    RegretGuidance,
    VectorCritic,
    make_critic,
    sample_levels,
    two_hot_returns,
)
from traced_rl.curriculum.add_codecs import BipedalCodec, MazeCodec, make_codec
from traced_rl.curriculum.add_teacher import (
    ADDTeacher,
    bipedal_statistics,
    file_digest,
    load_generator,
    pretrain_generator,
    save_generator,
)
from traced_rl.curriculum.diffusion import LevelDiffusion, NoiseSchedule, VectorDenoiser
from traced_rl.envs.bipedal.generators import FullGenerator
from traced_rl.envs.bipedal.level import FULL_HIGH, FULL_LOW, NUM_PARAMS, PARAM_NAMES, BipedalLevel

from .recipes import assert_fails_before_any_work, run_recipe_here
from .test_bipedal_recipe import TINY


def _diffusion(seed: int = 0, sample_steps: int = 5) -> LevelDiffusion:
    torch.manual_seed(seed)
    return LevelDiffusion((NUM_PARAMS,), NoiseSchedule(100), VectorDenoiser(NUM_PARAMS, 16, 2, time_dim=8), sample_steps)


@pytest.fixture(scope="module")
def generator_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("add_bipedal") / "bipedal.pt"
    save_generator(path, _diffusion(), domain="bipedal", info={"note": "untrained"})
    return path


# ---------------------------------------------------------------------------- the codec
def test_codec_maps_the_full_ranges_onto_minus_one_one_by_hand():
    codec = BipedalCodec()
    mid = (FULL_LOW + FULL_HIGH) / 2
    mid[-1] = 5.0  # stair steps 1..9: 5 is the middle
    levels = BipedalLevel.from_params(torch.stack([FULL_LOW, FULL_HIGH, mid]), seed=[1, 2, 3])
    x = codec.encode(levels)
    assert x.shape == (3, NUM_PARAMS)
    assert torch.equal(x[0], -torch.ones(NUM_PARAMS)) and torch.equal(x[1], torch.ones(NUM_PARAMS))
    assert torch.allclose(x[2], torch.zeros(NUM_PARAMS))
    # roughness 2.5 of [0, 10] -> -0.5; stump height 4 of [0, 5] -> 0.6; 3 stair steps of [1, 9] -> -0.5
    one = BipedalLevel.from_params([[2.5, 0, 0, 4, 0, 0, 0, 3]])
    assert codec.encode(one)[0, [0, 3, 7]].tolist() == pytest.approx([-0.5, 0.6, -0.5])


def test_codec_round_trips_dr_levels_and_draws_fresh_seeds():
    codec = BipedalCodec()
    levels = FullGenerator(seed=3).sample(256)
    back, repaired = codec.decode(codec.encode(levels), torch.Generator().manual_seed(0))
    assert not repaired.any()
    assert torch.allclose(back.params, levels.params, atol=1e-5)
    assert torch.equal(back.params[:, -1], levels.params[:, -1])  # stair steps stay integral
    again, _ = codec.decode(codec.encode(levels), torch.Generator().manual_seed(0))
    assert torch.equal(again.seed, back.seed) and back.seed.unique().numel() == 256


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.one_of(st.floats(-5, 5), st.sampled_from([float("nan"), float("inf"), -float("inf")])),
                         min_size=NUM_PARAMS, max_size=NUM_PARAMS), min_size=1, max_size=6))
def test_any_tensor_decodes_to_a_valid_level(rows):
    x = torch.tensor(rows, dtype=torch.float32)
    levels, repaired = BipedalCodec().decode(x, torch.Generator().manual_seed(1))
    levels.validate()  # dtypes, shapes, finite, inside the FULL ranges
    assert torch.equal(levels.params[:, -1], levels.params[:, -1].round())
    outside = (~torch.isfinite(x) | (x.abs() > 1)).any(-1)
    assert torch.equal(repaired, outside)
    inside = ~outside
    if inside.any():  # a sample within [-1, 1] is mapped, not changed (up to the stair steps' rounding)
        want = FULL_LOW + (x[inside] + 1) / 2 * (FULL_HIGH - FULL_LOW)
        assert torch.allclose(levels.params[inside, :-1], want[:, :-1], atol=1e-5)


def test_codecs_by_domain_and_bad_input():
    assert make_codec("bipedal").shape == (NUM_PARAMS,) and make_codec("bipedal").return_range == (0.0, 300.0)
    assert make_codec("maze", 15).shape == (5, 13, 13) and isinstance(make_codec("maze", 15), MazeCodec)
    with pytest.raises(ValueError, match="unknown ADD domain 'car'"):
        make_codec("car")
    with pytest.raises(ValueError, match=r"x must be \[B, 8\]"):
        BipedalCodec().decode(torch.zeros(2, 5))
    with pytest.raises(ValueError, match="1-D batch of BipedalLevel"):
        BipedalCodec().encode(torch.zeros(2, 8))


# ---------------------------------------------------------------------------- the models
def test_vector_denoiser_training_reduces_loss():
    torch.manual_seed(0)
    x0 = BipedalCodec().encode(FullGenerator(seed=1).sample(64))
    diff = LevelDiffusion((NUM_PARAMS,), NoiseSchedule(100), VectorDenoiser(NUM_PARAMS, 32, 2), 10)
    opt = torch.optim.Adam(diff.parameters(), lr=3e-3)

    def fixed_loss() -> float:
        with torch.no_grad():
            return float(diff.loss(x0, torch.Generator().manual_seed(5)))

    before = fixed_loss()
    for i in range(60):
        loss = diff.loss(x0, torch.Generator().manual_seed(100 + i))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert fixed_loss() < 0.8 * before
    assert diff.sample(4, torch.Generator().manual_seed(0)).shape == (4, NUM_PARAMS)


def test_vector_critic_and_the_critics_by_shape():
    critic = make_critic("mlp", (NUM_PARAMS,), 100)
    assert isinstance(critic, VectorCritic)
    assert critic(torch.zeros(3, NUM_PARAMS), torch.zeros(3, dtype=torch.int64)).shape == (3, 100)
    # the time embedding reaches the output
    a = critic(torch.zeros(1, NUM_PARAMS), torch.zeros(1, dtype=torch.int64))
    b = critic(torch.zeros(1, NUM_PARAMS), torch.full((1,), 500, dtype=torch.int64))
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="add.critic=path reads .* maze images.*use add.critic=mlp"):
        make_critic("path", (NUM_PARAMS,), 100)
    assert make_critic("mlp", (5, 3, 3), 10)(torch.zeros(2, 5, 3, 3), torch.zeros(2, dtype=torch.int64)).shape == (2, 10)


def test_pretraining_fits_uniform_parameters():
    diffusion, info = pretrain_generator(domain="bipedal", steps=150, batch_size=256, hidden=32, depth=2)
    assert info["domain"] == "bipedal" and "max_walls" not in info
    assert diffusion.shape == (NUM_PARAMS,) and isinstance(diffusion.denoiser, VectorDenoiser)
    assert info["final_loss"] < 0.6  # an untrained net's noise MSE is ~1


# ---------------------------------------------------------------------------- the generator file
def test_a_saved_vector_generator_loads_and_samples_the_same(generator_file):
    loaded = load_generator(generator_file, domain="bipedal")
    assert loaded.shape == (NUM_PARAMS,) and isinstance(loaded.denoiser, VectorDenoiser)
    a = _diffusion().sample(4, generator=torch.Generator().manual_seed(1))
    b = loaded.sample(4, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    assert load_generator(generator_file, domain="bipedal", sample_steps=7).sample_steps == 7


def test_a_generator_of_the_other_domain_is_refused_by_name(generator_file, tmp_path):
    with pytest.raises(ValueError, match=rf"{generator_file} is for domain 'bipedal' \(samples \[8\]\).*needs "
                                         r"domain 'maze', size 9"):
        load_generator(generator_file, domain="maze", size=9)
    maze = tmp_path / "maze9.pt"
    save_generator(maze, LevelDiffusion((5, 7, 7), NoiseSchedule(100)), domain="maze", size=9)
    with pytest.raises(ValueError, match=r"is for domain 'maze', size 9 .*needs domain 'bipedal' \(samples \[8\]\)"):
        load_generator(maze, domain="bipedal")
    with pytest.raises(FileNotFoundError, match="no such file.*pretrain --domain bipedal"):
        load_generator(tmp_path / "nope.pt", domain="bipedal")


# ---------------------------------------------------------------------------- the teacher
class RoughnessCritic(torch.nn.Module):
    """2 bins, P(high return) rising with the roughness coordinate whatever its one weight learns."""

    num_bins = 2

    def __init__(self, scale: float = 2.0, shift: float = -3.0):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(()))
        self.scale, self.shift = scale, shift

    def forward(self, x, t):
        s = (torch.nn.functional.softplus(self.w) + 0.3) * self.scale * x[:, 0] + self.shift
        return torch.stack([torch.zeros_like(s), s], -1)


def _teacher(path, critic=None, weight: float = 25.0, seed: int = 0, **kw) -> ADDTeacher:
    torch.manual_seed(seed)
    return ADDTeacher(load_generator(path, domain="bipedal"), critic or VectorCritic(NUM_PARAMS, 10, 8, 2, 8),
                      guidance_weight=weight, return_key=("next", "reward"), critic_capacity=4, critic_batch=2,
                      critic_iterations=2, generator_digest=file_digest(path), seed=seed, codec=BipedalCodec(), **kw)


@pytest.mark.parametrize("weight", [0.0, 25.0, 1e4])
def test_every_proposed_terrain_is_valid(generator_file, weight):
    levels, metrics = _teacher(generator_file, weight=weight).propose(16, 0)
    assert isinstance(levels, BipedalLevel) and levels.shape == (16,)
    levels.validate()
    assert 0.0 <= metrics["teacher/add_repaired"] <= 1.0


def test_a_large_weight_raises_the_predicted_regret_and_the_roughness(generator_file):
    # with 2 bins and alpha 0.15 the regret rises with P(high) up to P(high) ~ 0.27; the logit
    # (softplus(0) + 0.3) * 2 * x0 - 3 = 1.99 x0 - 3 keeps P(high) below that on [-1, 1]
    out = {}
    for w in (0.0, 200.0):
        teacher = _teacher(generator_file, RoughnessCritic(), weight=w)
        levels, metrics = teacher.propose(32, 0)
        out[w] = (metrics["teacher/add_predicted_regret"], float(levels.params[:, 0].mean()))
    assert out[200.0][0] > out[0.0][0] + 0.01 and out[200.0][1] > out[0.0][1] + 1.0


def test_weight_zero_proposes_the_pretrained_distribution(generator_file):
    levels, _ = _teacher(generator_file, weight=0.0, seed=4).propose(8, 0)
    g = torch.Generator().manual_seed(4)
    want, _, _ = sample_levels(load_generator(generator_file, domain="bipedal"), 8, generator=g, codec=BipedalCodec())
    assert torch.equal(levels.params, want.params) and torch.equal(levels.seed, want.seed)


def test_observe_bins_raw_walker_returns_over_0_300(generator_file):
    teacher = _teacher(generator_file, seed=1)
    levels, _ = teacher.propose(2, 0)
    assert torch.equal(teacher._x0, BipedalCodec().encode(levels))  # decoded rows: the terrains the env builds
    # row 0: one episode of return 150 (two steps of 75); row 1: a fall, -100, below the bins: bin 0
    b = TensorDict({"level_id": torch.zeros(2, 3, dtype=torch.int64),
                    ("next", "done"): torch.tensor([[0, 1, 0], [1, 0, 0]], dtype=torch.bool)[..., None],
                    ("next", "reward"): torch.tensor([[75.0, 75.0, 3.0], [-100.0, 1.0, 1.0]])[..., None]}, [2, 3])
    metrics = teacher.observe(levels, b, 1)
    assert metrics["teacher/add_levels_with_returns"] == 2.0
    want = two_hot_returns(torch.tensor([[150.0], [-100.0]]), torch.ones(2, 1, dtype=torch.bool), 10, 0.0, 300.0)
    assert torch.allclose(teacher.trainer.targets[:2], want)
    assert teacher.trainer.targets[0, 5] == pytest.approx(1.0) and teacher.trainer.targets[1, 0] == pytest.approx(1.0)


def test_the_regret_is_over_a_unit_return_domain(generator_file):
    # the same critic gives the same regret in both domains: the official tutor's return domain is [0, 1]
    teacher = _teacher(generator_file, RoughnessCritic())
    x = torch.zeros(3, NUM_PARAMS)
    t = torch.zeros(3, dtype=torch.int64)
    assert torch.allclose(teacher.guidance.regret(x, t), RegretGuidance(RoughnessCritic()).regret(x, t))
    assert float(teacher.guidance.regret(x, t).detach().max()) <= 1.0


def test_bipedal_statistics_by_hand():
    levels = BipedalLevel.from_params([[0.0, 0, 0.8, 0, 0.4, 0, 0.4, 1], [9.99, 10, 10, 5, 5, 5, 5, 9]])
    s = bipedal_statistics(levels)
    assert s["bins"].tolist() == [[0, 0, 0, 0, 0, 0, 0, 0], [9, 9, 9, 9, 9, 9, 9, 8]]
    assert s["band"].tolist() == [0, 2]


# ---------------------------------------------------------------------------- the recipe
TINY_ADD = [*TINY, "algo=add", "add.sample_steps=4", "add.critic_capacity=4", "add.critic_batch=2", "add.num_bins=10"]


def test_bipedal_add_recipe_resumes_bit_for_bit(generator_file, tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    args = (*TINY_ADD, f"add.generator={generator_file}")
    run_recipe_here("traced_bipedal", *args, "updates=4", f"hydra.run.dir={straight}")
    run_recipe_here("traced_bipedal", *args, "updates=2", f"hydra.run.dir={split}")
    run_recipe_here("traced_bipedal", "updates=4", f"resume={split}")
    sa = torch.load(straight / "checkpoint.pt", weights_only=False)["state"]
    sb = torch.load(split / "checkpoint.pt", weights_only=False)["state"]
    assert all(torch.equal(sa["agent"][k], sb["agent"][k]) for k in sa["agent"])
    assert all(torch.equal(sa["teacher"]["critic"][k], sb["teacher"]["critic"][k]) for k in sa["teacher"]["critic"])
    assert sa["teacher"]["rows"] == sb["teacher"]["rows"] == 4 and sa["teacher"]["critic_kind"] == "mlp"
    assert torch.equal(sa["teacher"]["levels"], sb["teacher"]["levels"])


def test_bipedal_add_refuses_a_missing_or_maze_generator_before_any_work(tmp_path):
    assert_fails_before_any_work("traced_bipedal", *TINY_ADD, message="add.generator: algo=add needs a pre-trained",
                                 run_dir=tmp_path / "none")
    maze = tmp_path / "maze9.pt"
    save_generator(maze, LevelDiffusion((5, 7, 7), NoiseSchedule(100)), domain="maze", size=9)
    assert_fails_before_any_work("traced_bipedal", *TINY_ADD, f"add.generator={maze}",
                                 message="is for domain 'maze', size 9", run_dir=tmp_path / "maze")


def test_pretrain_and_inspect_on_the_command_line(tmp_path, capsys):
    from traced_rl.curriculum.add_teacher import main

    out = tmp_path / "bw.pt"
    main(["pretrain", "--domain", "bipedal", "--out", str(out), "--steps", "20", "--batch", "64", "--hidden", "16",
          "--depth", "2", "--threads", "1"])
    loaded = load_generator(out, domain="bipedal")
    assert loaded.sample_steps == 200 and loaded.denoiser.hidden == 16  # the official ddim200; the sizes given
    main(["inspect", str(out), "--samples", "64", "--sample-steps", "5", "--threads", "1"])
    page = capsys.readouterr().out
    assert "sampled 64 levels" in page and "(5 DDIM steps" in page
    rows = [line for line in page.splitlines() if line.startswith("| ") and not line.startswith("| parameter")]
    assert [r.split(" | ")[0][2:] for r in rows] == list(PARAM_NAMES)
    assert "generator bands: Easy" in page and "DR bands: Easy" in page
