"""Networks: context encoders, decoders and z-conditioned SAC agents (with factories)."""

from metadreamer_rl.modules.actor_critic import (
    SACObjective,
    make_discrete_sac_agent,
    make_sac_agent,
    make_sac_loss,
)
from metadreamer_rl.modules.decoders import ContextDecoder, decoder_module, make_decoder
from metadreamer_rl.modules.encoders import (
    ContextEncoder,
    context_encoder_module,
    make_context_encoder,
)

__all__ = [
    "ContextDecoder",
    "ContextEncoder",
    "SACObjective",
    "context_encoder_module",
    "decoder_module",
    "make_context_encoder",
    "make_decoder",
    "make_discrete_sac_agent",
    "make_sac_agent",
    "make_sac_loss",
]
