"""PAIRED: the adversary env builds valid levels by DCD's rules, regret = antagonist's best
minus protagonist's mean (clipped at 0) reaches the adversary's last step, and algo=paired
runs end to end and resumes bit for bit."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from traced_rl.agents.adversary import make_adversary_agent
from traced_rl.agents.ppo import PPO, PPOConfig
from traced_rl.curriculum.paired import PairedTeacher, row_returns
from traced_rl.envs.maze.adversary import MazeAdversaryEnv

from .recipes import recipe_config, run_recipe, run_recipe_here
from .test_recipe import TINY


def build(env: MazeAdversaryEnv, actions: list[list[int]]):
    """Reset, then step the slots' scripted cells; the last step's output."""
    td = env.reset()
    for row in actions:
        td = env.step(td.set("action", torch.tensor(row)))["next"]
    return td


# ----------------------------------------------------------------------------- the adversary env
def test_walls_then_goal_then_agent_by_dcds_rules():
    # 5 x 5 grid, 3 x 3 interior: cell c is (x, y) = (c % 3 + 1, c // 3 + 1)
    env = MazeAdversaryEnv(2, 5, n_clutter=3, z_dim=4, seed=0)
    assert env.num_steps == 5 and env.num_cells == 9
    # slot 0: walls at (1, 1), again (1, 1) (nothing), (2, 2); goal on the wall at (2, 2) (cleared);
    #         agent on the goal -> a random free cell
    # slot 1: walls at (1, 1), (2, 1), (3, 1); goal at (3, 3); agent on the wall at (1, 1) (cleared)
    out = build(env, [[0, 0], [0, 1], [4, 2], [4, 8], [4, 0]])
    assert bool(out["done"].all()) and out["time_step"].tolist() == [5, 5]
    levels = env.levels()
    levels.validate()
    inner = levels.walls[:, 1:-1, 1:-1]
    assert inner[0].nonzero().tolist() == [[0, 0]]  # (y, x) - 1: only (1, 1)
    assert inner[1].nonzero().tolist() == [[0, 1], [0, 2]]  # (2, 1), (3, 1); (1, 1) cleared for the agent
    assert levels.goal_pos.tolist() == [[2, 2], [3, 3]]
    assert levels.agent_pos[1].tolist() == [1, 1]
    x, y = levels.agent_pos[0].tolist()
    assert (x, y) not in {(1, 1), (2, 2)} and 1 <= x <= 3 and 1 <= y <= 3  # free, not the goal
    assert bool(levels.walls[:, 0].all() and levels.walls[:, -1].all())  # the border stays
    image = out["image"]
    assert image.shape == (2, 3, 5, 5) and image[0, 1, 2, 2] == 1 and image[1, 2, 1, 1] == 1


def test_the_episode_is_checked_and_seeded():
    env = MazeAdversaryEnv(3, 7, n_clutter=4, z_dim=2, seed=5)
    check_env_specs(env)
    env.reset()
    with pytest.raises(RuntimeError, match="not finished"):
        env.levels()
    with pytest.raises(ValueError, match="cells 0..24"):
        env.step(env.reset().set("action", torch.tensor([0, 25, 1])))
    a = MazeAdversaryEnv(3, 7, n_clutter=4, z_dim=2, seed=1)
    b = MazeAdversaryEnv(3, 7, n_clutter=4, z_dim=2, seed=1)
    plan = [[6, 6, 6]] * 6  # the agent lands on the goal: a random cell and direction
    ta, tb = build(a, plan), build(b, plan)
    assert torch.equal(ta["random_z"], tb["random_z"]) and torch.equal(a.levels().agent_pos, b.levels().agent_pos)
    with pytest.raises(RuntimeError, match="reset it first"):
        a.step(ta.set("action", torch.zeros(3, dtype=torch.int64)))
    assert float(ta["reward"].abs().sum()) == 0.0


# ----------------------------------------------------------------------------- the regret
def student_batch(rewards: list[list[float]], done: list[list[bool]]) -> TensorDict:
    r = torch.tensor(rewards)
    n, t = r.shape
    return TensorDict({"level_id": torch.arange(n).unsqueeze(1).expand(n, t),
                       "next": {"reward": r.unsqueeze(-1), "done": torch.tensor(done).unsqueeze(-1)}},
                      batch_size=[n, t])


def test_row_returns_mean_and_best_of_complete_episodes():
    batch = student_batch([[0, 1, 0, 0.5], [0, 0, 0, 0], [0.2, 0, 0, 0.9]],
                          [[False, True, False, True], [False, False, False, False], [True, False, False, False]])
    mean, best = row_returns(batch)
    # row 0: episodes 1 and 0.5; row 1: none (the rollout cut it); row 2: 0.2, then a cut one
    assert mean.tolist() == pytest.approx([0.75, 0.0, 0.2]) and best.tolist() == pytest.approx([1.0, 0.0, 0.2])


def test_the_regret_goes_to_the_adversarys_last_step_clipped_at_zero():
    torch.manual_seed(0)
    env = MazeAdversaryEnv(3, 5, n_clutter=2, z_dim=3, seed=0)
    adversary = make_adversary_agent(5, env.num_steps, 3)
    ppo = PPO(adversary.actor, adversary.critic, PPOConfig(epochs=1, minibatch_over="steps"))
    seen = {}
    update = ppo.update

    def record(batch, *args, **kwargs):
        seen["reward"] = batch["next", "reward"].clone()
        return update(batch, *args, **kwargs)

    ppo.update = record
    # the antagonist's episodes: best returns 0.9, 0.3, 0.5; the protagonist's means 0.4, 0.6, 0
    ant = student_batch([[0.9, 0.1, 0], [0.3, 0, 0], [0, 0, 0.5]],
                        [[True, True, False], [True, False, False], [False, False, True]])
    pro = student_batch([[0.4, 0, 0], [0.6, 0.6, 0], [0, 0, 0]],
                        [[True, False, False], [True, True, False], [False, False, False]])

    class Antagonist:  # scripted returns, and a PPO that records what it was given
        def __init__(self):
            self.updated = 0

        def advantages(self, batch):
            return batch

        def update(self, batch):
            self.updated += 1
            return {"loss_objective": 0.0}

        def state_dict(self):
            return {}

    antagonist = Antagonist()
    teacher = PairedTeacher(env, adversary, ppo, lambda levels: ant, antagonist, torch.nn.Linear(1, 1))
    levels, metrics = teacher.propose(3, 0)
    assert levels.shape == (3,) and "paired/num_blocks" in metrics
    out = teacher.observe(levels, pro, 1)
    regret = [0.9 - 0.4, 0.0, 0.5]  # 0.3 - 0.6 < 0 is clipped
    assert seen["reward"][:, -1, 0].tolist() == pytest.approx(regret)
    assert float(seen["reward"][:, :-1].abs().sum()) == 0.0
    assert out["paired/regret"] == pytest.approx(sum(regret) / 3) and antagonist.updated == 1
    assert ppo.num_updates == 1
    with pytest.raises(RuntimeError, match="before propose"):
        teacher.observe(levels, pro, 2)


# ----------------------------------------------------------------------------- the recipe
def test_paired_is_maze_only():
    from traced_rl.train.bipedal import BIPEDAL_SCHEMA

    (problem,) = BIPEDAL_SCHEMA.check(recipe_config("traced_bipedal", "algo=paired"))
    assert problem.startswith("algo='paired': must be one of 'dr', 'plr', 'accel', 'accel_atpl', 'traced_no_atpl', "
                              "'traced', 'accel_cenie', 'add' ("), problem
    assert "paired: maze only (its adversary builds maze levels)" in problem


def test_recipe_paired_runs_and_resumes_bit_for_bit(tmp_path):
    small = (*TINY, "algo=paired", "paired.n_clutter=6", "paired.z_dim=4")
    straight, split = tmp_path / "straight", tmp_path / "split"
    run_recipe_here("traced_maze", *small, "updates=4", f"hydra.run.dir={straight}")
    run_recipe_here("traced_maze", *small, "updates=2", f"hydra.run.dir={split}")
    run_recipe("traced_maze", "updates=4", f"resume={split}")  # in a new process
    a, b = (torch.load(d / "checkpoint.pt", weights_only=False)["state"] for d in (straight, split))
    assert a["ppo"]["num_updates"] == b["ppo"]["num_updates"] == 4
    assert a["teacher"]["adversary_ppo"]["num_updates"] == 4 and a["teacher"]["antagonist_ppo"]["num_updates"] == 4
    for part in ("adversary", "antagonist"):
        assert all(torch.equal(a["teacher"][part][k], b["teacher"][part][k]) for k in a["teacher"][part]), part
    assert all(torch.equal(a["agent"][k], b["agent"][k]) for k in a["agent"])
