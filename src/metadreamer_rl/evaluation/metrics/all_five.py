"""All five metrics of a trained encoder-decoder at once, as the report's Table 1 records them."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from metadreamer_rl import keys
from metadreamer_rl.evaluation.metrics.base import PolicyLike, device_of, seeded, window_posterior
from metadreamer_rl.evaluation.metrics.decoder import reconstruction_error, sci_error, sfi_error
from metadreamer_rl.evaluation.metrics.latent import disentanglement_score, intra_cluster_variance
from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.imagination.interpolation import active_dimensions, interpolate_latents
from metadreamer_rl.modules.decoders import ContextDecoder
from metadreamer_rl.modules.encoders import ContextEncoder
from metadreamer_rl.tasks import TaskSet

if TYPE_CHECKING:
    from metadreamer_rl.data.replay import TaskReplay

__all__ = ["evaluate_encoder_decoder"]


def evaluate_encoder_decoder(
    env_class: type[MetaEnv],
    encoder: ContextEncoder,
    decoder: ContextDecoder,
    replay: TaskReplay,
    tasks: TaskSet,
    *,
    context_length: int,
    fit_terminal_transitions: bool = True,
    windows_per_task: int = 8,
    imagination_steps: int | None = None,
    policy: PolicyLike = "random",
    num_train_batches: int = 200,
    num_test_batches: int = 100,
    pairs_per_batch: int = 16,
    interpolation_density: int = 4,
    max_imagined_latents: int = 64,
    rollouts_per_latent: int = 4,
    max_start_pool: int = 256,
    seed: int = 0,
) -> dict[str, Any]:
    """All five metrics of a trained encoder-decoder, as a flat JSON-ready dict.

    Real context: ``windows_per_task`` windows of each task in ``tasks`` from ``replay``.
    Disentanglement is scored on fresh tasks of the family (windows of ``context_length``).
    SCI uses up to ``max_imagined_latents`` latents interpolated (Eq. 2,
    `interpolate_latents`) between the tasks' mean latents on the active dimensions
    (`active_dimensions` of the context posteriors), started from the context's observations.

    Args:
        env_class: the family's batched env.
        encoder: the trained context encoder.
        decoder: the trained decoder.
        replay: real transitions of the meta-training tasks.
        tasks: those tasks (their ids select the replay's data; their factors are the truth).
        context_length: L, the windows the encoder was trained on.
        fit_terminal_transitions: whether the reconstruction error counts episode-ending
            transitions (`ContextVAELoss`'s option of the same name).
        windows_per_task: M, real windows per task.
        imagination_steps: imagined transitions per rollout (default: the context length).
        policy: the policy for collection and imagination.
        num_train_batches: see `disentanglement_score`.
        num_test_batches: see `disentanglement_score`.
        pairs_per_batch: see `disentanglement_score`.
        interpolation_density: D of Eq. 2 on every active dimension.
        max_imagined_latents: SCI uses at most this many imagined latents (a random subset).
        rollouts_per_latent: see `sci_error`.
        max_start_pool: SCI start states are drawn from at most this many context observations.
        seed: seeds every draw.

    Returns:
        ``disentanglement_score``, ``intra_cluster_variance``, ``reconstruction_error`` (with
        ``/transition`` and ``/reward``), ``sfi_error`` (with ``_var`` and ``/<factor>``),
        ``sci_error`` (with ``_var`` and ``/abs_error_var``; None with no active dimension)
        and ``sci_num_latents``.
    """
    if tasks.family.name != env_class.family.name:
        raise ValueError(
            f"tasks are of family {tasks.family.name!r}, the model's is {env_class.family.name!r}"
        )
    device = device_of(encoder)
    steps = imagination_steps or context_length
    with seeded(seed, device):
        context = replay.sample_context(windows_per_task, tasks.task_ids.tolist()).to(device)
    results: dict[str, Any] = {
        "disentanglement_score": disentanglement_score(
            env_class,
            encoder,
            num_train_batches=num_train_batches,
            num_test_batches=num_test_batches,
            pairs_per_batch=pairs_per_batch,
            context_length=context_length,
            exploration=policy,
            seed=seed,
            device=device,
        )
    }
    results |= intra_cluster_variance(context, encoder).to_dict("intra_cluster_variance")
    results |= reconstruction_error(
        encoder,
        decoder,
        context,
        fit_terminal_transitions=fit_terminal_transitions,
    ).to_dict("reconstruction_error")
    results |= sfi_error(
        env_class,
        encoder,
        decoder,
        context,
        tasks.factors,
        imagination_steps=steps,
        policy=policy,
        seed=seed,
        device=device,
    ).to_dict("sfi_error")

    with torch.no_grad():
        loc, scale = window_posterior(encoder, context)  # [N, M, Z]
    Z = loc.shape[-1]
    active = active_dimensions(loc.reshape(-1, Z), scale.reshape(-1, Z)).cpu()
    generator = torch.Generator().manual_seed(seed)
    imagined = (
        interpolate_latents(
            loc.mean(1).cpu(), active, density=interpolation_density, generator=generator
        ).latents
        if bool(active.any())
        else torch.zeros(0, Z)
    )
    if len(imagined) > max_imagined_latents:
        imagined = imagined[torch.randperm(len(imagined), generator=generator)]
        imagined = imagined[:max_imagined_latents]
    results["sci_num_latents"] = len(imagined)
    if len(imagined) == 0:
        results |= {"sci_error": None, "sci_error_var": None}
        return results
    observations = context.get(keys.OBSERVATION)
    observations = observations.reshape(-1, observations.shape[-1])
    pick = torch.randperm(len(observations), generator=generator)[:max_start_pool]
    pool = observations[pick.to(device)].expand(len(imagined), -1, -1)
    results |= sci_error(
        env_class,
        encoder,
        decoder,
        imagined,
        pool,
        imagination_steps=steps,
        rollouts_per_latent=rollouts_per_latent,
        policy=policy,
        active=active,
        seed=seed,
        device=device,
    ).to_dict("sci_error")
    return results
