"""Navigation-2D with goal-position variants (paper, appendix A)."""

from metadreamer_rl.families.navigation2d.env import Navigation2DEnv
from metadreamer_rl.families.navigation2d.physics import Navigation2DPhysics
from metadreamer_rl.families.navigation2d.task import NAVIGATION2D

__all__ = ["NAVIGATION2D", "Navigation2DEnv", "Navigation2DPhysics"]
