"""Students: the paper's maze actor-critic (the shared PPO comes with the training loop)."""

from traced_rl.agents.maze import (
    MazeActorStep,
    MazeAgent,
    MazeAgentConfig,
    MazeEncoder,
    make_maze_agent,
)

__all__ = ["MazeActorStep", "MazeAgent", "MazeAgentConfig", "MazeEncoder", "make_maze_agent"]
