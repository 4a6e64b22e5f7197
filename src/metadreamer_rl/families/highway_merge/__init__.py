"""Highway-Merging v0 and v1 (paper, section 5.1 and appendix A).

The batched torch simulator; the highway-env reference backend is `reference` (imported on
demand, since it loads highway-env).
"""

from metadreamer_rl.families.highway_merge.env import (
    HighwayMergeEnv,
    HighwayMergeV0Env,
    HighwayMergeV1Env,
)
from metadreamer_rl.families.highway_merge.task import (
    HIGHWAY_MERGE_V0,
    HIGHWAY_MERGE_V1,
    SCENARIO,
)

__all__ = [
    "HIGHWAY_MERGE_V0",
    "HIGHWAY_MERGE_V1",
    "SCENARIO",
    "HighwayMergeEnv",
    "HighwayMergeV0Env",
    "HighwayMergeV1Env",
]
