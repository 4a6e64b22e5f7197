"""Evaluation: the appendix's encoder-generative model metrics and meta-test adaptation."""

from metadreamer_rl.evaluation.adaptation import (
    AdaptationResult,
    evaluate_fixed_latents,
    meta_test,
)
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
    "AdaptationResult",
    "MetricResult",
    "disentanglement_score",
    "evaluate_encoder_decoder",
    "evaluate_fixed_latents",
    "intra_cluster_variance",
    "meta_test",
    "posterior_mean",
    "reconstruction_error",
    "sci_error",
    "sfi_error",
    "window_posterior",
]
