"""Training loops, each resumable through ``state_dict`` / ``load_state_dict``."""

from metadreamer_rl.algorithms.encoder_decoder import EncoderDecoderConfig, EncoderDecoderTrainer

__all__ = ["EncoderDecoderConfig", "EncoderDecoderTrainer"]
