"""The five encoder-generative model metrics of the paper's appendix, for any task family.

Each reads only the family contract: its `TaskFamily`, ``is_terminal`` and ``speculate_factors``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import InitTracker, TransformedEnv

from metadreamer_rl import keys
from metadreamer_rl.data.collection import collect_transitions
from metadreamer_rl.data.exploration import ExplorationKind, make_exploration_policy
from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.imagination.imagined_env import ImaginedMetaEnv
from metadreamer_rl.imagination.interpolation import active_dimensions, interpolate_latents
from metadreamer_rl.modules.decoders import ContextDecoder
from metadreamer_rl.modules.encoders import ContextEncoder
from metadreamer_rl.objectives.context_vae import ContextVAELoss, cluster_losses
from metadreamer_rl.tasks import TaskSet

if TYPE_CHECKING:
    from metadreamer_rl.data.replay import TaskReplay

__all__ = [
    "MetricResult",
    "disentanglement_score",
    "evaluate_encoder_decoder",
    "intra_cluster_variance",
    "posterior_mean",
    "reconstruction_error",
    "sci_error",
    "sfi_error",
    "window_posterior",
]

PolicyLike = TensorDictModuleBase | ExplorationKind


@dataclass(frozen=True)
class MetricResult:
    """One metric: its value, its spread where the paper gives one, and its parts.

    Attributes:
        mean: the metric's value.
        var: the spread reported with it (``mean ± var`` in the paper's table), or None where
            the metric has none.
        per_factor: the metric per generative factor (SFI), keyed by factor name.
        parts: named components (e.g. the transition and reward terms of the reconstruction).
    """

    mean: float
    var: float | None = None
    per_factor: dict[str, float] | None = None
    parts: dict[str, float] | None = None

    def to_dict(self, name: str) -> dict[str, float]:
        """Flat entries ``name``, ``name_var``, ``name/<factor>`` and ``name/<part>``."""
        out = {name: self.mean}
        if self.var is not None:
            out[f"{name}_var"] = self.var
        for key, value in {**(self.per_factor or {}), **(self.parts or {})}.items():
            out[f"{name}/{key}"] = value
        return out


# ---- shared pieces -------------------------------------------------------------------------------
def window_posterior(
    encoder: ContextEncoder, context: TensorDictBase
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior ``loc, scale`` ``[..., Z]`` of each context window ``[..., L]`` (last step).

    Reads ``"observation"``, ``"action"``, ``("next", "reward")`` and
    ``("next", "observation")``, the tuples the encoders are trained on.
    """
    loc, scale = encoder(
        context.get(keys.OBSERVATION),
        context.get(keys.ACTION),
        context.get((keys.NEXT, keys.REWARD)),
        context.get((keys.NEXT, keys.OBSERVATION)),
    )
    return loc[..., -1, :], scale[..., -1, :]


def posterior_mean(encoder: ContextEncoder, context: TensorDictBase) -> torch.Tensor:
    """Posterior mean ``[..., Z]`` of each context window ``[..., L]`` (see `window_posterior`)."""
    return window_posterior(encoder, context)[0]


def _check_context(context: TensorDictBase, name: str = "context") -> None:
    if not isinstance(context, TensorDictBase) or context.ndim != 3:
        shape = tuple(context.shape) if isinstance(context, TensorDictBase) else type(context)
        raise ValueError(f"{name} must be a tensordict of windows [N, M, L], got {shape}")


def _device_of(module: nn.Module, default: torch.device | str = "cpu") -> torch.device:
    param = next(iter(module.parameters()), None)
    return param.device if param is not None else torch.device(default)


@contextlib.contextmanager
def _seeded(seed: int, device: torch.device) -> Iterator[None]:
    """Seeds torch's global RNG for the block and restores it afterwards."""
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield


def _imagine(
    env_class: type[MetaEnv],
    decoder: ContextDecoder,
    latents: torch.Tensor,
    start_observations: torch.Tensor,
    *,
    steps: int,
    policy: PolicyLike,
    seed: int,
    device: torch.device,
) -> TensorDictBase:
    """``steps`` imagined transitions per latent ``[n, steps]``; ended episodes restart."""
    env = ImaginedMetaEnv(
        env_class, decoder, latents, start_observations, horizon=steps, device=device, seed=seed
    )
    if isinstance(policy, str):
        policy = make_exploration_policy(env.action_spec, policy)
    with _seeded(seed, env.device):
        # InitTracker marks episode starts for stateful policies (e.g. "ou" exploration).
        return TransformedEnv(env, InitTracker()).rollout(
            steps, policy=policy, break_when_any_done=False
        )


# ---- 1. disentanglement score --------------------------------------------------------------------
def disentanglement_score(
    env_class: type[MetaEnv],
    encoder: ContextEncoder,
    *,
    num_train_batches: int = 200,
    num_test_batches: int = 100,
    pairs_per_batch: int = 16,
    context_length: int = 32,
    exploration: PolicyLike = "random",
    weight_decay: float = 1e-4,
    seed: int = 0,
    device: torch.device | str | None = None,
) -> float:
    """The paper's modified Higgins et al. (2017) disentanglement metric.

    For each batch b: a factor ``k_b ~ Unif{1..K}``; for ``l = 1..L`` a base task drawn
    uniformly from the family's ranges and a second one equal to it except factor ``k_b``,
    redrawn (all factors fixed but the chosen one). One context window ``tau_1^l, tau_2^l`` of
    each task is collected, ``z_i^l = E[q(z | tau_i^l)]``, and

        ``z_diff^b = (1 / L) sum_l |z_1^l - z_2^l|``.

    A low-capacity linear classifier ``softmax(W z_diff + c)`` (Z -> K, L-BFGS on the
    cross-entropy plus ``weight_decay ||W||^2``) is fit to predict ``k_b`` on the training
    batches; its accuracy on the held-out batches is the score. The tasks of all batches are
    collected in one batched env. Deterministic given ``seed``.

    Args:
        env_class: the family's batched env class.
        encoder: the context encoder to score.
        num_train_batches: batches the classifier is fit on.
        num_test_batches: held-out batches it is scored on.
        pairs_per_batch: L, task pairs averaged per batch.
        context_length: transitions per context window.
        exploration: policy collecting the windows (an exploration kind or a TorchRL policy).
        weight_decay: L2 penalty on the classifier's weights.
        seed: seeds task sampling, collection and the classifier.
        device: where the envs run; the encoder must live there (default: its device).

    Returns:
        Test accuracy in [0, 1]; chance is ``1 / K``.
    """
    if min(num_train_batches, num_test_batches, pairs_per_batch, context_length) < 1:
        raise ValueError(
            "num_train_batches, num_test_batches, pairs_per_batch and context_length must be "
            f"positive, got {num_train_batches}, {num_test_batches}, {pairs_per_batch}, "
            f"{context_length}"
        )
    device = torch.device(device) if device is not None else _device_of(encoder)
    family = env_class.family
    K, L = family.num_factors, pairs_per_batch
    num_batches = num_train_batches + num_test_batches
    generator = torch.Generator().manual_seed(seed)
    low, width = family.low(), family.high() - family.low()

    chosen = torch.randint(K, (num_batches,), generator=generator)  # k_b
    base = low + torch.rand(num_batches, L, K, generator=generator) * width
    redrawn = low + torch.rand(num_batches, L, K, generator=generator) * width
    vary = nn.functional.one_hot(chosen, K).bool()[:, None, :]  # [batches, 1, K]
    other = torch.where(vary, redrawn, base)
    pairs = torch.stack([base, other], dim=2)  # [batches, L, 2, K]
    tasks = TaskSet(family, pairs.reshape(-1, K), split="disentanglement", seed=seed)

    context = collect_transitions(
        tasks, steps=context_length, policy=exploration, seed=seed, device=device
    )
    with torch.no_grad():
        z = posterior_mean(encoder, context).cpu()  # [batches * L * 2, Z]
    z = z.reshape(num_batches, L, 2, -1)
    z_diff = (z[:, :, 0] - z[:, :, 1]).abs().mean(1).double()  # [batches, Z]
    return _linear_probe_accuracy(
        z_diff[:num_train_batches],
        chosen[:num_train_batches],
        z_diff[num_train_batches:],
        chosen[num_train_batches:],
        num_classes=K,
        weight_decay=weight_decay,
    )


def _linear_probe_accuracy(
    train_x: torch.Tensor,
    train_y: torch.Tensor,
    test_x: torch.Tensor,
    test_y: torch.Tensor,
    *,
    num_classes: int,
    weight_decay: float,
) -> float:
    """Fits a softmax linear classifier (zero init, full-batch L-BFGS) and scores it."""
    if not bool(torch.isfinite(train_x).all() and torch.isfinite(test_x).all()):
        raise FloatingPointError("the encoder returned non-finite latent means")
    # One global scale (not per feature) conditions the fit without inflating the near-zero
    # differences of inactive dimensions to unit size.
    scale = train_x.abs().mean().clamp_min(1e-12)
    train_x, test_x = train_x / scale, test_x / scale
    classifier = nn.Linear(train_x.shape[-1], num_classes, dtype=train_x.dtype)
    nn.init.zeros_(classifier.weight)
    nn.init.zeros_(classifier.bias)
    optimizer = torch.optim.LBFGS(
        classifier.parameters(), max_iter=500, tolerance_grad=1e-9, line_search_fn="strong_wolfe"
    )

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        loss = nn.functional.cross_entropy(classifier(train_x), train_y)
        loss = loss + weight_decay * classifier.weight.square().sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        optimizer.step(closure)
    with torch.no_grad():
        predicted = classifier(test_x).argmax(-1)
    return float((predicted == test_y).double().mean())


# ---- 2. intra-cluster variance -------------------------------------------------------------------
def intra_cluster_variance(
    source: torch.Tensor | TensorDictBase, encoder: ContextEncoder | None = None
) -> MetricResult:
    """The intra-cluster term of Eq. 5: same-task consistency of task inference.

        ``L_intra = (1 / N) sum_i (1 / M) sum_m d_2(z^(i),m, zbar^(i))``,
        ``zbar^(i) = (1 / M) sum_m z^(i),m``,

    with ``d_2`` the Euclidean distance and ``z^(i),m`` the posterior mean of window m of task
    i (Eq. 5 sums over tasks; like `cluster_losses`, which computes it, we average).

    Args:
        source: latents ``[N, M, Z]`` (N tasks, M windows each), or context windows
            ``[N, M, L]`` to encode with ``encoder``.
        encoder: needed when ``source`` is a context.

    Returns:
        ``mean`` = L_intra; ``var`` is None (the loss gives only the average over tasks).
    """
    if isinstance(source, TensorDictBase):
        _check_context(source)
        if encoder is None:
            raise ValueError("intra_cluster_variance of a context needs the encoder")
        with torch.no_grad():
            source = posterior_mean(encoder, source)
    if not isinstance(source, torch.Tensor) or source.ndim != 3 or 0 in source.shape:
        shape = tuple(source.shape) if isinstance(source, torch.Tensor) else type(source)
        raise ValueError(f"latents must be [N, M, Z] (tasks, windows, latent), got {shape}")
    N, M, Z = source.shape
    task_ids = torch.arange(N, device=source.device).repeat_interleave(M)
    intra, _ = cluster_losses(source.reshape(N * M, Z), task_ids, sigma=0.0)
    return MetricResult(mean=float(intra))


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
    _check_context(context)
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
    _check_context(real_context, "real_context")
    N, M, _ = real_context.shape
    K = env_class.family.num_factors
    if true_factors.shape != (N, K):
        raise ValueError(
            f"true_factors must be [{N}, {K}] (one row per task of the context), got "
            f"{tuple(true_factors.shape)}"
        )
    device = torch.device(device) if device is not None else _device_of(decoder)
    real_context = real_context.to(device)
    with torch.no_grad():
        latents = posterior_mean(encoder, real_context).reshape(N * M, -1)
    observations = real_context.get(keys.OBSERVATION)
    starts = observations.reshape(N * M, -1, observations.shape[-1])  # the window's own states
    imagined = _imagine(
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
    device = torch.device(device) if device is not None else _device_of(decoder)
    R = rollouts_per_latent
    latents = latents.to(device)
    imagined = _imagine(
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


# ---- all five ------------------------------------------------------------------------------------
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
    device = _device_of(encoder)
    steps = imagination_steps or context_length
    with _seeded(seed, device):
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
