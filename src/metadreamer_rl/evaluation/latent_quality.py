"""How well the latents a run acts on describe its tasks, measured inside the run.

`latent_quality` takes the z of the training tasks, the z meta-test ended with on held-out
tasks and, optionally, the held-out tasks' own z (their posterior from plenty of their own
data), and reports:

* ``readout_error``: an affine read-out of the factors from z, fitted on the training tasks by
  least squares, applied to the held-out meta-test z; the mean Euclidean error in normalised
  factor units (every factor mapped to [-1, 1] over its range), so families compare.
* ``readout_error_mean``: the same error of predicting every held-out task as the training
  tasks' mean factors: a read-out above it knows nothing of the held-out tasks.
* ``latent_gap``: the mean distance from each held-out task's meta-test z to its own z, over
  the mean distance between training tasks' z (0: meta-test lands on the task; about 1: as far
  off as another task).

`task_identification` asks of training tasks what memorisation gets wrong: does the z inferred
from a fresh episode of a task lie nearer that task's stored-context z than any other's?
"""

from __future__ import annotations

import torch

from metadreamer_rl.modules.latent import normalised_factors
from metadreamer_rl.tasks import TaskFamily

__all__ = ["latent_quality", "task_identification"]


def _affine(latents: torch.Tensor) -> torch.Tensor:
    return torch.cat([latents, torch.ones(len(latents), 1, dtype=latents.dtype)], dim=-1)


def latent_quality(
    family: TaskFamily,
    train_latents: torch.Tensor,
    train_factors: torch.Tensor,
    test_latents: torch.Tensor,
    test_factors: torch.Tensor,
    test_own_latents: torch.Tensor | None = None,
) -> dict[str, float]:
    """Read-out error and latent gap (see the module docstring).

    Args:
        family: the tasks' family (for the factor ranges).
        train_latents: ``[N, Z]``, one z per training task.
        train_factors: ``[N, K]``, their true factors.
        test_latents: ``[M, Z]``, the z meta-test produced on each held-out task.
        test_factors: ``[M, K]``, their true factors.
        test_own_latents: ``[M, Z]``, each held-out task's own z; None leaves out the gap.
    """
    shapes = {
        "train_latents": (train_latents, 2),
        "train_factors": (train_factors, 2),
        "test_latents": (test_latents, 2),
        "test_factors": (test_factors, 2),
    }
    for name, (value, ndim) in shapes.items():
        if not isinstance(value, torch.Tensor) or value.ndim != ndim or len(value) == 0:
            raise ValueError(f"{name} must be a non-empty 2-d tensor, got {value!r:.60}")
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{name} holds non-finite values")
    if len(train_latents) != len(train_factors) or len(test_latents) != len(test_factors):
        raise ValueError("latents and factors need one row per task")
    if len(train_latents) < 2:
        raise ValueError("need at least two training tasks to fit a read-out and a scale")
    train_z, test_z = train_latents.double().cpu(), test_latents.double().cpu()
    train_y = normalised_factors(train_factors.cpu(), family).double()
    test_y = normalised_factors(test_factors.cpu(), family).double()
    # A small ridge keeps the fit defined with fewer tasks than latent dimensions + 1.
    X = _affine(train_z)
    ridge = 1e-6 * torch.eye(X.shape[1], dtype=X.dtype)
    weights = torch.linalg.solve(X.T @ X + ridge, X.T @ train_y)
    readout = (_affine(test_z) @ weights - test_y).norm(dim=-1).mean()
    mean_only = (train_y.mean(0) - test_y).norm(dim=-1).mean()
    out = {"readout_error": float(readout), "readout_error_mean": float(mean_only)}
    if test_own_latents is not None:
        if test_own_latents.shape != test_latents.shape:
            raise ValueError(
                f"test_own_latents must be shaped like test_latents {tuple(test_latents.shape)}, "
                f"got {tuple(test_own_latents.shape)}"
            )
        between = torch.pdist(train_z).mean()
        gap = (test_z - test_own_latents.double().cpu()).norm(dim=-1).mean()
        out["latent_gap"] = float(gap / between.clamp_min(1e-12))
    return out


def task_identification(reference: torch.Tensor, probes: torch.Tensor) -> float:
    """Share of rows whose probe z lies nearest (Euclidean) to its own row's reference z.

    ``reference`` ``[N, Z]``: each task's z from its stored context; ``probes`` ``[N, Z]``: the
    same tasks' z from fresh episodes. Chance is 1 / N; an encoder that recognises stored
    trajectories rather than reading the task scores near chance.
    """
    if reference.ndim != 2 or reference.shape != probes.shape or len(reference) < 2:
        raise ValueError(
            f"reference and probes must both be [N, Z] with N >= 2, got "
            f"{tuple(reference.shape)} and {tuple(probes.shape)}"
        )
    nearest = torch.cdist(probes.double(), reference.double()).argmin(-1)
    return float((nearest == torch.arange(len(reference), device=nearest.device)).double().mean())
