"""Metrics 1 and 2, of the latent space: disentanglement score and intra-cluster variance."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn

from metadreamer_rl.data.collection import collect_transitions
from metadreamer_rl.evaluation.metrics.base import (
    MetricResult,
    PolicyLike,
    check_context,
    device_of,
    posterior_mean,
)
from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.modules.encoders import ContextEncoder
from metadreamer_rl.objectives.context_vae import cluster_losses
from metadreamer_rl.tasks import TaskSet

__all__ = ["disentanglement_score", "intra_cluster_variance"]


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
    device = torch.device(device) if device is not None else device_of(encoder)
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
        check_context(source)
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
