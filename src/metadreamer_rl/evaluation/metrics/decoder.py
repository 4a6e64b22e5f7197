"""Metrics 3 to 5, of the decoder: reconstruction error, SFI and SCI error of imagined data."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn

from metadreamer_rl import keys
from metadreamer_rl.evaluation.metrics.base import (
    MetricResult,
    PolicyLike,
    check_context,
    device_of,
    imagine,
    posterior_mean,
)
from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.modules.decoders import ContextDecoder
from metadreamer_rl.modules.encoders import ContextEncoder
from metadreamer_rl.objectives.context_vae import ContextVAELoss

__all__ = ["reconstruction_error", "sci_error", "sfi_error"]


# ---- 3. reconstruction error ---------------------------------------------------------------------
class _PosteriorMeanEncoder(nn.Module):
    """An encoder's posterior with zero scale, so `ContextVAELoss`'s sample is the mean."""

    def __init__(self, encoder: ContextEncoder) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, *context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, scale = self.encoder(*context)
        return loc, torch.zeros_like(scale)


def reconstruction_error(
    encoder: ContextEncoder,
    decoder: ContextDecoder,
    context: TensorDictBase,
    *,
    fit_terminal_transitions: bool = True,
) -> MetricResult:
    """Eq. 4 with unit weights, per transition, with the posterior mean as each window's z.

        ``E = mean_t ( ||p^T(s_t, a_t, z) - s_{t+1}||^2 + (p^R(s_t, a_t, z) - r_{t+1})^2 )``,
        ``z = E[q(z | tau)]`` of the window ``tau`` holding transition t.

    Computed by `ContextVAELoss` (its unweighted diagnostics) on a deterministic latent.

    Args:
        encoder: the context encoder.
        decoder: the decoder.
        context: real context windows ``[N, M, L]`` (``"task_id"`` is added if absent).
        fit_terminal_transitions: False leaves episode-ending transitions out of the
            next-state term, as a model trained that way does (`ContextVAELoss`).

    Returns:
        ``mean`` = E, with ``parts`` ``transition`` and ``reward`` (the two terms).
    """
    check_context(context)
    if keys.TASK_ID not in context:
        N, M, L = context.shape
        ids = torch.arange(N, device=context.device)[:, None, None].expand(N, M, L)
        context = context.clone(recurse=False).set(keys.TASK_ID, ids)
    loss = ContextVAELoss(
        _PosteriorMeanEncoder(encoder),
        decoder,
        fit_terminal_transitions=fit_terminal_transitions,
    )
    with torch.no_grad():
        out = loss(context)
    return MetricResult(
        mean=float(out["reconstruction_error"]),
        parts={
            "transition": float(out["transition_error"]),
            "reward": float(out["reward_error"]),
        },
    )


# ---- 4. SFI error --------------------------------------------------------------------------------
def sfi_error(
    env_class: type[MetaEnv],
    encoder: ContextEncoder,
    decoder: ContextDecoder,
    real_context: TensorDictBase,
    true_factors: torch.Tensor,
    *,
    imagination_steps: int = 32,
    policy: PolicyLike = "random",
    seed: int = 0,
    device: torch.device | str | None = None,
) -> MetricResult:
    """Speculated Factor values of Imaginary trajectories (SFI) error.

    For every real window ``tau`` of task i: ``z = E[q(z | tau)]``; the decoder imagines
    ``imagination_steps`` transitions ``tau~ ~ p(tau~ | z)`` (`ImaginedMetaEnv`, starting from
    real states of ``tau``, under ``policy``); the family's speculator infers factors
    ``g^ = speculate_factors(tau~)`` from them. With ``e_k = |g^_k - g_k|`` over all windows and
    factors k, the result is

        ``mean({e_k}) ± var({e_k})``  (population variance),

    in the factors' units (so factors of different units mix in the overall mean; see
    ``per_factor``). All windows are imagined in one batched env.

    Args:
        env_class: the family's batched env class.
        encoder: the context encoder.
        decoder: the decoder.
        real_context: real context windows ``[N, M, L]``.
        true_factors: ground-truth factors of the N tasks ``[N, K]``.
        imagination_steps: imagined transitions per window (also the imagined horizon).
        policy: the policy acting in imagination (an exploration kind or a TorchRL policy).
        seed: seeds start states and policy noise.
        device: where imagination runs (default: the decoder's device).

    Returns:
        ``mean``, ``var`` and ``per_factor`` (mean error of each factor, by name).
    """
    check_context(real_context, "real_context")
    N, M, _ = real_context.shape
    K = env_class.family.num_factors
    if true_factors.shape != (N, K):
        raise ValueError(
            f"true_factors must be [{N}, {K}] (one row per task of the context), got "
            f"{tuple(true_factors.shape)}"
        )
    device = torch.device(device) if device is not None else device_of(decoder)
    real_context = real_context.to(device)
    with torch.no_grad():
        latents = posterior_mean(encoder, real_context).reshape(N * M, -1)
    observations = real_context.get(keys.OBSERVATION)
    starts = observations.reshape(N * M, -1, observations.shape[-1])  # the window's own states
    imagined = imagine(
        env_class,
        decoder,
        latents,
        starts,
        steps=imagination_steps,
        policy=policy,
        seed=seed,
        device=device,
    )
    speculated = env_class.speculate_factors(imagined)  # [N * M, K]
    truth = true_factors.to(device=device, dtype=speculated.dtype).repeat_interleave(M, dim=0)
    error = (speculated - truth).abs()
    return MetricResult(
        mean=float(error.mean()),
        var=float(error.var(correction=0)),
        per_factor={
            name: float(error[:, k].mean()) for k, name in enumerate(env_class.family.factor_names)
        },
    )


# ---- 5. SCI error --------------------------------------------------------------------------------
def sci_error(
    env_class: type[MetaEnv],
    encoder: ContextEncoder,
    decoder: ContextDecoder,
    latents: torch.Tensor,
    start_observations: torch.Tensor,
    *,
    imagination_steps: int = 32,
    rollouts_per_latent: int = 4,
    policy: PolicyLike = "random",
    active: torch.Tensor | None = None,
    seed: int = 0,
    device: torch.device | str | None = None,
) -> MetricResult:
    """Speculated latent Context of Imaginary tasks (SCI) error.

    Each (interpolated) latent ``z`` is imagined ``R = rollouts_per_latent`` times,
    ``tau~ ~ p(tau~ | z)`` (`ImaginedMetaEnv` under ``policy``), and re-encoded from those
    imagined ``(s, a, r, s')`` tuples, ``z^ = E[q(z | tau~)]`` (last step). Then

        ``mean(|z^ - z|) ± var(z^)``,

    the mean taken over samples and latent dimensions, and ``var(z^)`` read as the spread of
    the re-encoded latent of one z over its R imaginations (population variance over the R,
    averaged over latents and dimensions; None when R = 1). Both use only the dimensions of
    ``active`` when it is given (inactive ones stay at the prior and carry no task), else all.

    Args:
        env_class: the family's batched env class.
        encoder: the context encoder.
        decoder: the decoder.
        latents: imaginary (e.g. interpolated) latents ``[n, Z]``.
        start_observations: real start states ``[n, S]`` or pools ``[n, P, S]``.
        imagination_steps: length of each imagined trajectory (the re-encoded context).
        rollouts_per_latent: R, imagined trajectories per latent.
        policy: the policy acting in imagination.
        active: bool ``[Z]``, the dimensions to score (see `active_dimensions`).
        seed: seeds start states and policy noise.
        device: where imagination runs (default: the decoder's device).

    Returns:
        ``mean``, ``var`` and ``parts["abs_error_var"]`` (the population variance of
        ``|z^ - z|``).
    """
    if not isinstance(latents, torch.Tensor) or latents.ndim != 2 or 0 in latents.shape:
        shape = tuple(latents.shape) if isinstance(latents, torch.Tensor) else type(latents)
        raise ValueError(f"latents must be [n, Z], got {shape}")
    n, Z = latents.shape
    if not isinstance(start_observations, torch.Tensor) or start_observations.shape[0] != n:
        raise ValueError(f"start_observations must be [{n}, S] or [{n}, P, S], one per latent")
    if rollouts_per_latent < 1:
        raise ValueError(f"rollouts_per_latent must be positive, got {rollouts_per_latent}")
    if active is None:
        active = torch.ones(Z, dtype=torch.bool)
    if active.shape != (Z,) or active.dtype != torch.bool or not bool(active.any()):
        raise ValueError(f"active must be a bool [{Z}] mask with at least one True")
    device = torch.device(device) if device is not None else device_of(decoder)
    R = rollouts_per_latent
    latents = latents.to(device)
    imagined = imagine(
        env_class,
        decoder,
        latents.repeat_interleave(R, dim=0),
        start_observations.to(device).repeat_interleave(R, dim=0),
        steps=imagination_steps,
        policy=policy,
        seed=seed,
        device=device,
    )
    with torch.no_grad():
        reencoded = posterior_mean(encoder, imagined).reshape(n, R, Z)
    dims = active.to(device)
    error = (reencoded - latents[:, None, :]).abs()[..., dims]
    var = float(reencoded[..., dims].var(dim=1, correction=0).mean()) if R > 1 else None
    return MetricResult(
        mean=float(error.mean()), var=var, parts={"abs_error_var": float(error.var(correction=0))}
    )
