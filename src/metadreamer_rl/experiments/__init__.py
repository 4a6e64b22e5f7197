"""Complete runs (data, training, evaluation, figures) that recipes and reports call."""

from metadreamer_rl.experiments.encoder_decoder import (
    VARIANTS,
    EncoderDecoderRunConfig,
    run_encoder_decoder,
)

__all__ = ["VARIANTS", "EncoderDecoderRunConfig", "run_encoder_decoder"]
