"""Training loops, each resumable through ``state_dict`` / ``load_state_dict``."""

from metadreamer_rl.algorithms.encoder_decoder import EncoderDecoderConfig, EncoderDecoderTrainer
from metadreamer_rl.algorithms.metadreamer import (
    MetaDreamerConfig,
    MetaDreamerTrainer,
    normalised_factors,
)

__all__ = [
    "EncoderDecoderConfig",
    "EncoderDecoderTrainer",
    "MetaDreamerConfig",
    "MetaDreamerTrainer",
    "normalised_factors",
]
