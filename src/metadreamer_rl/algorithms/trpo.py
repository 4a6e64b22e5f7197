"""TRPO's update (Schulman et al. 2015) on parameter dicts: conjugate gradient, line search."""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["conjugate_gradient", "dot", "flatten", "grads_or_zeros", "trpo_step", "unflatten"]

Params = dict[str, torch.Tensor]


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iterations: int
) -> torch.Tensor:
    """Approximate solution x of ``A x = b`` for a symmetric positive definite ``A``."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    for _ in range(iterations):
        if rr < 1e-10:
            break
        Ap = matvec(p)
        step = rr / (p @ Ap)
        x = x + step * p
        r = r - step * Ap
        rr_new = r @ r
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def flatten(tensors: tuple[torch.Tensor, ...] | list[torch.Tensor]) -> torch.Tensor:
    """The tensors as one flat vector, in order."""
    return torch.cat([t.reshape(-1) for t in tensors])


def unflatten(vector: torch.Tensor, like: Params) -> Params:
    """`flatten`'s inverse: views of ``vector`` shaped like the values of ``like``."""
    out, start = {}, 0
    for k, v in like.items():
        out[k] = vector[start : start + v.numel()].view_as(v)
        start += v.numel()
    return out


def grads_or_zeros(
    output: torch.Tensor, inputs: list[torch.Tensor], *, create_graph: bool = False
) -> list[torch.Tensor]:
    """``d output / d inputs`` (graph retained), zeros for inputs it does not depend on."""
    grads = torch.autograd.grad(
        output, inputs, retain_graph=True, create_graph=create_graph, allow_unused=True
    )
    return [torch.zeros_like(x) if g is None else g for g, x in zip(grads, inputs, strict=True)]


def dot(a: list[torch.Tensor], b: list[torch.Tensor]) -> torch.Tensor:
    """The inner product of two lists of same-shaped tensors."""
    return sum((x * y).sum() for x, y in zip(a, b, strict=True))


def trpo_step(
    params: Params,
    loss_fn: Callable[[Params], torch.Tensor],
    kl_fn: Callable[[Params], torch.Tensor],
    *,
    max_kl: float,
    cg_iterations: int = 10,
    damping: float = 1e-5,
    backtrack_ratio: float = 0.8,
    max_backtracks: int = 15,
    hvp: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> tuple[Params, dict[str, float]]:
    """One TRPO update of ``params``: natural-gradient direction, then a line search.

    The direction solves ``(H + damping I) s = grad loss`` by conjugate gradient, with H the
    Hessian of ``kl_fn`` at ``params`` (exact Hessian-vector products by double backward). The
    step is scaled to KL ``max_kl`` under the quadratic model and shrunk by ``backtrack_ratio``
    until the loss decreases and the KL is within ``max_kl``; if no trial passes, ``params`` are
    returned unchanged (as rllab's optimiser does).

    Args:
        params: the current values.
        loss_fn: the loss to decrease, differentiable in its argument.
        kl_fn: KL(old || new) of the policy at its argument; zero at ``params``.
        max_kl: the trust-region size.
        cg_iterations: conjugate-gradient iterations.
        damping: multiple of the identity added to H.
        backtrack_ratio: shrink factor of the line search.
        max_backtracks: line-search trials.
        hvp: ``v -> H v`` on flattened parameters, where a cheaper product than double backward
            through ``kl_fn`` is known (e.g. `meta_kl_hvp`); damping is added here.

    Returns:
        The new values (detached) and diagnostics: ``loss_before``, ``loss_after``, ``kl``
        (of the accepted step; 0 when rejected) and ``backtracks`` (-1 when rejected).
    """
    leaves = {k: v.detach().requires_grad_() for k, v in params.items()}
    loss = loss_fn(leaves)
    grad = flatten(torch.autograd.grad(loss, list(leaves.values())))
    if hvp is None:
        kl_grad = flatten(grads_or_zeros(kl_fn(leaves), list(leaves.values()), create_graph=True))

        def hvp(v: torch.Tensor) -> torch.Tensor:
            return flatten(grads_or_zeros(kl_grad @ v, list(leaves.values())))

    def damped(v: torch.Tensor) -> torch.Tensor:
        return hvp(v) + damping * v

    direction = conjugate_gradient(damped, grad, cg_iterations)
    curvature = direction @ damped(direction)
    scale = torch.sqrt(2 * max_kl / curvature.clamp(min=1e-12))
    step = unflatten(scale * direction, leaves)
    old = {k: v.detach() for k, v in leaves.items()}
    loss_before = loss.item()
    for trial in range(max_backtracks):
        ratio = backtrack_ratio**trial
        candidate = {k: old[k] - ratio * step[k] for k in old}
        trial_loss, trial_kl = float(loss_fn(candidate)), float(kl_fn(candidate))
        if trial_loss < loss_before and trial_kl <= max_kl:
            info = {"loss_before": loss_before, "loss_after": trial_loss, "kl": trial_kl}
            return candidate, {**info, "backtracks": float(trial)}
    return old, {
        "loss_before": loss_before,
        "loss_after": loss_before,
        "kl": 0.0,
        "backtracks": -1.0,
    }
