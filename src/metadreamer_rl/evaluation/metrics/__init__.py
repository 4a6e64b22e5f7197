"""The five encoder-generative model metrics of the paper's appendix, for any task family.

Each reads only the family contract: its `TaskFamily`, ``is_terminal`` and ``speculate_factors``.

One module per group: `latent` (1. disentanglement score, 2. intra-cluster variance), `decoder`
(3. reconstruction error, 4. SFI error, 5. SCI error), `all_five` (`evaluate_encoder_decoder`)
and `base` (what they share).
"""

from metadreamer_rl.evaluation.metrics.all_five import evaluate_encoder_decoder
from metadreamer_rl.evaluation.metrics.base import MetricResult, posterior_mean, window_posterior
from metadreamer_rl.evaluation.metrics.decoder import reconstruction_error, sci_error, sfi_error
from metadreamer_rl.evaluation.metrics.latent import disentanglement_score, intra_cluster_variance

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
