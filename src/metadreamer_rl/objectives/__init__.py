"""Losses: the encoder-decoder objective (and, later, PEARL's)."""

from metadreamer_rl.objectives.context_vae import ContextVAELoss, cluster_losses
from metadreamer_rl.objectives.source_mix import weighted_sources

__all__ = ["ContextVAELoss", "cluster_losses", "weighted_sources"]
