"""metadreamer_rl: context-based meta-RL with latent-context and MDP imagination, on TorchRL.

Importing the package registers the single-task gymnasium environments
(``metadreamer_rl/Navigation2D-v0``, ``metadreamer_rl/CartPole-v0``).
"""

from metadreamer_rl.families import get_env_class, get_family, make_meta_env, register_family
from metadreamer_rl.families.single_task import register_gymnasium_envs
from metadreamer_rl.tasks import GenerativeFactor, TaskFamily, TaskSet, TaskSplits, make_splits

__version__ = "0.1.0"

__all__ = [
    "GenerativeFactor",
    "TaskFamily",
    "TaskSet",
    "TaskSplits",
    "get_env_class",
    "get_family",
    "make_meta_env",
    "make_splits",
    "register_family",
]

register_gymnasium_envs()
