"""Evaluation: the appendix's encoder-generative model metrics."""

from metadreamer_rl.evaluation.metrics import (
    MetricResult,
    disentanglement_score,
    evaluate_encoder_decoder,
    intra_cluster_variance,
    posterior_mean,
    reconstruction_error,
    sci_error,
    sfi_error,
    window_posterior,
)

__all__ = [
    "MetricResult",
    "disentanglement_score",
    "evaluate_encoder_decoder",
    "intra_cluster_variance",
    "posterior_mean",
    "reconstruction_error",
    "sci_error",
    "sfi_error",
    "window_posterior",
]
