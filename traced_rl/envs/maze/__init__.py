"""The MiniGrid-style maze domain: levels, a batched TorchRL env, generators, editor, PAIRED's adversary env, held-out suites."""

from traced_rl.envs.maze.adversary import MazeAdversaryEnv
from traced_rl.envs.maze.env import NUM_ACTIONS, Actions, MazeEnv
from traced_rl.envs.maze.generators import (
    CLUTTER_DRAWS,
    ClutterGenerator,
    EmptyRoomGenerator,
    MazeEditor,
    make_generator,
)
from traced_rl.envs.maze.level import MazeLevel, parse_layout, unsolvable_length
from traced_rl.envs.maze.suite import SUITES, HeldOutMaze, get_maze, load_suite

__all__ = [
    "Actions",
    "CLUTTER_DRAWS",
    "ClutterGenerator",
    "EmptyRoomGenerator",
    "HeldOutMaze",
    "MazeAdversaryEnv",
    "MazeEditor",
    "MazeEnv",
    "MazeLevel",
    "NUM_ACTIONS",
    "SUITES",
    "get_maze",
    "load_suite",
    "make_generator",
    "parse_layout",
    "unsolvable_length",
]
