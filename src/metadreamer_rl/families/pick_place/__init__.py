"""Pick-Place: Meta-World's pick-place-v3 with goal-position variants (paper, appendix A)."""

from metadreamer_rl.families.pick_place.env import PickPlaceEnv
from metadreamer_rl.families.pick_place.task import PICK_PLACE

__all__ = ["PICK_PLACE", "PickPlaceEnv"]
