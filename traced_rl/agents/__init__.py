"""Students: the paper's maze and BipedalWalker actor-critics, and the one PPO (``ppo.py``)."""

from traced_rl.agents.bipedal import BipedalAgent, BipedalAgentConfig, make_bipedal_agent
from traced_rl.agents.maze import (
    MazeActorStep,
    MazeAgent,
    MazeAgentConfig,
    MazeEncoder,
    make_maze_agent,
)

__all__ = ["BipedalAgent", "BipedalAgentConfig", "MazeActorStep", "MazeAgent", "MazeAgentConfig", "MazeEncoder",
           "make_bipedal_agent", "make_maze_agent"]
