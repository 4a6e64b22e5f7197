"""What the metrics share: their result, window posteriors, seeding and imagining."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import InitTracker, TransformedEnv

from metadreamer_rl import keys
from metadreamer_rl.data.exploration import ExplorationKind, make_exploration_policy
from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.imagination.imagined_env import ImaginedMetaEnv
from metadreamer_rl.modules.decoders import ContextDecoder
from metadreamer_rl.modules.encoders import ContextEncoder

__all__ = [
    "MetricResult",
    "PolicyLike",
    "check_context",
    "device_of",
    "imagine",
    "posterior_mean",
    "seeded",
    "task_mean_posterior",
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


def task_mean_posterior(
    encoder: ContextEncoder, transitions: TensorDictBase, num_tasks: int, context_length: int
) -> torch.Tensor:
    """Each task's mean posterior mean ``[num_tasks, Z]`` over the windows of its rows.

    ``transitions`` ``[num_tasks * R, T]``, rows grouped task by task (as `collect_transitions`
    returns them), are cut into windows of ``context_length``; a last partial one is dropped.
    """
    usable = transitions.shape[1] // context_length * context_length
    windows = transitions[:, :usable].reshape(num_tasks, -1, context_length)
    return window_posterior(encoder, windows)[0].mean(1)


def posterior_mean(encoder: ContextEncoder, context: TensorDictBase) -> torch.Tensor:
    """Posterior mean ``[..., Z]`` of each context window ``[..., L]`` (see `window_posterior`)."""
    return window_posterior(encoder, context)[0]


def check_context(context: TensorDictBase, name: str = "context") -> None:
    """Raises ValueError unless ``context`` is a tensordict of windows ``[N, M, L]``."""
    if not isinstance(context, TensorDictBase) or context.ndim != 3:
        shape = tuple(context.shape) if isinstance(context, TensorDictBase) else type(context)
        raise ValueError(f"{name} must be a tensordict of windows [N, M, L], got {shape}")


def device_of(module: nn.Module, default: torch.device | str = "cpu") -> torch.device:
    """Where ``module``'s parameters live (``default`` for a module without any)."""
    param = next(iter(module.parameters()), None)
    return param.device if param is not None else torch.device(default)


@contextlib.contextmanager
def seeded(seed: int, device: torch.device) -> Iterator[None]:
    """Seeds torch's global RNG for the block and restores it afterwards."""
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield


def imagine(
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
        policy = make_exploration_policy(
            env.action_spec, policy, action_weights=env_class.exploration_action_weights
        )
    with seeded(seed, env.device):
        # InitTracker marks episode starts for stateful policies (e.g. "ou" exploration).
        return TransformedEnv(env, InitTracker()).rollout(
            steps, policy=policy, break_when_any_done=False
        )
