"""The MiniGrid-style maze domain: levels, a batched TorchRL env, generators, editor, held-out suite."""

from traced_rl.envs.maze.env import NUM_ACTIONS, Actions, MazeEnv
from traced_rl.envs.maze.generators import (
    ClutterGenerator,
    EmptyRoomGenerator,
    MazeEditor,
    make_generator,
)
from traced_rl.envs.maze.level import MazeLevel, parse_layout, unsolvable_length

__all__ = [
    "Actions",
    "ClutterGenerator",
    "EmptyRoomGenerator",
    "MazeEditor",
    "MazeEnv",
    "MazeLevel",
    "NUM_ACTIONS",
    "make_generator",
    "parse_layout",
    "unsolvable_length",
]
