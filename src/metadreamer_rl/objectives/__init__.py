"""Losses: the encoder-decoder objective (and, later, PEARL's)."""

from metadreamer_rl.objectives.context_vae import ContextVAELoss, cluster_losses

__all__ = ["ContextVAELoss", "cluster_losses"]
