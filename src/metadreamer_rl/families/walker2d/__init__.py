"""Walker-2D with gravity and goal-velocity variants (paper, appendix A)."""

from metadreamer_rl.families.walker2d.env import Walker2DEnv
from metadreamer_rl.families.walker2d.reward import goal_velocity_reward, is_healthy
from metadreamer_rl.families.walker2d.task import WALKER2D

__all__ = ["WALKER2D", "Walker2DEnv", "goal_velocity_reward", "is_healthy"]
