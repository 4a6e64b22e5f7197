"""Complete runs (data, training, evaluation, figures) that recipes and reports call.

`VARIANTS` is the encoder-decoder run's ablations; the MetaDreamer run's data variants are
`METADREAMER_VARIANTS` (``metadreamer_rl.experiments.variants.VARIANTS``).
"""

from metadreamer_rl.experiments.encoder_decoder import (
    VARIANTS,
    EncoderDecoderRunConfig,
    run_encoder_decoder,
)
from metadreamer_rl.experiments.metadreamer import VARIANTS as METADREAMER_VARIANTS
from metadreamer_rl.experiments.metadreamer import MetaDreamerRunConfig, run_metadreamer

__all__ = [
    "METADREAMER_VARIANTS",
    "VARIANTS",
    "EncoderDecoderRunConfig",
    "MetaDreamerRunConfig",
    "run_encoder_decoder",
    "run_metadreamer",
]
