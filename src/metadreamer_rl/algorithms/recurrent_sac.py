"""Recurrent SAC: the POMDP literature's simple off-policy baseline for meta-RL.

A GRU reads each episode's history ``(o_t, a_{t-1}, r_{t-1})`` (TorchRL's `GRUModule`, see
`metadreamer_rl.modules.history`); its output is the embedding the z-conditioned SAC actor and
critic read where MetaDreamer's read z (`make_sac_agent`). Nothing infers the task explicitly:
the policy adapts within each episode, through the state the GRU carries.

* Collection: ``episodes_per_iteration`` episodes of every training task with the policy's own
  actions (the first ``initial_episodes`` uniformly random), stored whole, one sequence per
  task and episode.
* Each update draws ``batch_sequences`` stored sequences, runs the GRU over them from their
  starts (`embed_sequences`, which also embeds every next observation) and applies TorchRL's
  `SACLoss` (`DiscreteSACLoss` for discrete actions) to all their steps. The critic's loss
  reaches the GRU (``critic_latent_grad``, as PEARL's encoder), the actor reads the embedding
  detached, and the temperature is tuned to the action box's target entropy.
* Meta-test (`evaluate`): ``eval_episodes`` episodes per task, each from a reset GRU state; the
  last one is the post-adaptation return. As the state starts afresh, every episode is an
  adaptation from nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from metadreamer_rl import keys
from metadreamer_rl.algorithms.trainer import trainer_env
from metadreamer_rl.checkpoint import check_trainer_state
from metadreamer_rl.config import Config, config_fields
from metadreamer_rl.data.exploration import make_exploration_policy
from metadreamer_rl.evaluation.adaptation import (
    AdaptationResult,
    evaluate_fixed_latents,
    evaluate_with_transform,
)
from metadreamer_rl.families import make_meta_env
from metadreamer_rl.modules.actor_critic import (
    make_discrete_sac_agent,
    make_sac_agent,
    make_sac_loss,
)
from metadreamer_rl.modules.history import (
    PREV_ACTION,
    PREV_REWARD,
    embed_sequences,
    history_transforms,
    make_history_encoder,
)
from metadreamer_rl.tasks import TaskSet

__all__ = ["RecurrentSACConfig", "RecurrentSACTrainer"]

# What a stored sequence keeps: the history's inputs and the transitions (the GRU's states are
# recomputed from each sequence's start at every update).
_STORED_KEYS = (
    keys.OBSERVATION,
    PREV_ACTION,
    PREV_REWARD,
    "is_init",
    keys.ACTION,
    (keys.NEXT, keys.OBSERVATION),
    (keys.NEXT, keys.REWARD),
    (keys.NEXT, keys.DONE),
    (keys.NEXT, keys.TERMINATED),
    (keys.NEXT, keys.TRUNCATED),
)


@dataclass
class RecurrentSACConfig(Config):
    """Everything one recurrent-SAC run depends on."""

    iterations: int = 40
    """Collection-and-update iterations."""
    history_dim: int = 64
    """Width of the GRU's state, the history embedding."""
    hidden_dim: int = 128
    """Width of the actor's and critic's hidden layers."""
    num_layers: int = 2
    """Hidden layers of the actor and of the critic."""
    lr: float = 1e-3
    """Adam learning rate of every network and the temperature."""
    gamma: float = 0.95
    """Discount (MetaDreamer's SAC's)."""
    tau: float = 0.005
    """Soft-update rate of the target critics."""
    alpha_init: float = 0.2
    """Initial entropy temperature."""
    initial_episodes: int = 2
    """Uniformly random episodes per task before the first update."""
    episodes_per_iteration: int = 1
    """Policy episodes per task and iteration."""
    updates_per_iteration: int = 250
    """Gradient updates per iteration."""
    batch_sequences: int = 8
    """Stored sequences (whole episodes of one task) per update."""
    eval_episodes: int = 2
    """Meta-test episodes per task; the last is post-adaptation."""

    positive: ClassVar[tuple[str, ...]] = (
        "iterations",
        "history_dim",
        "hidden_dim",
        "num_layers",
        "lr",
        "tau",
        "alpha_init",
        "initial_episodes",
        "updates_per_iteration",
        "batch_sequences",
        "eval_episodes",
    )
    non_negative: ClassVar[tuple[str, ...]] = ("episodes_per_iteration",)
    config_name: ClassVar[str] = "recurrent SAC config"

    def _problems(self) -> list[str]:
        return [] if 0 <= self.gamma <= 1 else [f"gamma={self.gamma!r} (need 0..1)"]


class RecurrentSACTrainer:
    """Recurrent SAC on a set of training tasks (see the module docstring).

    Example:
        >>> trainer = RecurrentSACTrainer(NAVIGATION2D.grid([4, 2]), RecurrentSACConfig())
        >>> trainer.train_iteration()
        >>> trainer.evaluate(splits.interpolation).post_adaptation_return
    """

    STATE_KEYS: ClassVar[tuple[str, ...]] = (
        "config",
        "family",
        "networks",
        "optimizer",
        "replay",
        "stored",
        "generator",
        "iteration",
        "real_frames",
        "updates",
    )
    """What `state_dict` holds."""

    def __init__(
        self,
        tasks: TaskSet,
        config: RecurrentSACConfig | None = None,
        *,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        self.device = torch.device(device)
        self.env_class, reference, discrete = trainer_env(tasks, self.device, seed)
        self.tasks = tasks
        self.config = c = config or RecurrentSACConfig()
        self.action_dim = reference.action_dim
        self.history, self.gru = make_history_encoder(
            self.env_class.state_dim, self.action_dim, c.history_dim, device=self.device
        )
        make_agent = make_discrete_sac_agent if discrete else make_sac_agent
        self.actor, self.qvalue = make_agent(
            self.env_class,
            latent_dim=c.history_dim,
            hidden_dim=c.hidden_dim,
            num_layers=c.num_layers,
            critic_latent_grad=True,
            device=self.device,
        )
        self.policy = TensorDictSequential(self.history, self.actor)
        objective = make_sac_loss(
            self.actor,
            self.qvalue,
            discrete=discrete,
            gamma=c.gamma,
            tau=c.tau,
            alpha_init=c.alpha_init,
        )
        self.loss, self.target_updater = objective.loss, objective.target_updater
        self.networks = torch.nn.ModuleDict({"history": self.history, "loss": self.loss})
        self.optimizer = torch.optim.Adam(self.networks.parameters(), lr=c.lr)
        capacity = len(tasks) * (c.initial_episodes + c.iterations * c.episodes_per_iteration)
        self.replay = LazyTensorStorage(capacity, device=self.device)
        self.stored = 0  # sequences written, the replay's next slot is stored % capacity
        self.generator = torch.Generator().manual_seed(seed)
        self.iteration = 0
        self.real_frames = 0
        self.updates = 0

    # ---- data ---------------------------------------------------------------------------------
    def _env(self, tasks: TaskSet, seed: int) -> TransformedEnv:
        env = make_meta_env(tasks, seed=seed, device=self.device)
        return TransformedEnv(env, history_transforms(self.gru, self.action_dim))

    def _collect(self, episodes: int, *, random: bool) -> float:
        """``episodes`` episodes of every training task into the replay; their mean return."""
        seed = int(torch.randint(2**31, (1,), generator=self.generator))
        env = self._env(self.tasks, seed)
        # The env's transforms write the history's inputs whoever acts.
        policy = make_exploration_policy(env.action_spec) if random else self.policy
        returns = []
        with torch.random.fork_rng(devices=[]), torch.no_grad():
            torch.manual_seed(seed)  # the action noise, part of the run's seeded streams
            with set_exploration_type(ExplorationType.RANDOM):
                for _ in range(episodes):
                    rollout = env.rollout(env.horizon, policy, break_when_any_done=False)
                    self._store(rollout.select(*_STORED_KEYS))
                    returns.append(rollout.get((keys.NEXT, keys.REWARD)).sum(1).mean())
        return float(torch.stack(returns).mean())

    def _store(self, sequences: TensorDict) -> None:
        rows = torch.arange(self.stored, self.stored + len(sequences)) % self.replay.max_size
        self.replay.set(rows, sequences)
        self.stored += len(sequences)
        self.real_frames += sequences.numel()

    def pretrain(self, *, progress: bool = False) -> None:
        """The initial random episodes of every task (once; ``progress``: the runner's API)."""
        if self.stored == 0:
            self._collect(self.config.initial_episodes, random=True)

    # ---- updates ------------------------------------------------------------------------------
    def update(self) -> TensorDict:
        """One gradient update on ``batch_sequences`` stored sequences; returns the terms."""
        held = min(self.stored, self.replay.max_size)
        rows = torch.randint(held, (self.config.batch_sequences,), generator=self.generator)
        batch = embed_sequences(self.history, self.replay.get(rows).clone())
        terms = self.loss(batch)
        total = sum(terms[name] for name in ("loss_actor", "loss_qvalue", "loss_alpha"))
        self.optimizer.zero_grad()
        total.backward()
        self.optimizer.step()
        self.target_updater.step()
        self.updates += 1
        return terms.detach()

    def train_iteration(self) -> TensorDict:
        """Collects, then updates; returns the last update's terms and the collected return."""
        self.pretrain()
        real_return = self._collect(self.config.episodes_per_iteration, random=False)
        terms = TensorDict({}, [])
        for _ in range(self.config.updates_per_iteration):
            terms = self.update()
        self.iteration += 1
        terms.set("real_return", torch.tensor(real_return))
        return terms.select(
            "loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy", "real_return"
        )

    # ---- meta-test ----------------------------------------------------------------------------
    @torch.no_grad()
    def evaluate(
        self, tasks: TaskSet, *, num_episodes: int | None = None, seed: int = 0
    ) -> AdaptationResult:
        """Meta-test: ``num_episodes`` (default ``eval_episodes``) episodes per task.

        Each starts from a reset state and acts deterministically; the last is post-adaptation.
        """
        env = make_meta_env(tasks, seed=seed, device=self.device)
        return evaluate_with_transform(
            env,
            self.policy,
            history_transforms(self.gru, self.action_dim),
            num_episodes=num_episodes or self.config.eval_episodes,
        )

    @torch.no_grad()
    def evaluate_prior(self, tasks: TaskSet, *, seed: int = 0) -> AdaptationResult:
        """The actor with the embedding held at zero: what it does with no history at all."""
        env = make_meta_env(tasks, seed=seed, device=self.device)
        zeros = torch.zeros(len(tasks), self.config.history_dim, device=self.device)
        return evaluate_fixed_latents(env, self.actor, zeros)

    def close(self) -> None:
        """Nothing to release: the envs step in this process."""

    # ---- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Networks (with the target critics and temperature), optimiser, replay, counters."""
        return {
            "config": config_fields(self.config),
            "family": self.tasks.family.name,
            "networks": self.networks.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay": self.replay.state_dict(),
            "stored": self.stored,
            "generator": self.generator.get_state(),
            "iteration": self.iteration,
            "real_frames": self.real_frames,
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores `state_dict`; refuses a state of another family or config."""
        check_trainer_state(
            state,
            what="recurrent SAC",
            keys=self.STATE_KEYS,
            family=self.tasks.family.name,
            configs={"config": self.config},
        )
        self.networks.load_state_dict(state["networks"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.replay.load_state_dict(state["replay"])
        self.stored = int(state["stored"])
        self.generator.set_state(state["generator"])
        self.iteration = int(state["iteration"])
        self.real_frames = int(state["real_frames"])
        self.updates = int(state["updates"])
