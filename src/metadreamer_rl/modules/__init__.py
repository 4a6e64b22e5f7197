"""Networks: context encoders and decoders (plain modules plus tensordict factories)."""

from metadreamer_rl.modules.decoders import ContextDecoder, decoder_module, make_decoder
from metadreamer_rl.modules.encoders import (
    ContextEncoder,
    context_encoder_module,
    make_context_encoder,
)

__all__ = [
    "ContextDecoder",
    "ContextEncoder",
    "context_encoder_module",
    "decoder_module",
    "make_context_encoder",
    "make_decoder",
]
