"""Real data: collection with exploration policies, and per-task replay."""

from metadreamer_rl.data.collection import collect_transitions
from metadreamer_rl.data.replay import TaskReplay

__all__ = ["TaskReplay", "collect_transitions"]
