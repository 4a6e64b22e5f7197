"""What a family brings to the experiments: its tuned run defaults and its own analyses.

Both are declared on the family's env class (`MetaEnv.run_defaults`, `MetaEnv.analysis`) and
kept in its folder, so adding a family touches no experiment module.
"""

from __future__ import annotations

import contextlib
import copy
import importlib
from collections.abc import Iterator
from types import ModuleType
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

from metadreamer_rl.algorithms import EncoderDecoderTrainer
from metadreamer_rl.evaluation.adaptation import AdaptationResult
from metadreamer_rl.evaluation.metrics import posterior_mean
from metadreamer_rl.families import get_env_class
from metadreamer_rl.tasks import TaskSet

__all__ = [
    "EPISODE_METRICS_PREFIX",
    "RUN_KINDS",
    "decoder_reward_on_cpu",
    "family_analysis",
    "family_episode_metrics",
    "family_run_defaults",
]

RUN_KINDS = ("encoder_decoder", "metadreamer", "pearl", "maml", "recurrent_sac")
"""The keys of `MetaEnv.run_defaults`."""
EPISODE_METRICS_PREFIX = "episode/"
"""Prefix of the metrics a family's ``episode_metrics`` hook adds to held-out results."""


def family_run_defaults(family: str, kind: str) -> dict[str, Any]:
    """A copy of ``family``'s tuned defaults for runs of ``kind`` ({} where it has none)."""
    if kind not in RUN_KINDS:
        raise ValueError(f"unknown run kind {kind!r}; one of {RUN_KINDS}")
    env_class = get_env_class(family)
    unknown = sorted(set(env_class.run_defaults) - set(RUN_KINDS))
    if unknown:
        raise ValueError(
            f"{env_class.__name__}.run_defaults has unknown run kinds {unknown}; "
            f"known: {list(RUN_KINDS)}"
        )
    return copy.deepcopy(dict(env_class.run_defaults.get(kind, {})))


def family_analysis(family: str) -> ModuleType | None:
    """``family``'s analysis module (`MetaEnv.analysis`), imported; None where it has none."""
    name = get_env_class(family).analysis
    return importlib.import_module(name) if name is not None else None


def family_episode_metrics(tasks: TaskSet, result: AdaptationResult) -> dict[str, Any]:
    """The family's own metrics of ``result``'s last meta-test episode on ``tasks``.

    Its analysis module's ``episode_metrics(episode, factors)`` (e.g. Walker-2D's velocity
    tracking), each name prefixed with `EPISODE_METRICS_PREFIX`; {} for a family without the
    hook or a result without its episode.
    """
    hook = getattr(family_analysis(tasks.family.name), "episode_metrics", None)
    if hook is None or result.last_episode is None:
        return {}
    factors = tasks.factors.to(result.last_episode.device)
    metrics = hook(result.last_episode, factors)
    return {EPISODE_METRICS_PREFIX + name: value for name, value in metrics.items()}


@contextlib.contextmanager
def decoder_reward_on_cpu(
    trainer: EncoderDecoderTrainer, context: TensorDictBase
) -> Iterator[tuple[nn.Module, torch.Tensor]]:
    """The decoder's reward model on the CPU and the mean latent ``[Z]`` of ``context``.

    For reward figures; the model goes back to the trainer's device afterwards.
    """
    mean_latent = posterior_mean(trainer.encoder, context).mean((0, 1)).cpu()
    try:
        yield trainer.decoder.reward.cpu(), mean_latent
    finally:
        trainer.decoder.reward.to(trainer.device)
