# Over 400 lines: MAML and its TRPO outer step (meta-KL products, CG, line search).
"""MAML for RL (Finn et al. 2017), the gradient-based meta-RL baseline, on the batched meta-envs.

One `MAMLTrainer.train_iteration`, as in MAML-RL's 2D navigation experiment:

1. draw a meta-batch of tasks from the given training `TaskSet` (without replacement when it is
   large enough, with replacement otherwise) and roll out ``trajectories_per_task`` episodes of
   each with the shared parameters theta (pre-update);
2. inner step, per task: ``theta'_i = theta - inner_lr * grad L_i(theta)``, with ``L_i`` the
   REINFORCE loss of the pre-update episodes and advantages from a linear feature baseline
   (rllab's ``LinearFeatureBaseline``, fitted by ridge regression on each task's batch);
   ``create_graph=True`` keeps theta' a differentiable function of theta (``first_order``
   drops the second-order terms);
3. roll out the same number of episodes with each adapted theta'_i (post-update);
4. outer step: TRPO on the post-update surrogate ``mean_i E[pi_theta'_i / pi_old * A]`` under
   ``mean_i KL(pi_old || pi_theta'_i) <= max_kl``, whose Hessian-vector products are taken through
   the inner update (conjugate gradient, then a backtracking line search).

Parameters are handled functionally (`torch.func.functional_call`, vmapped over tasks), so one
forward pass serves every task's own theta'_i. Episodes are batched: a meta-batch of M tasks with
K episodes each is one env of M * K rows; steps after a row is done are masked out.

The policies, episodes, linear baseline and inner step live in `policy_gradient`, the generic
TRPO update in `trpo`; this module holds the config, the meta-KL curvature and the trainer (its
``__all__`` re-exports the pieces).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import OneHot

from metadreamer_rl import keys
from metadreamer_rl.algorithms.policy_gradient import (
    CategoricalMLPPolicy,
    GaussianMLPPolicy,
    Params,
    Policy,
    Trajectories,
    adapt,
    advantages,
    baseline_features,
    batched_forward,
    discounted_returns,
    fit_linear_baseline,
    masked_task_mean,
    task_gradients,
)
from metadreamer_rl.algorithms.trpo import (
    conjugate_gradient,
    dot,
    flatten,
    grads_or_zeros,
    trpo_step,
    unflatten,
)
from metadreamer_rl.checkpoint import check_trainer_state, with_current_names
from metadreamer_rl.config import Config, config_fields
from metadreamer_rl.evaluation.adaptation import AdaptationResult
from metadreamer_rl.families import get_env_class
from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.tasks import TaskSet

__all__ = [
    "CategoricalMLPPolicy",
    "GaussianMLPPolicy",
    "MAMLConfig",
    "MAMLTrainer",
    "OuterObjective",
    "Trajectories",
    "adapt",
    "baseline_features",
    "conjugate_gradient",
    "discounted_returns",
    "fit_linear_baseline",
    "masked_task_mean",
    "meta_kl_hvp",
    "task_gradients",
    "trpo_step",
]


@dataclass
class MAMLConfig(Config):
    """Hyperparameters of MAML-RL (defaults: Finn et al.'s 2D navigation, sized for one core)."""

    iterations: int = 60
    """Outer (meta) updates of a full run: 8-11 s each on one core at the defaults, so that a
    Navigation-2D run stays well inside 15 minutes on a shared 2-core machine."""
    meta_batch_size: int = 20
    """Tasks per outer update."""
    trajectories_per_task: int = 20
    """Episodes per task for the inner step, and again after it for the outer step."""
    inner_lr: float = 0.1
    """Step size alpha of the inner policy-gradient step."""
    first_order: bool = False
    """Drop the second-order terms: the outer gradient treats grad L_i(theta) as a constant."""
    gamma: float = 0.99
    """Discount of the returns that the advantages are computed from."""
    normalise_advantages: bool = True
    """Centre and scale each task's advantages to mean 0, std 1 (rllab's ``center_adv``)."""
    baseline_reg: float = 1e-5
    """Ridge coefficient of the linear feature baseline."""
    max_kl: float = 0.01
    """TRPO's trust region: the largest mean KL(old || new) of the post-update policies."""
    cg_iterations: int = 10
    """Conjugate-gradient iterations that solve for the TRPO direction."""
    cg_damping: float = 1e-5
    """Multiple of the identity added to the KL Hessian (rllab's ``reg_coeff``)."""
    backtrack_ratio: float = 0.8
    """Factor by which the line search shrinks the TRPO step after each rejection."""
    max_backtracks: int = 15
    """Line-search trials before the step is rejected (theta is then left unchanged)."""
    hidden_dim: int = 100
    """Width of the policy's hidden layers."""
    num_layers: int = 2
    """Hidden layers of the policy (0: a linear policy)."""
    init_log_std: float = 0.0
    """Initial state-independent log standard deviation (continuous actions)."""

    config_name: ClassVar[str] = "MAML config"
    positive: ClassVar[tuple[str, ...]] = (
        "iterations",
        "meta_batch_size",
        "trajectories_per_task",
        "inner_lr",
        "baseline_reg",
        "max_kl",
        "cg_iterations",
        "max_backtracks",
        "hidden_dim",
    )
    non_negative: ClassVar[tuple[str, ...]] = ("cg_damping", "num_layers")
    unit_interval: ClassVar[tuple[str, ...]] = ("gamma",)

    def _problems(self) -> list[str]:
        if 0 < self.backtrack_ratio < 1:
            return []
        return [f"backtrack_ratio={self.backtrack_ratio} (need 0 < ratio < 1)"]


# ---- the meta-KL curvature ----------------------------------------------------------------------
def meta_kl_hvp(
    policy: Policy,
    params: Params,
    pre: Trajectories,
    pre_advantage: torch.Tensor,
    post: Trajectories,
    old: tuple[torch.Tensor, ...],
    *,
    lr: float,
    first_order: bool = False,
) -> Callable[[torch.Tensor], torch.Tensor]:
    """``v -> H v`` for H the Hessian in theta of the mean post-update KL, at theta.

    With ``theta'_i = theta - lr grad L_i(theta)`` and ``J_i = I - lr hess L_i`` (symmetric),
    ``H = mean_i J_i^T F_i J_i`` with ``F_i`` the KL Hessian in theta'_i: the other term of the
    chain rule multiplies the KL gradient, zero where old and new policies coincide. Two inner
    Hessian-vector products and one Fisher-vector product replace a third-order backward
    through the whole graph (the cost of the products dominates a TRPO step).

    Args:
        policy: the policy module.
        params: theta, unbatched.
        pre: the pre-update episodes of the M tasks.
        pre_advantage: their advantages ``[M, K*T]``.
        post: the post-update episodes.
        old: the adapted policy's outputs on ``post`` at theta (detached).
        lr: the inner step size.
        first_order: ``J_i = I``.
    """
    M = pre.mask.shape[0]
    expanded = {
        k: v.detach().expand(M, *v.shape).clone().requires_grad_() for k, v in params.items()
    }
    leaves = list(expanded.values())
    grads = task_gradients(policy, expanded, pre, pre_advantage, create_graph=not first_order)
    adapted = {
        k: (v - lr * g).detach().requires_grad_()
        for (k, v), g in zip(expanded.items(), grads, strict=True)
    }
    observation, _, mask = post.flat()
    with torch.enable_grad():
        new = batched_forward(policy, adapted, observation)
        kl = masked_task_mean(policy.kl(old, new), mask).mean()
        kl_grads = grads_or_zeros(kl, list(adapted.values()), create_graph=True)

    def jacobian(u: list[torch.Tensor]) -> list[torch.Tensor]:
        if first_order:
            return u
        inner = grads_or_zeros(dot(grads, u), leaves)  # H_i u_i of every task
        return [x - lr * h for x, h in zip(u, inner, strict=True)]

    def product(v: torch.Tensor) -> torch.Tensor:
        with torch.enable_grad():  # the dot products must join the graphs even under no_grad
            u = [t.expand(M, *t.shape) for t in unflatten(v, params).values()]
            fisher = grads_or_zeros(dot(kl_grads, jacobian(u)), list(adapted.values()))
            return flatten([t.sum(0) for t in jacobian(fisher)]).detach()

    return product


# ---- the trainer ---------------------------------------------------------------------------------
class OuterObjective(NamedTuple):
    """The outer problem of one iteration, as functions of theta (see `outer_objective`)."""

    loss: Callable[[Params], torch.Tensor]
    """Negative post-update surrogate ``-mean_i E[pi_theta'_i / pi_old * A]``."""
    kl: Callable[[Params], torch.Tensor]
    """Mean over tasks of KL(pi_old || pi_theta'_i) on the post-update states."""
    hvp: Callable[[torch.Tensor], torch.Tensor]
    """Hessian-vector product of ``kl`` at the current theta (`meta_kl_hvp`)."""


_SAMPLE = "policy_sample"
"""Where `_TaskPolicies` writes the raw sample (the env gets it one-hot or clipped)."""


class _TaskPolicies(TensorDictModuleBase):
    """The meta-batch's policies as one TorchRL policy: task ``i``'s parameters act on its rows.

    Rows ``i * K ... i * K + K - 1`` of the env hold task ``i``. Actions are drawn with the
    trainer's generator; the env gets them one-hot (discrete) or clipped to its bounds (the
    log-probability uses the unclipped sample, kept under `_SAMPLE`).
    """

    def __init__(
        self, trainer: MAMLTrainer, params: Params, K: int, generator: torch.Generator
    ) -> None:
        super().__init__()
        self.in_keys = [keys.OBSERVATION]
        self.out_keys = [keys.ACTION, _SAMPLE]
        self.trainer = trainer  # not an nn.Module: its policy is not registered here
        self.params = params
        self.K = K
        self.generator = generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        trainer = self.trainer
        observation = tensordict.get(keys.OBSERVATION)
        rows = observation.shape[0]
        outputs = batched_forward(
            trainer.policy, self.params, observation.reshape(rows // self.K, self.K, -1)
        )
        sample = trainer.policy.sample(outputs, self.generator)  # [M, K, ...]
        sample = sample.reshape(rows, *sample.shape[2:])
        if trainer.discrete:
            action = torch.nn.functional.one_hot(sample, trainer.env_class.action_dim)
        else:
            action = sample.clamp(trainer._action_low, trainer._action_high)
        tensordict.set(_SAMPLE, sample)
        return tensordict.set(keys.ACTION, action)


class MAMLTrainer:
    """MAML-RL meta-training on a given set of training tasks, resumable through `state_dict`.

    Args:
        tasks: the meta-training tasks; meta-batches are drawn from them.
        config: hyperparameters.
        device: where the policy and envs live.
        seed: seeds the policy initialisation, task draws, action noise and env starts.

    Example:
        >>> trainer = MAMLTrainer(NAVIGATION2D.grid([4, 2]), MAMLConfig(iterations=2))
        >>> while trainer.iteration < trainer.config.iterations:
        ...     metrics = trainer.train_iteration()
        >>> result = trainer.evaluate(splits.interpolation, seed=0)
        >>> result.first_episode_return, result.post_adaptation_return  # pre- and post-update
    """

    STATE_KEYS: ClassVar[tuple[str, ...]] = (
        "config",
        "family",
        "policy",
        "generator",
        "iteration",
        "real_frames",
    )
    """What `state_dict` holds."""
    RENAMED: ClassVar[dict[str, str]] = {"real_transitions": "real_frames"}
    """State keys of checkpoints written before the counters had one name each."""

    def __init__(
        self,
        tasks: TaskSet,
        config: MAMLConfig | None = None,
        *,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        if not isinstance(tasks, TaskSet):
            raise TypeError(f"tasks must be a TaskSet, got {type(tasks).__name__}")
        if len(tasks) == 0:
            raise ValueError("tasks must hold at least one task, got an empty TaskSet")
        if config is not None and not isinstance(config, MAMLConfig):
            raise TypeError(f"config must be a MAMLConfig, got {type(config).__name__}")
        self.tasks = tasks
        self.config = c = config or MAMLConfig()
        self.env_class = get_env_class(tasks.family.name)
        self.device = torch.device(device)
        self.seed = seed
        reference = self._make_env(tasks, torch.zeros(1, dtype=torch.long), repeats=1, seed=0)
        self.discrete = isinstance(reference.action_spec, OneHot)
        if not self.discrete and not hasattr(reference.action_spec.space, "low"):
            raise TypeError(
                f"{self.env_class.__name__}: MAML needs a one-hot or a bounded continuous action "
                f"spec, got {type(reference.action_spec).__name__}"
            )
        observation_dim = reference.observation_spec[keys.OBSERVATION].shape[-1]
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            if self.discrete:
                self.policy: Policy = CategoricalMLPPolicy(
                    observation_dim,
                    self.env_class.action_dim,
                    hidden_dim=c.hidden_dim,
                    num_layers=c.num_layers,
                )
            else:
                self.policy = GaussianMLPPolicy(
                    observation_dim,
                    self.env_class.action_dim,
                    hidden_dim=c.hidden_dim,
                    num_layers=c.num_layers,
                    init_log_std=c.init_log_std,
                )
        self.policy.to(self.device)
        if not self.discrete:
            space = reference.action_spec.space
            self._action_low, self._action_high = space.low[0], space.high[0]
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.iteration = 0
        self.real_frames = 0
        """Real transitions consumed by training."""

    # ---- the runner's interface (`metadreamer_rl.experiments.runner.MetaTrainer`) -----------
    @property
    def updates(self) -> int:
        """Outer (meta-policy) updates: one per iteration."""
        return self.iteration

    def pretrain(self, *, progress: bool = False) -> None:
        """MAML has no work before its first iteration."""

    def evaluate_prior(self, tasks: TaskSet, *, seed: int = 0) -> AdaptationResult:
        """The pre-update policy's returns (the same episodes as `evaluate`'s first column)."""
        result = self.evaluate(tasks, seed=seed)
        return AdaptationResult(
            result.returns[:, :1], result.task_ids, lengths=result.lengths[:, :1]
        )

    def close(self) -> None:
        """Nothing to release: MAML steps its envs in this process."""

    # ---- environments and rollouts ------------------------------------------------------------
    def _make_env(self, tasks: TaskSet, index: torch.Tensor, *, repeats: int, seed: int) -> MetaEnv:
        """One env row per episode: task ``index[i]`` in rows ``i * repeats ...``, in order."""
        # A TaskSet cannot repeat a task id, so the env gets the raw factors and ids.
        rows = index.repeat_interleave(repeats, 0)
        return self.env_class(
            tasks.factors[rows],
            task_ids=tasks.task_ids[rows],
            allow_extrapolation=tasks.allow_extrapolation,
            device=self.device,
            seed=seed,
        )

    def params(self) -> Params:
        """The policy's parameters theta, by name (the tensors themselves)."""
        return dict(self.policy.named_parameters())

    @torch.no_grad()
    def rollout(
        self, tasks: TaskSet, index: torch.Tensor, params: Params, generator: torch.Generator
    ) -> Trajectories:
        """``trajectories_per_task`` episodes of each task ``tasks[index[i]]`` with ``params[i]``.

        Args:
            tasks: the task set.
            index: ``[M]`` rows of ``tasks`` (repeats allowed).
            params: parameters with a leading task dimension ``[M, ...]``.
            generator: draws the env's start states and the action noise.
        """
        M, K = len(index), self.config.trajectories_per_task
        seed = int(torch.randint(2**31, (), generator=generator, device=generator.device))
        env = self._make_env(tasks, index, repeats=K, seed=seed)
        acting = _TaskPolicies(self, {k: v.detach() for k, v in params.items()}, K, generator)
        # All rows step together until every row is done; a done row is not reset, and its
        # later steps are masked out.
        episodes = env.rollout(env.horizon, acting, break_when_all_done=True)
        done = episodes.get((keys.NEXT, keys.DONE)).squeeze(-1)
        ended_before = done.long().cumsum(1) - done.long()

        def split(value: torch.Tensor) -> torch.Tensor:  # [M*K, T, ...] -> [M, K, T, ...]
            return value.reshape(M, K, *value.shape[1:])

        return Trajectories(
            split(episodes.get(keys.OBSERVATION)),
            split(episodes.get(_SAMPLE)),
            split(episodes.get((keys.NEXT, keys.REWARD)).squeeze(-1)),
            split(ended_before == 0),
        )

    def _expanded(self, num_tasks: int) -> Params:
        return {k: v.expand(num_tasks, *v.shape) for k, v in self.params().items()}

    def _advantages(self, batch: Trajectories) -> torch.Tensor:
        c = self.config
        return advantages(
            batch, gamma=c.gamma, reg=c.baseline_reg, normalise=c.normalise_advantages
        )

    def adapt_and_collect(
        self, tasks: TaskSet, index: torch.Tensor, generator: torch.Generator
    ) -> tuple[Trajectories, torch.Tensor, Params, Trajectories]:
        """Pre-update episodes, their advantages, the adapted parameters, post-update episodes.

        Args:
            tasks: the task set.
            index: ``[M]`` rows of ``tasks`` that form the meta-batch (repeats allowed).
            generator: draws start states and action noise.
        """
        pre = self.rollout(tasks, index, self._expanded(len(index)), generator)
        pre_advantage = self._advantages(pre)
        # Detached: the episodes need theta' only; `outer_objective` rebuilds its graph.
        theta = {k: v.detach() for k, v in self.params().items()}
        adapted = adapt(self.policy, theta, pre, pre_advantage, lr=self.config.inner_lr)
        post = self.rollout(tasks, index, adapted, generator)
        return pre, pre_advantage, adapted, post

    # ---- training -----------------------------------------------------------------------------
    def sample_tasks(self) -> torch.Tensor:
        """Rows ``[M]`` of the meta-batch: distinct tasks if there are enough, else with repeats."""
        M, N = self.config.meta_batch_size, len(self.tasks)
        if M <= N:
            index = torch.randperm(N, generator=self.generator, device=self.device)[:M]
        else:
            index = torch.randint(N, (M,), generator=self.generator, device=self.device)
        return index.cpu()

    def outer_objective(
        self,
        pre: Trajectories,
        pre_advantage: torch.Tensor,
        post: Trajectories,
        *,
        first_order: bool | None = None,
    ) -> OuterObjective:
        """The post-update surrogate loss and mean KL as functions of theta, and the KL's HVP.

        Both functions re-run the inner step from theta on ``pre``, so their gradients reach
        theta through it. The "old" policy is the adapted policy at the current theta.
        """
        c = self.config
        first_order = c.first_order if first_order is None else first_order
        observation, action, mask = post.flat()
        post_advantage = self._advantages(post)

        def adapted_outputs(params: Params) -> tuple[torch.Tensor, ...]:
            theta = adapt(
                self.policy, params, pre, pre_advantage, lr=c.inner_lr, first_order=first_order
            )
            return batched_forward(self.policy, theta, observation)

        current = {k: v.detach() for k, v in self.params().items()}
        old = tuple(o.detach() for o in adapted_outputs(current))
        old_log_p = self.policy.log_prob(old, action)

        def loss_fn(params: Params) -> torch.Tensor:
            ratio = torch.exp(self.policy.log_prob(adapted_outputs(params), action) - old_log_p)
            return -masked_task_mean(ratio * post_advantage, mask).mean()

        def kl_fn(params: Params) -> torch.Tensor:
            return masked_task_mean(self.policy.kl(old, adapted_outputs(params)), mask).mean()

        hvp = meta_kl_hvp(
            self.policy,
            current,
            pre,
            pre_advantage,
            post,
            old,
            lr=c.inner_lr,
            first_order=first_order,
        )
        return OuterObjective(loss_fn, kl_fn, hvp)

    def train_iteration(self) -> TensorDict:
        """One outer update: meta-batch, pre-update episodes, inner step, post-update, TRPO.

        Returns its scalars (counters, returns, TRPO statistics, seconds) as a TensorDict, as
        every trainer's ``train_iteration`` does.
        """
        c = self.config
        start = time.perf_counter()
        index = self.sample_tasks()
        pre, pre_advantage, _, post = self.adapt_and_collect(self.tasks, index, self.generator)
        objective = self.outer_objective(pre, pre_advantage, post)
        new_params, info = trpo_step(
            self.params(),
            objective.loss,
            objective.kl,
            hvp=objective.hvp,
            max_kl=c.max_kl,
            cg_iterations=c.cg_iterations,
            damping=c.cg_damping,
            backtrack_ratio=c.backtrack_ratio,
            max_backtracks=c.max_backtracks,
        )
        with torch.no_grad():
            for name, value in self.params().items():
                value.copy_(new_params[name])
        self.iteration += 1
        self.real_frames += int(pre.mask.sum()) + int(post.mask.sum())
        metrics = {
            "iteration": float(self.iteration),
            "real_frames": float(self.real_frames),
            "pre_update_return": float(pre.episode_returns().mean()),
            "post_update_return": float(post.episode_returns().mean()),
            **{f"trpo_{k}": float(v) for k, v in info.items()},
            "seconds": time.perf_counter() - start,
        }
        return TensorDict(metrics, [])

    # ---- evaluation ---------------------------------------------------------------------------
    def evaluate(self, tasks: TaskSet, *, seed: int = 0) -> AdaptationResult:
        """Pre- and post-update returns on (held-out) tasks, as an `AdaptationResult`.

        Every task gets ``trajectories_per_task`` episodes of theta, one inner step from them and
        as many episodes of its adapted theta'. ``returns[:, 0]`` is the mean pre-update and
        ``returns[:, 1]`` the mean post-update return of each task, so ``first_episode_return``
        is the pre-update and ``post_adaptation_return`` the post-update mean. Actions are
        sampled (MAML's protocol); no training counter or generator is touched.
        """
        if not isinstance(tasks, TaskSet):
            raise TypeError(f"evaluate needs a TaskSet, got {type(tasks).__name__}")
        if tasks.family.name != self.tasks.family.name:
            raise ValueError(
                f"evaluate needs {self.tasks.family.name!r} tasks, got {tasks.family.name!r} tasks"
            )
        generator = torch.Generator(device=self.device).manual_seed(seed)
        index = torch.arange(len(tasks))
        pre, _, _, post = self.adapt_and_collect(tasks, index, generator)
        returns = torch.stack([pre.episode_returns().mean(1), post.episode_returns().mean(1)], 1)
        lengths = torch.stack(
            [pre.mask.sum(-1).float().mean(1), post.mask.sum(-1).float().mean(1)], 1
        )
        return AdaptationResult(returns, tasks.task_ids.clone(), lengths=lengths)

    # ---- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Policy, generator and counters: everything the next iteration depends on.

        The linear baseline is refitted on every batch, and TRPO keeps no state, so neither
        adds anything.
        """
        return {
            "config": config_fields(self.config),
            "family": self.tasks.family.name,
            "policy": {k: v.clone() for k, v in self.policy.state_dict().items()},
            "generator": self.generator.get_state(),
            "iteration": self.iteration,
            "real_frames": self.real_frames,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores `state_dict`; refuses a state of another family or config."""
        state = with_current_names(state, self.RENAMED)
        check_trainer_state(
            state,
            what="MAML",
            keys=self.STATE_KEYS,
            family=self.tasks.family.name,
            configs={"config": self.config},
        )
        self.policy.load_state_dict(state["policy"])
        self.generator.set_state(state["generator"])
        self.iteration = int(state["iteration"])
        self.real_frames = int(state["real_frames"])
