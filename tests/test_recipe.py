"""recipes/traced_maze.py end to end (tiny sizes): runs, resumes bit for bit, rejects bad configs."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import torch

from .recipes import assert_fails_before_any_work, recipe_config, run_recipe, run_recipe_here

TINY = ["collector.num_envs=4", "collector.rollout_length=16", "level_buffer.capacity=8", "env.size=9",
        "env.max_steps=12", "env.max_walls=10", "agent.hidden_size=32", "agent.heads=[16]", "loss.epochs=1",
        "level_buffer.num_parents=2", "eval.interval=0", "logger.backend=none", "scores.atpl_background=false",
        "checkpoint.interval=0"]


def recipe(*overrides: str, check: bool = True) -> subprocess.CompletedProcess:
    return run_recipe("traced_maze", *TINY, *overrides, check=check)


def params(run_dir: Path) -> dict[str, torch.Tensor]:
    return torch.load(run_dir / "checkpoint.pt", weights_only=False)["state"]["agent"]


def test_six_updates_equal_three_plus_resume_plus_three(tmp_path):
    straight, split = tmp_path / "straight", tmp_path / "split"
    run_recipe_here("traced_maze", *TINY, "algo=traced", "updates=6", f"hydra.run.dir={straight}")
    run_recipe_here("traced_maze", *TINY, "algo=traced", "updates=3", f"hydra.run.dir={split}")
    first = torch.load(split / "checkpoint.pt", weights_only=False)["state"]
    assert first["ppo"]["num_updates"] == 3
    run_recipe("traced_maze", "updates=6", f"resume={split}")  # a new process, the run dir alone: its stored config
    a, b = params(straight), params(split)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    sa = torch.load(straight / "checkpoint.pt", weights_only=False)["state"]
    sb = torch.load(split / "checkpoint.pt", weights_only=False)["state"]
    assert sa["loop"] == sb["loop"]
    assert torch.equal(sa["buffer"]["sampler"]["difficulty"], sb["buffer"]["sampler"]["difficulty"])


def test_a_resume_that_changes_a_fixed_key_is_refused_by_name(tmp_path):
    run = tmp_path / "run"
    run_recipe_here("traced_maze", *TINY, "algo=accel", "updates=2", f"hydra.run.dir={run}")
    before = (run / "checkpoint.pt").read_bytes()
    out = recipe("algo=accel", "updates=4", "level_buffer.temperature=0.5", f"resume={run}", check=False)
    assert out.returncode == 2
    assert "level_buffer.temperature=0.5: the run has level_buffer.temperature=0.3" in out.stderr
    assert (run / "checkpoint.pt").read_bytes() == before
    assert not (run / "hydra" / "resume").exists() and len(list((run / "hydra").iterdir())) == 3


@pytest.mark.parametrize("override,message", [("nosuchkey=1", "nosuchkey: unknown key"),
                                              ("env.sizee=9", "env.sizee: unknown key; did you mean env.size?"),
                                              ("algo=ppo", "algo='ppo': must be one of")])
def test_bad_config_fails_before_any_work(override, message, tmp_path):
    assert_fails_before_any_work("traced_maze", *TINY, override, message=message, run_dir=tmp_path / "bad")


def test_pictures_of_the_top_buffer_levels(tmp_path):
    run = tmp_path / "img"
    run_recipe_here("traced_maze", *TINY, "algo=accel", "updates=2", "logger.image_interval=1", f"hydra.run.dir={run}")
    pictures = sorted((run / "levels").glob("top_*.png"))
    assert [p.name for p in pictures] == ["top_000001.png", "top_000002.png"]
    import imageio.v3 as iio

    image = iio.imread(pictures[-1])
    assert image.ndim == 3 and image.shape[0] > 50 and image.shape[1] > 50


def test_evaluation_does_not_disturb_training():
    from traced_rl.envs.maze import get_maze
    from traced_rl.eval import evaluate_suite
    from traced_rl.train.maze import build_maze_run

    cfg = tiny_config("algo=traced")
    suite = {"Maze": get_maze("Maze")}

    def train(with_eval: bool):
        run = build_maze_run(cfg)
        while run.ppo.num_updates < 3:
            run.loop.cycle()
            if with_eval:
                evaluate_suite(run.agent.actor_step, suite, episodes=2, env_transforms=lambda: [run.agent.primer()])
        state = {k: v.clone() for k, v in run.agent.operator.state_dict().items()}
        return state, run.buffer.sampler.difficulty.clone(), vars(run.loop.counters).copy()

    plain, evaluated = train(False), train(True)
    assert all(torch.equal(plain[0][k], evaluated[0][k]) for k in plain[0])
    assert torch.equal(plain[1], evaluated[1]) and plain[2] == evaluated[2]


def tiny_config(*overrides: str) -> dict:
    return recipe_config("traced_maze", *TINY, *overrides)


@pytest.mark.parametrize("preset,heads,bootstrap,reduction", [("paper", (32, 32), True, "mean"),
                                                              ("reference", (32,), False, "episode_sum")])
def test_preset_decides_heads_bootstrap_and_score_reduction(preset, heads, bootstrap, reduction):
    from traced_rl.train.maze import build_maze_run

    cfg = tiny_config("algo=accel_atpl", f"preset={preset}", "agent.heads=null")
    run = build_maze_run(cfg)
    for head in (run.agent.actor_head, run.agent.critic_head):
        linears = [m for m in head.modules() if isinstance(m, torch.nn.Linear)]
        assert tuple(m.out_features for m in linears[:-1]) == heads
    assert run.ppo.cfg.bootstrap is bootstrap and run.regret.reduction == reduction
    assert run.buffer.config.preset == preset
    reference = preset == "reference"
    assert run.regret.level_score == ("last" if reference else "mean")
    assert run.regret.transition.train_steps == ("episode" if reference else "batch")
    assert run.loop.replay_draws == ("episode" if reference else "rollout")
    assert run.env.base_env.randomize_start_dir is reference
    assert run.buffer.config.insert_staleness == ("observed" if reference else "zero")
    run.close()
    # an explicit value wins over the preset
    run = build_maze_run(tiny_config("algo=accel", f"preset={preset}", "loss.bootstrap=true"))
    assert run.ppo.cfg.bootstrap is True
    with pytest.raises(ValueError, match="preset='official': must be one of"):
        build_maze_run(tiny_config("algo=accel", "preset=official"))


@pytest.mark.parametrize("preset,draw", [("reference", "adversary"), ("paper", "distinct")])
def test_dr_levels_follow_the_preset_and_plr_replays_half_the_time(preset, draw):
    # the official DR / PLR⊥ configs: the random adversary's levels and, for PLR⊥, replay p = 0.5
    from traced_rl.train.maze import build_maze_run

    for algo, p in (("dr", None), ("plr", 0.5), ("accel", 0.8)):
        run = build_maze_run(tiny_config(f"algo={algo}", f"preset={preset}"))
        if algo != "accel":
            assert run.generator.draw == draw
        assert (run.buffer.config.replay_prob if run.buffer is not None else None) == p
        run.close()
    run = build_maze_run(tiny_config("algo=plr", "level_buffer.replay_prob=0.8", "env.clutter_draw=distinct"))
    assert run.buffer.config.replay_prob == 0.8 and run.generator.draw == "distinct"  # explicit values win
    run.close()


def test_a_dr_run_from_before_env_clutter_draw_resumes_with_distinct_walls(tmp_path):
    # a run stored before the key existed drew distinct walls: a plain resume keeps doing so
    # (MAZE_SCHEMA.legacy), bit for bit, not the reference preset's newer adversary draw
    straight, old = tmp_path / "straight", tmp_path / "old"
    run_recipe_here("traced_maze", *TINY, "algo=dr", "env.clutter_draw=distinct", "updates=4",
                    f"hydra.run.dir={straight}")
    run_recipe_here("traced_maze", *TINY, "algo=dr", "env.clutter_draw=distinct", "updates=2",
                    f"hydra.run.dir={old}")
    saved = torch.load(old / "checkpoint.pt", weights_only=False)
    del saved["config"]["env"]["clutter_draw"]
    torch.save(saved, old / "checkpoint.pt")
    run_recipe_here("traced_maze", "updates=4", f"resume={old}")
    after = torch.load(old / "checkpoint.pt", weights_only=False)
    assert after["updates"] == 4 and after["config"]["env"]["clutter_draw"] == "distinct"
    a, b = params(straight), params(old)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_reject_unsolvable_is_off_by_default_and_reaches_the_buffer():
    from traced_rl.train.maze import build_maze_run

    assert tiny_config()["level_buffer"]["reject_unsolvable"] is False  # as the official maze scripts
    run = build_maze_run(tiny_config("algo=accel", "level_buffer.reject_unsolvable=true"))
    assert run.buffer.config.reject_unsolvable is True
    run.close()
    with pytest.raises(ValueError, match="level_buffer.reject_unsolvable"):
        build_maze_run(tiny_config("algo=accel", "level_buffer.reject_unsolvable=3"))


def test_the_default_preset_is_reference():
    assert tiny_config()["preset"] == "reference"
    assert recipe_config("traced_bipedal")["preset"] == "reference"
