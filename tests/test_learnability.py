"""SFL: learnability p (1 - p), the pool's top-k and batch mix, success rates played in the
maze, and algo=sfl in the recipe (refreshes on schedule, resumes bit for bit)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from traced_rl.curriculum.learnability import LearnabilityPool, learnability
from traced_rl.envs.maze import Actions, MazeEnv, MazeLevel
from traced_rl.train.common import learnability_evaluator

from .recipes import recipe_config, run_recipe, run_recipe_here
from .test_recipe import TINY


class Counter:
    """A generator of levels ``x = 0, 1, 2, ...`` (one field), with the ``.rng`` generators have."""

    def __init__(self):
        self.next, self.rng = 0, torch.Generator().manual_seed(0)

    def sample(self, n: int) -> TensorDict:
        out = TensorDict({"x": torch.arange(self.next, self.next + n)}, batch_size=[n])
        self.next += n
        return out


def rates_by_x(levels, seed):
    """Success rate of level x: (x mod 5) / 4 -> learnability 0, 3/16, 1/4, 3/16, 0."""
    x = levels["x"]
    return (x % 5).float() / 4, 10 * x.numel()


def test_learnability_is_p_times_one_minus_p():
    got = learnability(torch.tensor([0.0, 0.5, 1.0, 0.25]))
    assert got.tolist() == [0.0, 0.25, 0.0, 0.1875]


def test_refresh_keeps_the_most_learnable_and_the_earlier_on_ties():
    seeds = []
    pool = LearnabilityPool(Counter(), lambda lv, s: (seeds.append(s), rates_by_x(lv, s))[1], pool=10, keep=4,
                            interval=3, seed=7)
    assert pool.due(0)
    metrics = pool.refresh(0)
    # x = 0..9: learnability by x mod 5 -> 2 and 7 (1/4), then 1, 3 (3/16; 6, 8 are later)
    assert pool.levels["x"].tolist() == [2, 7, 1, 3]
    assert pool.scores.tolist() == [0.25, 0.25, 0.1875, 0.1875]
    assert metrics["env_steps"] == 100 and metrics["pool_learnable"] == pytest.approx(0.6)
    assert not pool.due(2) and pool.due(3)
    pool.refresh(3)  # x = 10..19: the set is replaced outright
    assert pool.levels["x"].tolist() == [12, 17, 11, 13] and seeds == [8, 9]


def test_a_batch_mixes_kept_and_fresh_levels():
    gen = Counter()
    pool = LearnabilityPool(gen, rates_by_x, pool=10, keep=4, share=0.5)
    with pytest.raises(RuntimeError, match="refresh"):
        pool.sample(4)
    pool.refresh(0)
    batch = pool.sample(6)
    kept, fresh = batch["x"][:3], batch["x"][3:]
    assert set(kept.tolist()) <= {2, 7, 1, 3}
    assert fresh.tolist() == [10, 11, 12]  # the generator's next levels
    everything = LearnabilityPool(Counter(), rates_by_x, pool=10, keep=4, share=1.0)
    everything.refresh(0)
    assert set(everything.sample(5)["x"].tolist()) <= {2, 7, 1, 3}


def test_state_round_trip_continues_the_same_draws():
    a = LearnabilityPool(Counter(), rates_by_x, pool=10, keep=4)
    a.refresh(0)
    a.sample(4)
    b = LearnabilityPool(Counter(), rates_by_x, pool=10, keep=4)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.sample(8)["x"][:4], b.sample(8)["x"][:4])  # the kept part (fresh ones: each's generator)
    with pytest.raises(ValueError, match="another config"):
        LearnabilityPool(Counter(), rates_by_x, pool=10, keep=5).load_state_dict(a.state_dict())


def test_bad_settings_and_bad_success_rates_are_refused():
    with pytest.raises(ValueError, match="keep"):
        LearnabilityPool(Counter(), rates_by_x, pool=4, keep=5)
    with pytest.raises(ValueError, match="share"):
        LearnabilityPool(Counter(), rates_by_x, share=1.5)
    pool = LearnabilityPool(Counter(), lambda lv, s: (torch.full((lv.shape[0],), 2.0), 0), pool=4, keep=2)
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        pool.refresh(0)
    assert pool.levels is None  # nothing kept from a bad refresh


ROOM = """
#####
#AG.#
#...#
#...#
#####
"""


def test_success_rates_are_played_in_the_maze():
    # facing the goal (east) a forward-only student solves every episode in 1 step; facing the
    # wall (west) it never does and plays to the step limit (6)
    facing, away = MazeLevel.from_text(ROOM, agent_dir=0), MazeLevel.from_text(ROOM, agent_dir=2)
    levels = torch.stack([facing, away, facing])
    forward = TensorDictModule(lambda image: torch.full(image.shape[:1], Actions.forward), in_keys=["image"],
                               out_keys=["action"])

    def make_env(num_envs, device="cpu", seed=0):
        return MazeEnv(num_envs, 5, max_steps=6, device=device, seed=seed)

    evaluate = learnability_evaluator(forward, make_env, max_steps=6, solved_threshold=0.0, episodes=4, chunk=8)
    success, steps = evaluate(levels, seed=0)  # 2 levels (8 episodes) per env, then 1
    assert success.tolist() == [1.0, 0.0, 1.0]
    assert steps == 4 * (1 + 6 + 1)


def test_the_loop_trains_sfl_on_every_batch_and_refreshes_on_schedule():
    from traced_rl.curriculum.loop import UEDLoop

    from .test_loop import make_loop, run

    loop = make_loop("sfl")
    metrics = run(loop, 7)
    assert loop.ppo.num_updates == 7 and loop.buffer is None
    assert [m.get("learnability/refreshes") for m in metrics] == [1.0, None, None, 2.0, None, None, 3.0]
    assert metrics[0]["learnability/env_steps"] == 7.0 and "time/teacher_s" in metrics[1]
    with pytest.raises(ValueError, match="needs a learnability teacher"):
        UEDLoop(loop.env, loop.actor, loop.ppo, algo="sfl", generator=loop.generator, regret=loop.regret)
    with pytest.raises(ValueError, match="takes no teacher"):
        UEDLoop(loop.env, loop.actor, loop.ppo, algo="dr", generator=loop.generator, regret=loop.regret,
                teacher=loop.teacher)


def test_sfl_is_maze_only_and_checks_its_keys():
    from traced_rl.train.bipedal import BIPEDAL_SCHEMA
    from traced_rl.train.maze import MAZE_SCHEMA

    # not among the algo choices of the BipedalWalker schema (so not in its --help), and why
    (problem,) = BIPEDAL_SCHEMA.check(recipe_config("traced_bipedal", "algo=sfl"))
    assert problem.startswith("algo='sfl': must be one of 'dr', 'plr', 'accel', 'accel_atpl', 'traced_no_atpl', "
                              "'traced', 'accel_cenie', 'add' (sfl: maze only for now (BipedalWalker's success, return > "
                              "230, is rare"), problem
    problems = MAZE_SCHEMA.check(recipe_config("traced_maze", "algo=sfl", "sfl.keep=2000"))
    assert problems == ["sfl.keep=2000: must be <= sfl.pool (1024), the levels scored per refresh"]


def test_recipe_sfl_refreshes_on_schedule_and_resumes_bit_for_bit(tmp_path):
    csv = [o for o in TINY if not o.startswith("logger.backend")]  # the learnability/ metrics are checked
    small = (*csv, "algo=sfl", "sfl.pool=8", "sfl.keep=4", "sfl.episodes=2", "sfl.interval=2", "sfl.chunk=8")
    straight, split = tmp_path / "straight", tmp_path / "split"
    run_recipe_here("traced_maze", *small, "updates=5", f"hydra.run.dir={straight}")
    run_recipe_here("traced_maze", *small, "updates=3", f"hydra.run.dir={split}")
    run_recipe("traced_maze", "updates=5", f"resume={split}")  # in a new process
    a, b = (torch.load(d / "checkpoint.pt", weights_only=False)["state"] for d in (straight, split))
    assert a["teacher"]["refreshes"] == b["teacher"]["refreshes"] == 3  # at updates 0, 2 and 4
    assert a["teacher"]["refreshed_at"] == 4 and a["ppo"]["num_updates"] == 5
    assert all(torch.equal(a["agent"][k], b["agent"][k]) for k in a["agent"])
    assert torch.equal(a["teacher"]["levels"].walls, b["teacher"]["levels"].walls)
    rows = (straight / "metrics" / "scalars" / "learnability" / "refreshes.csv").read_text().split()
    assert [r.split(",")[1] for r in rows] == ["1.0", "2.0", "3.0"]  # one row per refresh
