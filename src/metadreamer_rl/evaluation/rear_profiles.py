"""Highway-Merging-v0's interpolation illustration: the rear vehicle's acceleration profiles.

The paper (section 5.1, the interpolated-tasks figure) shows, along one scripted ego trajectory,
the rear vehicle's acceleration as the generative model predicts it for real tasks of several
``p`` (ideally ``p * a_ego``) and for tasks imagined between neighbouring ``p`` values (their
latents the midpoint of the two real tasks' latents). `rear_acceleration_profiles` computes
those curves for one trained encoder-decoder; `plotting.plot_rear_acceleration_profiles` draws
them, one panel per model.

Every curve is an open-loop decoder rollout from the same real start state under the same
actions (MDP-imagination), so real and interpolated latents are compared on equal terms; the
simulator's own rear accelerations under those actions are returned as ``true``.

`rear_acceleration_error` puts a number on the same question: how far the decoder's one-step
rear acceleration lies from the simulator's on held-out tasks, each decoded with the latent
inferred from its own context.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from metadreamer_rl import keys
from metadreamer_rl.data import TaskReplay, collect_transitions
from metadreamer_rl.evaluation.metrics.base import device_of, window_posterior
from metadreamer_rl.families.highway_merge import HIGHWAY_MERGE_V0, HighwayMergeV0Env
from metadreamer_rl.families.highway_merge.layout import ACTION_NAMES, NUM_ACTIONS
from metadreamer_rl.families.highway_merge.speculate import rear_samples
from metadreamer_rl.imagination import ImaginedMetaEnv
from metadreamer_rl.modules import ContextDecoder, ContextEncoder
from metadreamer_rl.tasks import TaskSet

__all__ = [
    "DEFAULT_ACTIONS",
    "DEFAULT_P_VALUES",
    "profile_agreement",
    "rear_acceleration_error",
    "rear_acceleration_profiles",
]

DEFAULT_P_VALUES = (-1.0, -0.5, 0.0, 0.5, 1.0)
# Brake, accelerate twice, coast, brake: both signs of ego acceleration while the ego stays on
# the merging lane, before it reaches the merge end (about five decisions from the start).
DEFAULT_ACTIONS = ("decelerate", "accelerate", "accelerate", "idle", "decelerate")
_HELD_OUT_SEED_OFFSET = 1_000_003


class _ScriptedPolicy:
    """Plays a fixed action sequence (one-hot), the same in every row; restart with `reset`."""

    def __init__(self, actions: Sequence[int]) -> None:
        self.actions = list(actions)
        self.step = 0

    def reset(self) -> _ScriptedPolicy:
        self.step = 0
        return self

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = self.actions[min(self.step, len(self.actions) - 1)]
        self.step += 1
        action = torch.zeros(*tensordict.batch_size, NUM_ACTIONS, device=tensordict.device)
        action[..., index] = 1.0
        tensordict.set(keys.ACTION, action)
        return tensordict


def _rear_profile(rollout: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rear ``[n, T]`` and ego ``[T]`` accelerations, and where the rear model shows ``[n, T]``."""
    samples = rear_samples(rollout)
    done = rollout.get((keys.NEXT, keys.DONE)).squeeze(-1)
    # A done step's own transition is real; everything after it belongs to a restarted episode.
    alive = torch.cumsum(done.long(), dim=-1) - done.long() == 0
    return samples["rear_acc"].float(), samples["ego_acc"][0].float(), samples["valid"] & alive


def _checked_v0_model(encoder: ContextEncoder) -> None:
    widths = (encoder.observation_dim, encoder.action_dim)
    if widths != (HighwayMergeV0Env.state_dim, NUM_ACTIONS):
        raise ValueError(
            f"rear acceleration profiles need a highway_merge_v0 model (observation and action "
            f"widths {(HighwayMergeV0Env.state_dim, NUM_ACTIONS)}), got an encoder of {widths}"
        )


def _task_latents(
    encoder: ContextEncoder,
    tasks: TaskSet,
    transitions: TensorDictBase,
    *,
    context_length: int,
    context_windows: int,
) -> torch.Tensor:
    """Each task's latent ``[n, Z]``: the mean posterior over windows of its transitions."""
    replay = TaskReplay(
        capacity_per_task=transitions.numel() // len(tasks),
        context_length=context_length,
    )
    replay.extend(transitions)
    context = replay.sample_context(context_windows, tasks.task_ids.tolist())
    loc, _ = window_posterior(encoder, context.to(device_of(encoder)))
    return loc.mean(1).cpu()


@torch.no_grad()
def rear_acceleration_error(
    encoder: ContextEncoder,
    decoder: ContextDecoder,
    *,
    context_length: int,
    num_tasks: int = 16,
    rollouts_per_task: int = 8,
    context_windows: int = 8,
    seed: int = 0,
) -> dict[str, float]:
    """The decoder's one-step rear-acceleration error on held-out v0 tasks, in m/s^2.

    ``num_tasks`` tasks are drawn uniformly from their own seed stream (not the meta-training
    tasks' ``sample_uniform(n, seed)``); each is decoded with the latent inferred from
    ``context_windows`` windows of its own ``rollouts_per_task`` random-action rollouts, and
    every transition of those rollouts in which the simulator's rear vehicle follows the v0
    law (`rear_samples`' ``valid``) is scored.

    Returns:
        ``rear_acc_error`` (mean absolute error), ``rear_acc_mean_abs`` (the simulator's mean
        ``|a_rear|``, the scale of the error), ``ego_acc_error`` (the ego's, which the rear
        vehicle's law multiplies by ``p``) and ``rear_acc_samples`` (how many were scored).
    """
    _checked_v0_model(encoder)
    if num_tasks < 1 or rollouts_per_task < 1:
        raise ValueError(
            f"num_tasks ({num_tasks}) and rollouts_per_task ({rollouts_per_task}) must be positive"
        )
    # A fixed offset keeps these tasks off the meta-training draw of the same seed.
    tasks = HIGHWAY_MERGE_V0.sample_uniform(num_tasks, seed=_HELD_OUT_SEED_OFFSET + seed)
    transitions = collect_transitions(tasks, rollouts_per_task=rollouts_per_task, seed=seed)
    latents = _task_latents(
        encoder,
        tasks,
        transitions,
        context_length=context_length,
        context_windows=context_windows,
    )
    device = device_of(encoder)
    observation = transitions.get(keys.OBSERVATION)
    action = transitions.get(keys.ACTION).float()
    predicted_next, _ = decoder(
        observation.to(device), action.to(device), latents[transitions.get(keys.TASK_ID)].to(device)
    )
    predicted = transitions.clone()
    predicted.set((keys.NEXT, keys.OBSERVATION), predicted_next.cpu())
    true, imagined = rear_samples(transitions), rear_samples(predicted)
    valid = true["valid"]
    if not bool(valid.any()):
        raise ValueError("no transition followed the rear model; collect more rollouts")

    def error(name: str) -> float:
        return float((imagined[name] - true[name])[valid].abs().mean())

    return {
        "rear_acc_error": error("rear_acc"),
        "rear_acc_mean_abs": float(true["rear_acc"][valid].abs().mean()),
        "ego_acc_error": error("ego_acc"),
        "rear_acc_samples": int(valid.sum()),
    }


@torch.no_grad()
def rear_acceleration_profiles(
    encoder: ContextEncoder,
    decoder: ContextDecoder,
    *,
    context_length: int,
    p_values: Sequence[float] = DEFAULT_P_VALUES,
    traffic_speed: float = 25.0,
    actions: Sequence[str] = DEFAULT_ACTIONS,
    context_rollouts: int = 8,
    context_windows: int = 8,
    seed: int = 0,
) -> dict[str, Any]:
    """The rear vehicle's acceleration profiles of real and interpolated v0 tasks.

    Args:
        encoder: a trained Highway-Merging-v0 context encoder.
        decoder: its decoder.
        context_length: L, the windows the encoder was trained on.
        p_values: the real tasks' ``p``, increasing; interpolated tasks lie between neighbours.
        traffic_speed: every task's main-lane traffic speed (m/s).
        actions: the ego's scripted actions (names of ``layout.ACTION_NAMES``).
        context_rollouts: random-action rollouts per real task that its latent is inferred from.
        context_windows: context windows averaged into each real task's latent.
        seed: seeds the context data and the common start state.

    Returns:
        Plain lists (JSON-ready): ``ego_acc`` ``[T]``; ``p`` ``[n]`` with the decoder's
        ``real`` and the simulator's ``true`` rear accelerations ``[n, T]``; ``p_between``
        ``[n - 1]`` (midpoints) with the ``imagined`` rear accelerations ``[n - 1, T]``. NaN
        marks decisions where the simulator's rear vehicle does not follow the rear model (none
        behind the ego on the main lane, the ego has merged, or the episode has ended); the
        decoder's curves are shown where it does in every real task.
    """
    _checked_v0_model(encoder)
    p = torch.as_tensor(p_values, dtype=torch.float32)
    if p.ndim != 1 or len(p) < 2 or not bool((p[1:] > p[:-1]).all()):
        raise ValueError(f"p_values must be at least two increasing values, got {list(p_values)}")
    unknown = [name for name in actions if name not in ACTION_NAMES]
    if unknown or not actions:
        raise ValueError(f"actions must be names of {ACTION_NAMES}, got {list(actions)}")
    tasks = TaskSet(HIGHWAY_MERGE_V0, torch.stack([p, torch.full_like(p, traffic_speed)], -1))
    policy = _ScriptedPolicy([ACTION_NAMES.index(name) for name in actions])
    steps = len(actions)

    # Each real task's latent: the mean posterior over windows of random-action context.
    device = device_of(encoder)
    real_latents = _task_latents(
        encoder,
        tasks,
        collect_transitions(tasks, rollouts_per_task=context_rollouts, seed=seed),
        context_length=context_length,
        context_windows=context_windows,
    )  # [n, Z]
    between = (real_latents[1:] + real_latents[:-1]) / 2

    # One env per task with the same seed: the start draws do not depend on p, so every task
    # starts from the same state (a batched env would draw a different one per row).
    true_rollouts = [
        HighwayMergeV0Env(tasks[i], seed=seed).rollout(
            steps, policy=policy.reset(), break_when_any_done=False
        )
        for i in range(len(tasks))
    ]
    true, ego, observable = _rear_profile(torch.cat(true_rollouts))
    # The decoder's curves are shown where the simulator's rear vehicle follows the rear model
    # in every real task (the same start and actions): a model's errors do not hide its curve.
    shown = observable.all(0)
    start = true_rollouts[0][0, 0].get(keys.OBSERVATION)  # the start of every decoder rollout

    latents = torch.cat([real_latents, between])
    imagined_env = ImaginedMetaEnv(
        HighwayMergeV0Env,
        decoder,
        latents.to(device),
        start.expand(len(latents), -1).to(device),
        horizon=steps,
        seed=seed,
    )
    rollout = imagined_env.rollout(steps, policy=policy.reset(), break_when_any_done=False)
    predicted = torch.where(shown, _rear_profile(rollout.cpu())[0], torch.nan)
    true = torch.where(observable, true, torch.nan)
    n = len(p)
    return {
        "actions": list(actions),
        "ego_acc": ego.tolist(),
        "p": p.tolist(),
        "true": true.tolist(),
        "real": predicted[:n].tolist(),
        "p_between": ((p[1:] + p[:-1]) / 2).tolist(),
        "imagined": predicted[n:].tolist(),
    }


def profile_agreement(profiles: dict[str, Any]) -> dict[str, float]:
    """How closely one model's profiles (`rear_acceleration_profiles`) follow the simulator.

    Returns, over the decisions shown (finite entries):
        ``real_error``: mean ``|real - true|`` of the real tasks' curves, in m/s^2;
        ``interpolated_error``: mean ``|imagined - p_mid * a_ego|`` of the interpolated curves
        (``p_mid`` the midpoint p; the law the simulator would follow at it);
        ``interpolated_between``: the fraction of interpolated points that lie between their
        two neighbouring real curves (ends included).
    """
    real, true = torch.tensor(profiles["real"]), torch.tensor(profiles["true"])
    imagined = torch.tensor(profiles["imagined"])
    law = torch.tensor(profiles["p_between"])[:, None] * torch.tensor(profiles["ego_acc"])
    real_shown, imagined_shown = real.isfinite() & true.isfinite(), imagined.isfinite()
    if not bool(real_shown.any()) or not bool(imagined_shown.any()):
        raise ValueError("the profiles show no decision (every entry is NaN)")
    low = torch.minimum(real[:-1], real[1:])
    high = torch.maximum(real[:-1], real[1:])
    between = (imagined >= low) & (imagined <= high)
    return {
        "real_error": float((real - true)[real_shown].abs().mean()),
        "interpolated_error": float((imagined - law)[imagined_shown].abs().mean()),
        "interpolated_between": float(between[imagined_shown].double().mean()),
    }
