"""Meta-imagination (Eq. 2): imaginary task latents interpolated between real ones.

On each active latent dimension the real tasks' latent values are sorted into instances (values
closer than a tolerance are one instance, as tasks that share a factor value land together);
between each pair of neighbouring instances, ``D + 1`` points ``lambda z_(i-1) + (1 - lambda)
z_i`` with ``lambda = j / D + eps`` are taken. Dimensions are combined by Cartesian product;
inactive dimensions stay at the prior mean, 0. Which dimensions are active (the map f of the
paper) is read off the learned posteriors, never set by hand.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch

from metadreamer_rl.modules.encoders import latent_prior_kl

__all__ = ["ImaginedLatents", "active_dimensions", "interpolate_latents", "latent_instances"]

ImaginaryKind = Literal["recombined", "hybrid", "interpolated"]
KINDS: tuple[ImaginaryKind, ...] = ("recombined", "hybrid", "interpolated")


def active_dimensions(
    loc: torch.Tensor, scale: torch.Tensor, *, kl_threshold: float = 0.1
) -> torch.Tensor:
    """Latent dimensions that carry task information: bool ``[Z]``.

    A dimension is active when its mean KL to the prior, over the given posteriors ``[N, Z]``
    (one or more per task), exceeds ``kl_threshold`` nats; an inactive one stays at N(0, 1)
    whatever the task.
    """
    if loc.shape != scale.shape or loc.ndim != 2:
        raise ValueError(f"loc and scale must both be [N, Z], got {loc.shape} and {scale.shape}")
    return latent_prior_kl(loc, scale).mean(0) > kl_threshold


def latent_instances(values: torch.Tensor, *, tolerance: float) -> torch.Tensor:
    """Sorted distinct values of one latent dimension ``[N]``, merging runs closer than tolerance.

    Each instance is the mean of the values merged into it.
    """
    ordered = values.sort().values
    groups = torch.cat(
        [ordered.new_zeros(1, dtype=torch.long), (ordered.diff() > tolerance).long()]
    )
    group = groups.cumsum(0)
    counts = torch.bincount(group).to(values.dtype)
    return torch.zeros_like(counts).index_add(0, group, ordered) / counts


@dataclass(frozen=True)
class ImaginedLatents:
    """Imaginary task latents and what kind each one is.

    Attributes:
        latents: ``[n, Z]``.
        kinds: the kind of each row (``"recombined"``, ``"hybrid"`` or ``"interpolated"``).
    """

    latents: torch.Tensor
    kinds: tuple[ImaginaryKind, ...]

    def of_kind(self, kind: ImaginaryKind) -> torch.Tensor:
        """The latents of one kind, ``[n_kind, Z]``."""
        if kind not in KINDS:
            raise ValueError(f"unknown kind {kind!r}; choose one of {KINDS}")
        rows = [i for i, k in enumerate(self.kinds) if k == kind]
        return self.latents[rows]

    def __len__(self) -> int:
        return len(self.latents)


def interpolate_latents(
    task_latents: torch.Tensor,
    active: torch.Tensor,
    *,
    density: int | Sequence[int] = 4,
    noise: float = 0.01,
    tolerance: float = 0.1,
    kinds: Sequence[ImaginaryKind] = KINDS,
    generator: torch.Generator | None = None,
) -> ImaginedLatents:
    """Imaginary latents of Eq. 2 from the real tasks' latent means.

    Args:
        task_latents: one latent mean per real task, ``[N, Z]``.
        active: bool ``[Z]``, the active dimensions (see `active_dimensions`).
        density: D_k, interpolation steps between neighbouring instances, per active dimension
            or one for all.
        noise: standard deviation of the small noise eps added to each interior lambda (the end
            points lambda = 0 and 1 stay the real instance values).
        tolerance: latent values closer than this are one instance (see `latent_instances`).
        kinds: which kinds of imaginary task to return: ``"recombined"`` (every active dimension
            at a real instance value, in a combination no real task has), ``"hybrid"`` (some
            real, some interpolated) and ``"interpolated"`` (every one interpolated).
        generator: for the noise.

    Returns:
        The imaginary latents with their kinds, in Cartesian-product order.

    Example:
        >>> z = torch.tensor([[0.0, -1.0, 0.0], [1.0, 1.0, 0.0]])
        >>> out = interpolate_latents(z, torch.tensor([True, True, False]), density=2, noise=0)
        >>> out.of_kind("interpolated")  # the centre: both active dims at lambda = 1/2
        tensor([[0.5000, 0.0000, 0.0000]])
    """
    if task_latents.ndim != 2 or active.shape != task_latents.shape[-1:]:
        raise ValueError(
            f"task_latents must be [N, Z] and active [Z], got {tuple(task_latents.shape)} "
            f"and {tuple(active.shape)}"
        )
    unknown = set(kinds) - set(KINDS)
    if unknown:
        raise ValueError(f"unknown kinds {sorted(unknown)}; choose from {KINDS}")
    dims = active.nonzero().flatten().tolist()
    if not dims:
        raise ValueError("no active latent dimension: the encoder has not learned any task factor")
    densities = [density] * len(dims) if isinstance(density, int) else list(density)
    if len(densities) != len(dims) or min(densities) < 1:
        raise ValueError(f"need one density >= 1 per active dimension ({len(dims)}), got {density}")

    # Per active dimension: candidate values, whether each is a real instance, and its index.
    axes: list[list[tuple[float, bool, int]]] = []
    for dim, D in zip(dims, densities, strict=True):
        instances = latent_instances(task_latents[:, dim], tolerance=tolerance)
        axis = [(instances[0].item(), True, 0)]
        for i in range(1, len(instances)):
            for j in range(1, D + 1):  # j = 0 is the previous instance, already listed
                lam = 1.0 - j / D  # weight of z_(i-1); j = D reaches z_i
                real = j == D
                if not real and noise > 0:
                    eps = noise * torch.randn((), generator=generator).item()
                    lam = min(max(lam + eps, 0.0), 1.0)
                value = lam * instances[i - 1].item() + (1 - lam) * instances[i].item()
                axis.append((value, real, i if real else -1))
        axes.append(axis)

    # Real combinations: the instance index of every real task on every active dimension.
    real_combos = set()
    for row in task_latents:
        combo = []
        for dim, axis in zip(dims, axes, strict=True):
            reals = [(abs(v - row[dim].item()), idx) for v, is_real, idx in axis if is_real]
            combo.append(min(reals)[1])
        real_combos.add(tuple(combo))

    rows, row_kinds = [], []
    for combo in itertools.product(*axes):
        n_real = sum(is_real for _, is_real, _ in combo)
        if n_real == len(combo):
            if tuple(idx for _, _, idx in combo) in real_combos:
                continue  # that task is real, not imagined
            kind = "recombined"
        elif n_real == 0:
            kind = "interpolated"
        else:
            kind = "hybrid"
        if kind in kinds:
            latent = task_latents.new_zeros(task_latents.shape[-1])
            latent[dims] = torch.tensor([v for v, _, _ in combo], dtype=task_latents.dtype)
            rows.append(latent)
            row_kinds.append(kind)
    latents = torch.stack(rows) if rows else task_latents.new_zeros(0, task_latents.shape[-1])
    return ImaginedLatents(latents, tuple(row_kinds))
