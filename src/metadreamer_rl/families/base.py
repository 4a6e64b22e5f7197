# Over 400 lines: MetaEnv is one class, the family contract and the bookkeeping done once.
"""The batched meta-environment base class and the family contract.

`MetaEnv` is a TorchRL `EnvBase` with batch size ``[B]`` in which every row is its own task
(its own factor values). Subclasses give the physics as pure tensor functions; the base class
does the bookkeeping (specs, validation, partial resets, horizon, seeding) once for all families.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from typing import Any, ClassVar, Protocol

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, OneHot, TensorSpec, Unbounded
from torchrl.envs import EnvBase

from metadreamer_rl import keys
from metadreamer_rl.config import check_count
from metadreamer_rl.tasks import TaskFamily, TaskSet, TaskSplits

__all__ = ["MetaEnv", "PhysicsPrior", "checked_action", "counted_steps", "never_terminal"]

# Actions may overshoot their bounds by float rounding (e.g. a tanh squashed to exactly 1.0);
# anything beyond this is a caller bug and is rejected.
_ACTION_BOUND_TOLERANCE = 1e-5


def never_terminal(observation: torch.Tensor) -> torch.Tensor:
    """`MetaEnv.is_terminal` of a family whose episodes end only at the horizon: all False."""
    return torch.zeros(*observation.shape[:-1], 1, dtype=torch.bool, device=observation.device)


def counted_steps(done: torch.Tensor) -> torch.Tensor:
    """``[N, T]`` bool: the steps of each row up to and including its first done one.

    ``done`` ``[N, T]``: a rollout's ``("next", "done")`` without its last dimension, where a
    row stepped past its end (a rollout stopped only when all rows are done) stays done or not.
    """
    return (done.long().cumsum(1) - done.long()) == 0


class PhysicsPrior(Protocol):
    """The known part of a family's transition, for physics-informed decoders.

    ``num_params`` task-dependent physical quantities (for CartPole: gravity and force magnitude)
    are supplied by the caller, usually a network of the latent context; everything else is the
    family's known law. ``__call__(state [.., S], action [.., A], params [.., P]) -> next_state``.
    ``param_scale`` gives each parameter's typical magnitude (all are positive quantities), so a
    decoder can output them as ``param_scale * softplus(.)``.
    """

    num_params: int
    param_scale: tuple[float, ...]

    def __call__(
        self, state: torch.Tensor, action: torch.Tensor, params: torch.Tensor
    ) -> torch.Tensor:
        """Next state from state, action and the task-dependent parameters."""
        ...


class MetaEnv(EnvBase, abc.ABC):
    """A batch of tasks of one family, stepped together in one tensor.

    Observations are ``"observation"`` and ``"step_count"``. The ground truth, ``"factors"``
    ``[B, K]`` and ``"task_id"`` ``[B]``, is the env's state (``state_spec``): reset writes it,
    ``step_mdp`` carries it, so every transition has it at its root and never in ``"next"``. It
    is for metrics and bookkeeping: feed only ``"observation"`` to policies and encoders.

    Args:
        tasks: a `TaskSet` (one row per task; its ``allow_extrapolation`` is honoured) or a
            factor tensor ``[B, K]``, validated against the family's ranges.
        task_ids: ids for a raw factor tensor (ignored for a `TaskSet`); default ``0..B-1``.
        allow_extrapolation: accept raw factors outside the meta-training ranges.
        device: where the state lives.
        seed: seed of the initial-state generator.
    """

    family: ClassVar[TaskFamily]
    state_dim: ClassVar[int]
    action_dim: ClassVar[int]
    horizon: ClassVar[int]
    # Width of the simulator state ``self._state`` where it is wider than the observation
    # (``_observe`` maps it to ``state_dim``); None: the same as ``state_dim``.
    simulator_state_dim: ClassVar[int | None] = None
    # The family's tuned run defaults by run kind ("encoder_decoder", "metadreamer", "pearl",
    # "maml"): fields of that run config, nested dicts ("model", "loop", "algo") included, kept
    # with their reasons in the family's ``defaults.py``. A family without: the library's.
    run_defaults: ClassVar[Mapping[str, Mapping[str, Any]]] = {}
    # The module of the family's own figures and analyses, e.g.
    # "metadreamer_rl.families.walker2d.analysis"; the experiments import it (it sits in their
    # layer, so it may use evaluation and plotting) and call the hooks it defines (see
    # `metadreamer_rl.experiments.family_hooks`). None: the generic ones only.
    analysis: ClassVar[str | None] = None
    # Relative probabilities of the discrete actions under "random" exploration (the context
    # data of the encoder-decoder study and of explore-exploit meta-test), e.g. to keep
    # Highway-Merging's ego beside the rear vehicle; None: uniform (TorchRL's RandomPolicy).
    # A MetaDreamer run's first random episodes ignore them: they are the policy's data too.
    exploration_action_weights: ClassVar[tuple[float, ...] | None] = None
    # A constant action (this value on every entry of a continuous action) under which every
    # episode ends soonest: the "fastest fall" reference the tables put beside random, which
    # tells a policy that learned to die from one that learned nothing. None: no such row (a
    # family whose episodes cannot end early).
    fall_action: ClassVar[float | None] = None
    # The family's published task splits as a function of the seed, e.g. oyster's 80 training
    # and 20 test goals of the point robot. Every run on the family is then tested on their
    # held-out tasks, and the "ref" variants (Rref, oracle_ref) train on their training tasks.
    # None: the held-out tasks are `make_splits`' around the R8 grid, as for the paper's families.
    benchmark_splits: ClassVar[Callable[[int], TaskSplits] | None] = None

    def __init__(
        self,
        tasks: TaskSet | torch.Tensor,
        *,
        task_ids: torch.Tensor | None = None,
        allow_extrapolation: bool = False,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        self.check_class()
        factors, ids, allow = self._unpack_tasks(tasks, task_ids, allow_extrapolation)
        if len(factors) == 0:
            raise ValueError(f"{type(self).__name__} needs at least one task, got none")
        super().__init__(device=device or "cpu", batch_size=torch.Size([len(factors)]))
        self.allow_extrapolation = allow
        # Own copies: a TaskSet's tensors must not change with the env, nor the env with them.
        self._factors = factors.to(self.device).clone()
        self._task_ids = ids.to(self.device).clone()
        width = self.simulator_state_dim or self.state_dim
        self._state = torch.zeros(*self.batch_size, width, device=self.device)
        self._step_count = torch.zeros(*self.batch_size, 1, dtype=torch.int64, device=self.device)
        self._generator = torch.Generator(device=self.device)
        self._make_specs()
        self.set_seed(seed)

    @classmethod
    def check_class(cls) -> None:
        """Refuses a subclass whose sizes are no positive integers, naming the attribute.

        (A horizon of -1 once let `rollout` run and truncate every episode at step 1.)
        """
        for name in ("state_dim", "action_dim", "horizon"):
            if not hasattr(cls, name):
                raise TypeError(f"{cls.__name__} must set the class attribute {name}")
            check_count(f"{cls.__name__}.{name}", getattr(cls, name))

    def rollout(self, max_steps: int, *args: Any, **kwargs: Any) -> TensorDictBase:
        """TorchRL's `EnvBase.rollout`, with ``max_steps`` refused by name below 1."""
        check_count("max_steps", max_steps)
        return super().rollout(max_steps, *args, **kwargs)

    # ---- the family-specific part -------------------------------------------------------------
    @abc.abstractmethod
    def _make_observation_spec(self) -> TensorSpec:
        """Spec of ``"observation"`` for the whole batch."""

    @abc.abstractmethod
    def _make_action_spec(self) -> TensorSpec:
        """Spec of ``"action"`` for the whole batch."""

    @abc.abstractmethod
    def _initial_state(self, num: int) -> torch.Tensor:
        """``num`` start states ``[num, S]``, drawn with ``self._generator``."""

    def _start_states(self, rows: torch.Tensor | None) -> torch.Tensor:
        """Start states ``[B, S]`` for the rows that reset (bool ``[B]``; None: all); others unused.

        Every row is drawn (`_initial_state`), so a row's start does not depend on which others
        reset; a family with costly starts overrides this to draw alike, simulate only ``rows``.
        """
        return self._initial_state(self.batch_size[0])

    @abc.abstractmethod
    def _transition(
        self, state: torch.Tensor, action: torch.Tensor, factors: torch.Tensor
    ) -> torch.Tensor:
        """Next state ``[B, S]`` for a validated action."""

    @abc.abstractmethod
    def _reward(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        next_state: torch.Tensor,
        factors: torch.Tensor,
    ) -> torch.Tensor:
        """Reward ``[B, 1]`` of the transition."""

    @classmethod
    @abc.abstractmethod
    def is_terminal(cls, observation: torch.Tensor) -> torch.Tensor:
        """The family's termination rule on observations ``[..., S]``: bool ``[..., 1]``.

        Also used to end imagined rollouts, so it reads observations only.
        """

    @classmethod
    @abc.abstractmethod
    def speculate_factors(cls, transitions: TensorDictBase) -> torch.Tensor:
        """Factor values ``[..., K]`` inferred from transitions ``[..., T]`` of each task (SFI)."""

    @classmethod
    def physics_prior(cls) -> PhysicsPrior | None:
        """The known part of the transition, or None where the family gives none."""
        return None

    @classmethod
    def transition_model(cls, latent_dim: int, hidden_dim: int) -> nn.Module | None:
        """A whole physics-informed transition module ``(s, a, z) -> s'``, or None.

        For a family whose known physics is more than a law with learned parameters (the
        highway vehicle decoder); None (the default) builds one from `physics_prior`.
        """
        return None

    @classmethod
    def transition_error_weights(
        cls, observation: torch.Tensor, next_observation: torch.Tensor
    ) -> torch.Tensor | None:
        """Weights ``[..., S]`` of each next-state dimension in the decoder's error, or None.

        For observations that are not all dynamics (the highway family's neighbour slots
        change vehicle); None (the default) weighs every dimension 1.
        """
        return None

    @classmethod
    def context_features(cls) -> nn.Module | None:
        """A module ``(s, a, r, s') -> [..., dim]`` with an int ``dim``, or None (the default).

        Appended to every context tuple when `EncoderDecoderConfig.context_features` is on.
        """
        return None

    @classmethod
    def reward_model(cls, latent_dim: int, hidden_dim: int) -> nn.Module | None:
        """A physics-informed reward module ``(s, a, s', z) -> r``, or None (the default).

        The family's known reward form with its task parameters read from z, used when the
        decoder is asked for it (`EncoderDecoderConfig.physics_reward`); the paper's reward
        model is a plain network.
        """
        return None

    def _observe(self, state: torch.Tensor) -> torch.Tensor:
        """Observation of a state; the families here are fully observed."""
        return state

    # ---- tasks --------------------------------------------------------------------------------
    @property
    def factors(self) -> torch.Tensor:
        """Ground-truth factors of the current tasks, ``[B, K]``."""
        return self._factors

    @property
    def task_ids(self) -> torch.Tensor:
        """Ids of the current tasks, ``[B]``."""
        return self._task_ids

    def set_tasks(
        self,
        tasks: TaskSet | torch.Tensor,
        *,
        task_ids: torch.Tensor | None = None,
        allow_extrapolation: bool = False,
    ) -> None:
        """Replaces the tasks (same batch size); call `reset` afterwards to start episodes."""
        factors, ids, allow = self._unpack_tasks(tasks, task_ids, allow_extrapolation)
        if len(factors) != self.batch_size[0]:
            raise ValueError(
                f"{self.family.name}: got {len(factors)} tasks for an env of batch size "
                f"{self.batch_size[0]}; build a new env to change the batch size"
            )
        self.allow_extrapolation = allow
        self._factors = factors.to(self.device).clone()
        self._task_ids = ids.to(self.device).clone()

    def _unpack_tasks(
        self, tasks: Any, task_ids: torch.Tensor | None, allow_extrapolation: bool
    ) -> tuple[torch.Tensor, torch.Tensor, bool]:
        if isinstance(tasks, TaskSet):
            if tasks.family.name != self.family.name:
                raise ValueError(
                    f"{type(self).__name__} needs {self.family.name!r} tasks, "
                    f"got {tasks.family.name!r} tasks"
                )
            return tasks.factors, tasks.task_ids, tasks.allow_extrapolation
        factors = self.family.validate(tasks, allow_extrapolation=allow_extrapolation)
        if task_ids is None:
            task_ids = torch.arange(len(factors))
        task_ids = torch.as_tensor(task_ids, dtype=torch.int64)
        if task_ids.shape != (len(factors),):
            raise ValueError(
                f"task_ids must have shape [{len(factors)}], got {tuple(task_ids.shape)}"
            )
        return factors, task_ids, allow_extrapolation

    # ---- TorchRL plumbing ---------------------------------------------------------------------
    def _make_specs(self) -> None:
        B = self.batch_size
        K = self.family.num_factors
        self.observation_spec = Composite(
            {
                keys.OBSERVATION: self._make_observation_spec(),
                keys.STEP_COUNT: Bounded(
                    0, self.horizon, shape=(*B, 1), dtype=torch.int64, device=self.device
                ),
            },
            shape=B,
            device=self.device,
        )
        # The ground truth is the env's state, as TorchRL's Pendulum keeps its physical
        # parameters: reset writes it, step_mdp carries it to every step, and it is no
        # observation, so a pipeline that feeds a policy env.observation_keys never sees it.
        self.state_spec = Composite(
            {
                keys.FACTORS: Unbounded(shape=(*B, K), device=self.device),
                keys.TASK_ID: Unbounded(shape=B, dtype=torch.int64, device=self.device),
            },
            shape=B,
            device=self.device,
        )
        self.action_spec = self._make_action_spec()
        self.reward_spec = Unbounded(shape=(*B, 1), device=self.device)
        flag = Categorical(2, shape=(*B, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            {keys.DONE: flag, keys.TERMINATED: flag.clone(), keys.TRUNCATED: flag.clone()},
            shape=B,
            device=self.device,
        )

    @property
    def generator(self) -> torch.Generator:
        """The generator of start states (``set_seed`` seeds it; checkpoints save it)."""
        return self._generator

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:  # drawn from torch's global RNG, so torch.manual_seed governs it
            seed = int(torch.randint(2**31, ()))
        self._generator.manual_seed(int(seed))

    def _outputs(self, **extra: torch.Tensor) -> TensorDict:
        return TensorDict(
            {
                # Copies throughout: TorchRL collectors zero and fill their output buffers in
                # place, which would otherwise overwrite the env's state and tasks.
                keys.OBSERVATION: self._observe(self._state).clone(),
                keys.STEP_COUNT: self._step_count.clone(),
                **extra,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDict:
        mask = None if tensordict is None else tensordict.get(keys.RESET, None)
        if mask is None:
            self._state = self._start_states(None)
            self._step_count.zero_()
        else:
            mask = mask.reshape(self.batch_size[0], 1)
            self._state = torch.where(mask, self._start_states(mask[:, 0]), self._state)
            self._step_count.masked_fill_(mask, 0)
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        return self._outputs(
            **{keys.DONE: done, keys.TERMINATED: done.clone(), keys.TRUNCATED: done.clone()},
            **{keys.FACTORS: self._factors.clone(), keys.TASK_ID: self._task_ids.clone()},
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        action = self._checked_action(tensordict)
        next_state = self._transition(self._state, action, self._factors)
        reward = self._reward(self._state, action, next_state, self._factors)
        self._state = next_state
        self._step_count += 1
        terminated = self.is_terminal(self._observe(next_state))
        truncated = self._step_count >= self.horizon
        return self._outputs(
            **{
                keys.REWARD: reward,
                keys.DONE: terminated | truncated,
                keys.TERMINATED: terminated,
                keys.TRUNCATED: truncated,
            }
        )

    def _checked_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The action of the input, checked against the action spec (and clamped to it)."""
        return checked_action(tensordict, self.action_spec, owner=type(self).__name__)


def checked_action(tensordict: TensorDictBase, spec: TensorSpec, *, owner: str) -> torch.Tensor:
    """The ``"action"`` of ``tensordict``, checked against ``spec`` and clamped to its bounds.

    Raises KeyError when it is missing and ValueError, naming ``owner`` and the problem, for a
    wrong shape, a non-one-hot row, a bad index, a non-finite value or a value out of bounds.
    Real and imagined envs share it, so both reject the same inputs.
    """
    action = tensordict.get(keys.ACTION, None)
    if action is None:
        raise KeyError(
            f"{owner}.step needs {keys.ACTION!r} in the input tensordict, "
            f"found keys {list(tensordict.keys())}"
        )
    if action.shape != spec.shape:
        raise ValueError(
            f"{owner}: action must have shape {tuple(spec.shape)} (the env's batch shape "
            f"{tuple(spec.shape[:-1])} and action size), got {tuple(action.shape)}"
        )
    if isinstance(spec, OneHot):
        valid = ((action == 0) | (action == 1)).all(-1) & (action.sum(-1) == 1)
        if not bool(valid.all()):
            row = int((~valid).nonzero()[0])
            raise ValueError(f"{owner}: action row {row} is not one-hot: {action[row].tolist()}")
        return action
    if isinstance(spec, Categorical):
        # action != floor(action) also catches fractional and NaN indices of float actions.
        bad = (action < 0) | (action >= spec.space.n) | (action != action.floor())
        if bool(bad.any()):
            raise ValueError(
                f"{owner}: actions must be integers in [0, {spec.space.n}), "
                f"got {action[bad][0].item()}"
            )
        return action
    action = action.to(spec.dtype)
    space = spec.space  # (each read of a batched spec's bounds copies them)
    low, high = space.low, space.high
    clamped = action.clamp(low, high)
    # Few ops on the hot path: how far clamping moved the action (NaN and inf fail the test
    # too); the reason only on failure.
    if bool((clamped - action).abs().amax() <= _ACTION_BOUND_TOLERANCE):
        return clamped
    if not bool(torch.isfinite(action).all()):
        raise ValueError(f"{owner}: action contains non-finite values")
    raise ValueError(
        f"{owner}: actions must lie in [{low.min().item()}, "
        f"{high.max().item()}], got values in [{action.min().item():.4g}, "
        f"{action.max().item():.4g}]"
    )
