"""Training loops, each resumable through ``state_dict`` / ``load_state_dict``."""

from metadreamer_rl.algorithms.encoder_decoder import EncoderDecoderConfig, EncoderDecoderTrainer
from metadreamer_rl.algorithms.loop import Every, train_until
from metadreamer_rl.algorithms.maml import MAMLConfig, MAMLTrainer
from metadreamer_rl.algorithms.metadreamer import (
    MetaDreamerConfig,
    MetaDreamerTrainer,
    normalised_factors,
)
from metadreamer_rl.algorithms.pearl import PEARLConfig, PEARLTrainer
from metadreamer_rl.algorithms.recurrent_sac import RecurrentSACConfig, RecurrentSACTrainer
from metadreamer_rl.algorithms.trainer import MetaTrainer, Trainer

__all__ = [
    "EncoderDecoderConfig",
    "EncoderDecoderTrainer",
    "Every",
    "MAMLConfig",
    "MAMLTrainer",
    "MetaDreamerConfig",
    "MetaDreamerTrainer",
    "MetaTrainer",
    "PEARLConfig",
    "PEARLTrainer",
    "RecurrentSACConfig",
    "RecurrentSACTrainer",
    "Trainer",
    "normalised_factors",
    "train_until",
]
