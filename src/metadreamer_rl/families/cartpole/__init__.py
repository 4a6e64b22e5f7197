"""CartPole with gravity and force-magnitude variants (paper, appendix A)."""

from metadreamer_rl.families.cartpole.env import CartPoleEnv
from metadreamer_rl.families.cartpole.physics import CartPolePhysics, cartpole_step, shaped_reward
from metadreamer_rl.families.cartpole.task import CARTPOLE

__all__ = ["CARTPOLE", "CartPoleEnv", "CartPolePhysics", "cartpole_step", "shaped_reward"]
