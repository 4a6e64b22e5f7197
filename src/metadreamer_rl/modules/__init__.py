"""Networks: context encoders, decoders, z-conditioned SAC agents and the latent providers."""

from metadreamer_rl.modules.actor_critic import (
    POLICY_LATENT,
    DetachLatent,
    SACObjective,
    make_discrete_sac_agent,
    make_sac_agent,
    make_sac_loss,
)
from metadreamer_rl.modules.decoders import ContextDecoder, decoder_module, make_decoder
from metadreamer_rl.modules.encoders import (
    AttentionContextEncoder,
    ContextEncoder,
    GRUContextEncoder,
    ProductOfGaussiansEncoder,
    context_encoder_module,
    make_context_encoder,
)
from metadreamer_rl.modules.latent import LatentContext, OnlinePosterior, OracleLatent

__all__ = [
    "POLICY_LATENT",
    "AttentionContextEncoder",
    "ContextDecoder",
    "ContextEncoder",
    "DetachLatent",
    "GRUContextEncoder",
    "LatentContext",
    "OnlinePosterior",
    "OracleLatent",
    "ProductOfGaussiansEncoder",
    "SACObjective",
    "context_encoder_module",
    "decoder_module",
    "make_context_encoder",
    "make_decoder",
    "make_discrete_sac_agent",
    "make_sac_agent",
    "make_sac_loss",
]
