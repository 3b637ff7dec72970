"""Factories for the maze recipe (``recipes/traced_maze.py``).

``build_maze_run(cfg)`` turns the recipe's config (a mapping with the groups of
``recipes/config/traced_maze.yaml``) into the env, student, PPO, level buffer, regret
score and :class:`~traced_rl.curriculum.loop.UEDLoop`. Checkpoints (``run_state`` /
``load_run_state``, atomic ``save_checkpoint``) are :mod:`traced_rl.train.checkpoint`'s,
re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from traced_rl.agents import MazeAgent, MazeAgentConfig, make_maze_agent
from traced_rl.agents.adversary import make_adversary_agent
from traced_rl.agents.ppo import PPO, PPOConfig
from traced_rl.curriculum.add import CRITICS, make_critic
from traced_rl.curriculum.add_teacher import CRITIC_ROWS, ADDTeacher, file_digest, load_generator
from traced_rl.curriculum.loop import UEDLoop
from traced_rl.curriculum.paired import PairedTeacher
from traced_rl.envs.maze import (
    CLUTTER_DRAWS,
    NUM_ACTIONS,
    ClutterGenerator,
    EmptyRoomGenerator,
    MazeEditor,
    MazeEnv,
)
from traced_rl.envs.maze.adversary import MazeAdversaryEnv
from traced_rl.envs.maze.rollout import MazeRollout
from traced_rl.envs.maze.suite import SUITES as MAZE_SUITES
from traced_rl.envs.suites import suite_subset
from traced_rl.scoring import ImageTransitionModel
from traced_rl.train import common
from traced_rl.train.checkpoint import (
    RESUME_IGNORED_KEYS,
    load_checkpoint,
    load_run_state,
    run_state,
    save_checkpoint,
)
from traced_rl.train.common import (
    UEDRun,
    add_problems,
    algorithm_spec,
    learnability_evaluator,
    make_level_buffer,
    make_novelty,
    make_pool,
    make_ppo,
    make_regret,
    replay_draws,
)
from traced_rl.train.schema import (
    COMMON_KEYS,
    COUNT,
    POSITIVE_INT,
    UNIT,
    Key,
    Schema,
    divides_num_envs,
    merge_keys,
)

__all__ = ["MazeRun", "MAZE_SCHEMA", "PRESET_DEFAULTS", "resolve_preset", "build_maze_agent", "build_maze_run", "run_state", "load_run_state",
           "save_checkpoint", "load_checkpoint", "RESUME_IGNORED_KEYS", "eval_suite",
           "maze_learnability_evaluator", "build_add_teacher"]


@dataclass
class MazeRun(UEDRun):
    domain = "maze"

    agent: MazeAgent
    editor: MazeEditor | None

    @property
    def policy_module(self) -> nn.Module:
        return self.agent.operator

    def env_rng(self):
        return self.env.base_env._rng


#: what ``preset`` decides outside the level buffer (a ``null`` in the config takes these)
PRESET_DEFAULTS = {
    "paper": {("agent", "heads"): [32, 32], ("loss", "bootstrap"): True, ("scores", "reduction"): "mean",
              ("scores", "level_score"): "mean", ("scores", "atpl_train_steps"): "batch",
              ("env", "randomize_start_dir"): False, ("env", "clutter_draw"): "distinct",
              ("level_buffer", "replay_prob"): 0.8},
    "reference": {("agent", "heads"): [32], ("loss", "bootstrap"): False, ("scores", "reduction"): "episode_sum",
                  ("scores", "level_score"): "last", ("scores", "atpl_train_steps"): "episode",
                  ("env", "randomize_start_dir"): True, ("env", "clutter_draw"): "adversary",
                  ("level_buffer", "replay_prob"): 0.8},
}


def _across_keys(cfg: dict) -> list[str]:
    e, c, loss = cfg["env"], cfg["collector"], cfg["loss"]
    problems = divides_num_envs(cfg)
    s = cfg.get("sfl") or {}
    if isinstance(s.get("keep"), int) and isinstance(s.get("pool"), int) and s["keep"] > s["pool"]:
        problems.append(f"sfl.keep={s['keep']}: must be <= sfl.pool ({s['pool']}), the levels scored per refresh")
    interior = (e["size"] - 2) ** 2
    if not e["max_walls"] <= interior - 1:
        problems.append(f"env.max_walls={e['max_walls']}: must be <= {interior - 1} for env.size={e['size']} "
                        f"(the interior has {interior} cells)")
    if cfg["eval"]["envs"] is not None:
        try:
            eval_suite(cfg)
        except ValueError as err:
            problems.append(str(err))
    problems += add_problems(cfg, domain="maze", size=e["size"],
                             hint="env.size=15: the committed recipes/generators/maze15.pt; any size: python -m "
                                  "traced_rl.curriculum.add_teacher pretrain --out <file>")
    if loss["minibatches"] > c["num_envs"]:
        problems.append(f"loss.minibatches={loss['minibatches']}: must be <= collector.num_envs ({c['num_envs']}): "
                        "the maze student's minibatches are whole rows (one env's rollout)")
    return problems


#: every key of ``recipes/config/traced_maze.yaml``: its type and range
MAZE_SCHEMA = Schema("maze", merge_keys(COMMON_KEYS, {
    "env": {
        "size": Key(int, min=4, max=101),
        "max_steps": POSITIVE_INT,
        "view_size": Key(int, min=3, odd=True),
        "max_walls": POSITIVE_INT,
        "num_edits": POSITIVE_INT,
        "randomize_start_dir": Key(bool, null="the preset decides: reference true, paper false"),
        "clutter_draw": Key(str, choices=CLUTTER_DRAWS, null="the preset decides: reference adversary, paper distinct"),
    },
    "collector": {"num_envs": POSITIVE_INT, "rollout_length": POSITIVE_INT, "fused": Key(bool)},
    # the official code's --reject_unsolvable_seeds (off in its maze scripts): mazes only, a
    # BipedalWalker course is always passable
    "level_buffer": {"reject_unsolvable": Key(bool)},
    "agent": {"hidden_size": POSITIVE_INT,
              "heads": Key(list, item=POSITIVE_INT, null="the preset decides: paper [32, 32], reference [32]")},
    "eval": {"suite": Key(str, choices=MAZE_SUITES), "envs": Key(list, item=Key(str), null="the whole suite")},
    "logger": {"image_interval": COUNT},
    "sfl": {"pool": POSITIVE_INT, "keep": POSITIVE_INT, "episodes": POSITIVE_INT, "interval": POSITIVE_INT,
            "share": UNIT, "chunk": POSITIVE_INT},
    "paired": {"n_clutter": COUNT, "z_dim": COUNT, "lr": Key(float, min=0, min_open=True),
               "entropy_coef": Key(float, min=0), "epochs": POSITIVE_INT, "minibatches": POSITIVE_INT},
    "add": {"generator": Key(str, null="none: algo=add refuses to start without one"),
            "guidance_weight": Key(float, min=0), "alpha": Key(float, min=0, max=1, min_open=True),
            "num_bins": POSITIVE_INT, "sample_steps": POSITIVE_INT, "max_walls": POSITIVE_INT,
            "critic_capacity": POSITIVE_INT, "critic_batch": POSITIVE_INT, "critic_iterations": POSITIVE_INT,
            "critic_lr": Key(float, min=0, min_open=True), "critic_weight_decay": Key(float, min=0),
            "critic": Key(str, choices=tuple(CRITICS)), "critic_rows": Key(str, choices=CRITIC_ROWS)},
}), cross=(_across_keys,), legacy={"add.critic": "conv", "add.critic_rows": "raw",
                                    "env.clutter_draw": "distinct"})  # what runs before the keys had


def eval_suite(cfg: dict) -> dict:
    """The held-out mazes the recipe evaluates on: ``eval.suite``, restricted to ``eval.envs``
    when given (``ValueError`` naming ``eval.envs`` for unknown names)."""
    return suite_subset(cfg["eval"]["suite"], cfg["eval"].get("envs"), key="eval.envs")


def resolve_preset(cfg: dict) -> dict:
    """A copy of ``cfg`` with every ``null`` that the preset decides filled in."""
    return common.resolve_preset(cfg, PRESET_DEFAULTS)


def build_maze_agent(cfg: dict) -> MazeAgent:
    """The student of a maze config (``agent`` and ``env.view_size``), on ``cfg["device"]``;
    its initial weights come from the global torch RNG."""
    cfg = resolve_preset(cfg)
    return make_maze_agent(MazeAgentConfig(view_size=cfg["env"]["view_size"], hidden_size=cfg["agent"]["hidden_size"],
                                           heads=tuple(cfg["agent"]["heads"])), device=cfg["device"])


def maze_learnability_evaluator(cfg: dict, agent: MazeAgent):
    """SFL's success rates: the student plays the pool's levels in mazes of the training env's
    settings (its own envs, ``sfl.chunk`` episodes at a time); solved = the goal reached."""
    e, s = cfg["env"], cfg["sfl"]

    def make_env(num_envs: int, device, seed: int) -> MazeEnv:
        return MazeEnv(num_envs, e["size"], view_size=e["view_size"], max_steps=e["max_steps"],
                       randomize_start_dir=bool(e["randomize_start_dir"]), device=device, seed=seed)

    return learnability_evaluator(agent.actor_step, make_env, max_steps=e["max_steps"], solved_threshold=0.0,
                                  episodes=s["episodes"], chunk=s["chunk"], env_transforms=lambda: [agent.primer()],
                                  device=cfg["device"])


def _paired_teacher(cfg: dict, env, seed: int) -> PairedTeacher:
    """PAIRED's adversary (its own env, network and PPO) and antagonist (a second student of the
    same config with the same PPO settings, playing in the training env)."""
    e, c, p, device = cfg["env"], cfg["collector"], cfg["paired"], cfg["device"]
    adv_env = MazeAdversaryEnv(c["num_envs"], e["size"], n_clutter=p["n_clutter"], z_dim=p["z_dim"], device=device,
                               seed=seed)
    adversary = make_adversary_agent(e["size"], adv_env.num_steps, p["z_dim"], device=device)
    loss = cfg["loss"]
    adv_ppo = PPO(adversary.actor, adversary.critic, PPOConfig(
        gamma=loss["gamma"], lmbda=loss["lmbda"], epochs=p["epochs"], minibatches=p["minibatches"],
        minibatch_over="steps", clip_epsilon=loss["clip_epsilon"], clip_value=loss["clip_value"], lr=p["lr"],
        adam_eps=cfg["optim"]["adam_eps"], max_grad_norm=cfg["optim"]["max_grad_norm"], value_coef=loss["value_coef"],
        entropy_coef=p["entropy_coef"]))
    antagonist = build_maze_agent(cfg)
    ant_ppo = make_ppo(antagonist.actor, antagonist.critic, cfg["loss"], cfg["optim"], trunk=antagonist.trunk,
                       heads=(antagonist.actor_head, antagonist.critic_head))
    fused = MazeRollout(env, antagonist.actor_step) if c.get("fused", True) else None
    steps, ids = c["rollout_length"], torch.arange(c["num_envs"])

    def antagonist_rollout(levels):
        td = env.reset(levels=levels, level_ids=ids)
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            if fused is not None:
                return fused(steps, td)
            return env.rollout(steps, antagonist.actor, tensordict=td, break_when_any_done=False, auto_reset=False)

    return PairedTeacher(adv_env, adversary, adv_ppo, antagonist_rollout, ant_ppo, antagonist.operator)


def build_add_teacher(cfg: dict, seed: int) -> ADDTeacher:
    """ADD's teacher: the generator file of ``add.generator`` (checked by the schema), a fresh
    critic (its init from the global torch RNG) and the official maze settings (``add.*``)."""
    a = cfg["add"]
    diffusion = load_generator(a["generator"], domain="maze", size=cfg["env"]["size"], sample_steps=a["sample_steps"])
    critic = make_critic(a.get("critic", MAZE_SCHEMA.legacy["add.critic"]), diffusion.shape, a["num_bins"])
    return ADDTeacher(diffusion, critic, guidance_weight=a["guidance_weight"], alpha=a["alpha"],
                      max_walls=min(a["max_walls"], cfg["env"]["max_walls"] - 1), critic_capacity=a["critic_capacity"],
                      critic_batch=a["critic_batch"], critic_iterations=a["critic_iterations"],
                      critic_lr=a["critic_lr"], critic_weight_decay=a["critic_weight_decay"],
                      generator_digest=file_digest(a["generator"]), seed=seed,
                      critic_rows=a.get("critic_rows", MAZE_SCHEMA.legacy["add.critic_rows"]))


def build_maze_run(cfg: dict) -> MazeRun:
    """Everything a maze run needs, from the recipe config (``dict`` or ``DictConfig``).

    ``null`` values of ``agent.heads``, ``loss.bootstrap``, ``scores.reduction`` and
    ``env.randomize_start_dir`` follow ``preset`` (:data:`PRESET_DEFAULTS`), and so do the
    level buffer's switches (``level_buffer.replay_draws`` among them).
    """
    MAZE_SCHEMA.validate(cfg)
    cfg = resolve_preset(cfg)
    algo = cfg["algo"]
    spec = algorithm_spec(algo)
    seed, device = int(cfg["seed"]), cfg["device"]
    e, c, lb = cfg["env"], cfg["collector"], cfg["level_buffer"]
    torch.manual_seed(seed)
    agent = build_maze_agent(cfg)
    if cfg.get("precision") == "bf16":
        agent.lstm.low = torch.bfloat16  # the PPO update's matmuls over all steps (ResetLSTMFunction)
    env = TransformedEnv(MazeEnv(c["num_envs"], e["size"], view_size=e["view_size"], max_steps=e["max_steps"],
                                 randomize_start_dir=bool(e["randomize_start_dir"]), device=device, seed=seed),
                         Compose(InitTracker(), agent.primer()))
    ppo = make_ppo(agent.actor, agent.critic, cfg["loss"], cfg["optim"], trunk=agent.trunk,
                   heads=(agent.actor_head, agent.critic_head))
    if spec.generator == "clutter":
        generator = ClutterGenerator(e["size"], max_walls=e["max_walls"], draw=e["clutter_draw"], seed=seed + 1,
                                     device=device)
    else:
        generator = EmptyRoomGenerator(e["size"], seed=seed + 1, device=device)
    editor = MazeEditor(num_edits=e["num_edits"], seed=seed + 2, device=device) if spec.editor else None
    buffer = make_level_buffer(cfg, spec, seed + 3)
    # CENIE's state: the student's LSTM output (the recurrent hidden state, as CENIE's MiniGrid)
    novelty = make_novelty(cfg, spec, state_key="features", num_actions=NUM_ACTIONS, seed=seed + 4)
    regret = make_regret(cfg, spec, lambda: ImageTransitionModel(view_size=e["view_size"]).to(device), obs_key="image",
                         novelty=novelty)
    teacher = None
    if spec.teacher == "learnability":
        teacher = make_pool(cfg, spec, generator, maze_learnability_evaluator(cfg, agent), seed + 5)
    elif spec.teacher == "adversary":
        teacher = _paired_teacher(cfg, env, seed + 6)
    elif spec.teacher == "diffusion":
        teacher = build_add_teacher(cfg, seed + 7)
    loop = UEDLoop(env, agent.actor_step, ppo, algo=algo, generator=generator, editor=editor, buffer=buffer,
                   regret=regret, rollout_length=c["rollout_length"], num_parents=lb["num_parents"],
                   replay_draws=replay_draws(buffer),
                   defer_admissions=lb.get("defer_admissions", False), teacher=teacher,
                   rollout=MazeRollout(env, agent.actor_step) if c.get("fused", True) else None)
    return MazeRun(dict(cfg), env, agent, ppo, generator, editor, buffer, regret, loop)
