"""Collectors: real and imagined experience, tagged by source, for the policy's replay buffers."""

from metadreamer_rl.collectors.mixed_source import SOURCE_DTYPE, MixedSourceCollector, Source
from metadreamer_rl.collectors.real_workers import TaskLatents
from metadreamer_rl.collectors.worker_posterior import LastTransition, PolicyPosterior
from metadreamer_rl.modules.latent import LatentContext, OnlinePosterior, OracleLatent

__all__ = [
    "SOURCE_DTYPE",
    "LastTransition",
    "LatentContext",
    "MixedSourceCollector",
    "OnlinePosterior",
    "OracleLatent",
    "PolicyPosterior",
    "Source",
    "TaskLatents",
]
