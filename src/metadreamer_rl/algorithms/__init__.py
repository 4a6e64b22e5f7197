"""Training loops, each resumable through ``state_dict`` / ``load_state_dict``."""

from metadreamer_rl.algorithms.encoder_decoder import EncoderDecoderConfig, EncoderDecoderTrainer
from metadreamer_rl.algorithms.maml import MAMLConfig, MAMLTrainer
from metadreamer_rl.algorithms.metadreamer import (
    MetaDreamerConfig,
    MetaDreamerTrainer,
    normalised_factors,
)
from metadreamer_rl.algorithms.pearl import PEARLConfig, PEARLTrainer
from metadreamer_rl.algorithms.trainer import MetaTrainer

__all__ = [
    "EncoderDecoderConfig",
    "EncoderDecoderTrainer",
    "MAMLConfig",
    "MAMLTrainer",
    "MetaDreamerConfig",
    "MetaDreamerTrainer",
    "MetaTrainer",
    "PEARLConfig",
    "PEARLTrainer",
    "normalised_factors",
]
