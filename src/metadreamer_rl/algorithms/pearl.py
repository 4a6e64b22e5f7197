# Over 400 lines: PEARL's config and trainer, each difference from oyster beside it.
"""PEARL (Rakelly et al. 2019), the context-based baseline, after its reference code (oyster).

The loop of oyster's ``MetaRLAlgorithm.train`` with ``PEARLSoftActorCritic``'s update:

* `pretrain`: ``initial_episodes`` per training task with z drawn from the prior, into both the
  encoder replay and the RL replay;
* each `train_iteration`: for ``tasks_per_iteration`` tasks drawn at random, the task's encoder
  replay is emptied, ``prior_episodes`` are collected with z ~ prior (into both replays),
  ``posterior_episodes`` with z sampled from the posterior of a context drawn from the encoder
  replay (into both) and ``extra_posterior_episodes`` likewise (RL replay only), z re-inferred
  before every episode; then ``train_steps_per_iteration`` updates, each on ``meta_batch``
  tasks: a context of ``embedding_batch_size`` transitions per task from the encoder replay, an
  RL batch of ``batch_size_per_task`` per task from the RL replay, and `PEARLLoss` (encoder
  trained by the critic's loss plus ``kl_lambda`` times the KL; actor and value on a detached z).

Where this differs from oyster, and why. On oyster's point robot, run beside oyster's own code
with the same RL batch of 16 per task, the two plateau at the same returns (meta-test on the
test goals, on the training goals, and with stored-context z: `docs/oyster_reference.md`, from
``benchmarks/oyster_reference.py``), which measures the items below together at that batch.
At oyster's own batch of 256 the first iterations of oyster's meta-test came out better than
this trainer's (one seed each, in the same document): that difference is not yet explained.

* ``batch_size_per_task`` defaults to 16 (oyster: 256 per task, 4096 transitions per update
  with 16 tasks): 16 x 16 = 256 transitions per update, the batch MetaDreamer's SAC uses, and
  a sixteenth of the CPU time, which makes a Navigation-2D run fit in minutes on two cores.
  ``train_steps_per_iteration`` is oyster's point robot's 1000 and ``iterations`` 12, so that a
  Navigation-2D run takes 15 minutes on one core; ``gamma`` is 0.95 (oyster: 0.99), the
  discount MetaDreamer's SAC uses.
* Episodes, not step counts: oyster's point-robot counts (200 initial, 200 prior, 200 extra
  posterior steps per task with 20-step paths) become 2 episodes each of this library's
  100-step Navigation-2D.
* One Adam over all networks and one backward of the summed terms per update. Each term reaches
  only its own network (the actor loss sees detached critics, the value loss target critics,
  the critic loss the target value), so this is oyster's separate optimisers with the same
  learning rate; oyster steps the critics before computing the value and actor losses, here all
  three see the critics of the start of the update.
* TorchRL's ``SACLoss`` trains each of the two critics on its half of the batch (oyster: both
  on all of it), and uses the target critics in the value target (oyster: the current ones).
* The context tuple is (s, a, r, s' - s) for every family (oyster drops s' unless the dynamics
  vary: ``use_next_obs_in_context``); the encoder's hidden layers use ELU (oyster: ReLU).
* Discrete actions (CartPole): TorchRL's ``DiscreteSACLoss`` (critic with target Q-networks, no
  value network), temperature fixed at 1 as in PEARL. oyster has no discrete version.
* Tasks are drawn without replacement within an iteration and for a meta-batch of at most the
  number of tasks (with replacement beyond it: 16 from 8 training tasks).
* Meta-test (`evaluate`) is oyster's ``collect_paths`` by default (``eval_protocol=
  "accumulate"``): the first episode acts on a sample of the prior (``clear_z``), and before
  each later one z is a fresh sample of the posterior of every transition the task has shown
  so far (``infer_posterior`` on the accumulated context, ``num_exp_traj_eval = 1``); z is held
  within an episode. ``eval_episodes = 3`` is oyster's ``num_steps_per_eval /
  max_path_length`` (600 / 200 by default, 60 / 20 for its point robot); the last episode is
  the post-adaptation return, as oyster's ``final_returns``. ``eval_protocol=
  "explore_exploit"`` keeps the earlier protocol: the first episode on the prior *mean*, the
  later ones on the posterior of its first ``eval_context_steps`` transitions, held.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from metadreamer_rl import keys
from metadreamer_rl.algorithms.trainer import trainer_env
from metadreamer_rl.checkpoint import check_trainer_state
from metadreamer_rl.collectors import LatentContext
from metadreamer_rl.config import Config, config_fields
from metadreamer_rl.data import TaskReplay, collect_transitions
from metadreamer_rl.evaluation.adaptation import (
    AdaptationResult,
    evaluate_fixed_latents,
    meta_test,
)
from metadreamer_rl.evaluation.latent_quality import latent_quality, task_identification
from metadreamer_rl.families import make_meta_env
from metadreamer_rl.modules.actor_critic import (
    make_discrete_sac_agent,
    make_sac_agent,
    make_sac_loss,
    make_value_network,
)
from metadreamer_rl.modules.encoders import ProductOfGaussiansEncoder
from metadreamer_rl.objectives.pearl import PEARLLoss, task_posterior
from metadreamer_rl.tasks import TaskSet

__all__ = ["PEARLConfig", "PEARLTrainer"]

_POSTERIORS = ("mean", "sample")
_EVAL_PROTOCOLS = ("accumulate", "explore_exploit")
_STORED_KEYS = (
    keys.OBSERVATION,
    keys.ACTION,
    keys.TASK_ID,
    (keys.NEXT, keys.OBSERVATION),
    (keys.NEXT, keys.REWARD),
    (keys.NEXT, keys.DONE),
    (keys.NEXT, keys.TERMINATED),
)


_CONTEXT_SEED_OFFSET = 1_000_003
"""Seeds the envs of `PEARLTrainer.prior_context_return` apart from the evaluation's."""


@dataclass
class PEARLConfig(Config):
    """PEARL's hyperparameters; defaults from oyster's ``configs/default.py`` unless noted."""

    iterations: int = 12
    """Data collection / training iterations after `pretrain`."""
    latent_dim: int = 5
    """Size of z."""
    hidden_dim: int = 300
    """Width of the actor's, critics' and value network's hidden layers."""
    num_layers: int = 3
    """Hidden layers of each of those networks."""
    encoder_hidden_dim: int = 200
    """Width of the context encoder's hidden layers."""
    encoder_num_layers: int = 3
    """Hidden layers of the context encoder."""
    lr: float = 3e-4
    """Adam learning rate of every network (oyster's policy, qf, vf and context lr)."""
    kl_lambda: float = 0.1
    """Weight of KL(q(z | c) || N(0, I)) in the encoder's loss."""
    reward_scale: float = 5.0
    """Factor on rewards in the Bellman target; with the temperature fixed at 1 it sets how
    much entropy matters (oyster: 5 by default, 100 for its point robot)."""
    gamma: float = 0.95
    """Discount (oyster's 0.99 is for its 20-step point robot)."""
    tau: float = 0.005
    """Soft-update rate of the target networks."""
    meta_batch: int = 16
    """Tasks per update."""
    batch_size_per_task: int = 16
    """RL transitions per task and update (oyster: 256; see the module docstring)."""
    embedding_batch_size: int = 64
    """Context transitions per task and update, and for inferring z while collecting."""
    initial_episodes: int = 2
    """Episodes per training task with z from the prior before training."""
    tasks_per_iteration: int = 5
    """Tasks collected in each iteration (oyster's ``num_tasks_sample``)."""
    prior_episodes: int = 2
    """Episodes per collected task with z from the prior (encoder and RL replay)."""
    posterior_episodes: int = 0
    """Episodes per collected task with z from the posterior (encoder and RL replay)."""
    extra_posterior_episodes: int = 2
    """Episodes per collected task with z from the posterior (RL replay only)."""
    train_steps_per_iteration: int = 1000
    """Updates per iteration."""
    policy_mean_reg: float = 1e-3
    """Weight of the squared pre-squash action mean."""
    policy_std_reg: float = 1e-3
    """Weight of the squared log standard deviation."""
    eval_protocol: str = "accumulate"
    """Meta-test protocol (`modules.latent`): "accumulate" (oyster's) or "explore_exploit"."""
    eval_episodes: int = 3
    """Meta-test episodes per held-out task; the last is the post-adaptation one."""
    eval_context_steps: int | None = None
    """Transitions of a held-out task that update its z at meta-test (then z is held); None:
    all of them (``eval_episodes`` horizons)."""
    eval_posterior: str = "sample"
    """z at meta-test: a posterior "sample" (oyster) or its "mean"."""

    positive: ClassVar[tuple[str, ...]] = (
        "iterations",
        "latent_dim",
        "hidden_dim",
        "num_layers",
        "encoder_hidden_dim",
        "encoder_num_layers",
        "meta_batch",
        "batch_size_per_task",
        "embedding_batch_size",
        "initial_episodes",
        "tasks_per_iteration",
        "train_steps_per_iteration",
        "eval_episodes",
        "eval_context_steps",
        "lr",
        "tau",
    )
    non_negative: ClassVar[tuple[str, ...]] = (
        "prior_episodes",
        "posterior_episodes",
        "extra_posterior_episodes",
        "kl_lambda",
        "reward_scale",
        "policy_mean_reg",
        "policy_std_reg",
    )
    config_name: ClassVar[str] = "PEARL config"

    def _problems(self) -> list[str]:
        problems = []
        if not 0 <= self.gamma <= 1:
            problems.append(f"gamma={self.gamma!r} (need 0..1)")
        if self.prior_episodes + self.posterior_episodes == 0:
            problems.append(
                "prior_episodes + posterior_episodes = 0 (a collected task's encoder replay "
                "would stay empty)"
            )
        if self.eval_posterior not in _POSTERIORS:
            problems.append(f"eval_posterior={self.eval_posterior!r} (one of {_POSTERIORS})")
        if self.eval_protocol not in _EVAL_PROTOCOLS:
            problems.append(f"eval_protocol={self.eval_protocol!r} (one of {_EVAL_PROTOCOLS})")
        if self.eval_protocol == "explore_exploit" and self.eval_episodes < 2:
            problems.append(
                f"eval_episodes={self.eval_episodes} with eval_protocol='explore_exploit' (need "
                "2 or more: an exploration episode, then one on its posterior)"
            )
        return problems

    @property
    def episodes_per_iteration(self) -> int:
        """Episodes collected per collected task and iteration."""
        return self.prior_episodes + self.posterior_episodes + self.extra_posterior_episodes


class PEARLTrainer:
    """PEARL's meta-training for one family and one set of real training tasks.

    Args:
        tasks: the meta-training tasks.
        config: hyperparameters.
        device: where networks and envs live.
        seed: seeds network initialisation, envs and sampling.

    Example:
        >>> trainer = PEARLTrainer(NAVIGATION2D.grid([4, 2]), PEARLConfig(reward_scale=100))
        >>> trainer.pretrain()
        >>> while trainer.iteration < trainer.config.iterations:
        ...     metrics = trainer.train_iteration()
        >>> trainer.evaluate(held_out_tasks).post_adaptation_return
    """

    STATE_KEYS: ClassVar[tuple[str, ...]] = (
        "config",
        "family",
        "loss",
        "optimizer",
        "rl_replay",
        "encoder_replay",
        "generator",
        "pretrained",
        "iteration",
        "real_frames",
        "updates",
    )
    """What `state_dict` holds."""

    def __init__(
        self,
        tasks: TaskSet,
        config: PEARLConfig | None = None,
        *,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        self.device = torch.device(device)
        self.env_class, reference, discrete = trainer_env(tasks, self.device, seed)
        self.tasks = tasks
        self.config = c = config or PEARLConfig()
        self.seed = seed
        self.encoder = ProductOfGaussiansEncoder(
            self.env_class.state_dim,
            reference.action_dim,
            c.latent_dim,
            hidden_dim=c.encoder_hidden_dim,
            num_layers=c.encoder_num_layers,
        ).to(self.device)
        make_agent = make_discrete_sac_agent if discrete else make_sac_agent
        nets = {"latent_dim": c.latent_dim, "hidden_dim": c.hidden_dim, "num_layers": c.num_layers}
        self.actor, self.qvalue = make_agent(
            self.env_class, critic_latent_grad=True, device=self.device, **nets
        )
        value = None if discrete else make_value_network(self.env_class, device=self.device, **nets)
        objective = make_sac_loss(
            self.actor,
            self.qvalue,
            discrete=discrete,
            gamma=c.gamma,
            tau=c.tau,
            alpha_init=1.0,
            fixed_alpha=True,
            **({} if value is None else {"value_network": value}),
        )
        self.target_updater = objective.target_updater
        self.loss = PEARLLoss(
            self.encoder,
            objective.loss,
            kl_lambda=c.kl_lambda,
            reward_scale=c.reward_scale,
            policy_mean_reg=c.policy_mean_reg,
            policy_std_reg=c.policy_std_reg,
        )
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=c.lr)
        horizon = self.env_class.horizon
        capacity = (c.initial_episodes + c.iterations * c.episodes_per_iteration) * horizon
        self.rl_replay = TaskReplay(capacity_per_task=capacity, context_length=1, device=device)
        self.encoder_replay = TaskReplay(
            capacity_per_task=capacity, context_length=1, device=device
        )
        self.generator = torch.Generator().manual_seed(seed)
        self.pretrained = False
        self.iteration = 0
        self.real_frames = 0  # real transitions collected
        self.updates = 0  # gradient updates
        self.last_real_return = float("nan")

    # ---- data ---------------------------------------------------------------------------------
    def _seed(self) -> int:
        return int(torch.randint(2**31, (1,), generator=self.generator))

    def _posterior_latents(self, task_ids: list[int]) -> torch.Tensor:
        """Latents sampled from each task's posterior of a context from its encoder replay."""
        context = self.encoder_replay.sample_per_task(
            self.config.embedding_batch_size, task_ids, generator=self.generator
        )
        with torch.no_grad():
            loc, scale = task_posterior(self.encoder, context)
        noise = torch.randn(loc.shape, generator=self.generator).to(loc)
        return loc + scale * noise

    def _collect(
        self, rows: torch.Tensor, episodes: int, *, posterior: bool, to_encoder: bool
    ) -> None:
        """``episodes`` episodes of each task in ``rows``, z re-drawn before each episode."""
        if episodes == 0:
            return
        tasks = self.tasks[rows]
        task_ids = tasks.task_ids.tolist()
        latents = torch.zeros(len(rows), self.config.latent_dim, device=self.device)
        env = TransformedEnv(
            make_meta_env(tasks, seed=self._seed(), device=self.device), LatentContext(latents)
        )
        returns = []
        for _ in range(episodes):
            if posterior:
                latents = self._posterior_latents(task_ids)
            else:
                latents = torch.randn(latents.shape, generator=self.generator).to(latents)
            env.transform.set_latents(latents)
            with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                episode = env.rollout(env.horizon, self.actor, break_when_any_done=False)
            # Only what the losses read: smaller records make per-task sampling faster.
            episode = episode.select(*_STORED_KEYS)
            self.rl_replay.extend(episode)
            if to_encoder:
                self.encoder_replay.extend(episode)
            self.real_frames += episode.numel()
            returns.append(episode.get((keys.NEXT, keys.REWARD)).sum(1).mean())
        self.last_real_return = float(torch.stack(returns).mean())

    def pretrain(self, *, progress: bool = False) -> None:
        """Collects the initial prior-z episodes of every training task (once).

        ``progress`` is accepted for the runner's interface; this step takes about a second.
        """
        if self.pretrained:
            return
        rows = torch.arange(len(self.tasks))
        self._collect(rows, self.config.initial_episodes, posterior=False, to_encoder=True)
        self.pretrained = True

    def collect(self) -> None:
        """One iteration's data collection (see the module docstring)."""
        c = self.config
        count = min(c.tasks_per_iteration, len(self.tasks))
        rows = torch.randperm(len(self.tasks), generator=self.generator)[:count]
        self.encoder_replay.clear(self.tasks[rows].task_ids.tolist())
        self._collect(rows, c.prior_episodes, posterior=False, to_encoder=True)
        self._collect(rows, c.posterior_episodes, posterior=True, to_encoder=True)
        self._collect(rows, c.extra_posterior_episodes, posterior=True, to_encoder=False)

    # ---- updates ------------------------------------------------------------------------------
    def _meta_batch(self) -> list[int]:
        N, M = len(self.tasks), self.config.meta_batch
        if M <= N:
            rows = torch.randperm(N, generator=self.generator)[:M]
        else:
            rows = torch.randint(N, (M,), generator=self.generator)
        return self.tasks.task_ids[rows].tolist()

    def update(self) -> TensorDict:
        """One gradient step of every network on one meta-batch; returns the loss terms."""
        c = self.config
        task_ids = self._meta_batch()
        context = self.encoder_replay.sample_per_task(
            c.embedding_batch_size, task_ids, generator=self.generator
        )
        batch = self.rl_replay.sample_per_task(
            c.batch_size_per_task, task_ids, generator=self.generator
        )
        terms = self.loss(self.loss.meta_batch(context, batch))
        total = sum(v for k, v in terms.items() if k.startswith("loss_"))
        self.optimizer.zero_grad()
        total.backward()
        self.optimizer.step()
        self.target_updater.step()
        self.updates += 1
        return terms.detach()

    def train_iteration(self) -> TensorDict:
        """Collects, then updates; returns the last update's terms and collection stats."""
        self.pretrain()
        self.collect()
        terms = TensorDict({}, [])
        for _ in range(self.config.train_steps_per_iteration):
            terms = self.update()
        self.iteration += 1
        out = {k: float(v) for k, v in terms.items()}
        out["real_frames"] = float(self.real_frames)
        out["real_return"] = self.last_real_return
        return TensorDict(out, [])

    # ---- evaluation ---------------------------------------------------------------------------
    def evaluate(
        self, tasks: TaskSet, *, num_episodes: int | None = None, seed: int = 0
    ) -> AdaptationResult:
        """Meta-test on ``tasks`` (see the module docstring); the last episode is post-adaptation.

        ``num_episodes``: default ``eval_episodes``.
        """
        c = self.config
        env = make_meta_env(tasks, seed=seed, device=self.device)
        num_episodes = c.eval_episodes if num_episodes is None else num_episodes
        return meta_test(
            env,
            self.encoder,
            self.actor,
            num_episodes=num_episodes,
            context_steps=c.eval_context_steps or num_episodes * env.horizon,
            protocol=c.eval_protocol,
            posterior=c.eval_posterior,
            generator=torch.Generator(device=self.device).manual_seed(seed),
        )

    @torch.no_grad()
    def latent_quality(
        self, tasks: TaskSet, adapted: AdaptationResult, *, seed: int = 0
    ) -> dict[str, float]:
        """`evaluation.latent_quality` of meta-test's z on ``tasks``.

        Training tasks' z: the posterior means of a context from their encoder replay; a
        held-out task's own z: the posterior of two random-policy episodes of it.
        """
        train, _ = self._stored_posterior(seed)
        own_data = collect_transitions(
            tasks, rollouts_per_task=2, policy="random", seed=seed, device=self.device
        )
        own, _ = task_posterior(self.encoder, own_data.reshape(len(tasks), -1))
        return latent_quality(
            self.tasks.family, train, self.tasks.factors, adapted.latents, tasks.factors, own
        )

    def _stored_posterior(self, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``loc, scale`` ``[N, Z]`` of each training task from a context of its encoder replay.

        Drawn with a generator of its own, which leaves the training streams alone.
        """
        generator = torch.Generator().manual_seed(seed)
        context = self.encoder_replay.sample_per_task(
            self.config.embedding_batch_size, self.tasks.task_ids.tolist(), generator=generator
        )
        return task_posterior(self.encoder, context, num_actions=self.loss.num_actions)

    @torch.no_grad()
    def training_task_metrics(self, *, seed: int = 0) -> dict[str, float]:
        """On the training tasks: an RL failure told apart from an inference failure.

        ``train_stored_return``: the return with z from each task's stored context (oyster's
        evaluation of its training tasks); ``train_adapted_return``: meta-test's from fresh
        episodes of the same tasks; ``train_task_identification``: how often meta-test's z lies
        nearest its own task's stored z (`task_identification`; chance 1 / N). A high stored
        and a low adapted return, with identification near chance, is an encoder that
        memorised its training trajectories.
        """
        loc, scale = self._stored_posterior(seed)
        if self.config.eval_posterior == "sample":
            noise = torch.randn(loc.shape, generator=torch.Generator().manual_seed(seed))
            stored_z = loc + scale * noise.to(loc.device)
        else:
            stored_z = loc
        env = make_meta_env(self.tasks, seed=seed, device=self.device)
        # As many episodes as meta-test: both last episodes start from the same draws.
        episodes = self.config.eval_episodes
        stored = evaluate_fixed_latents(env, self.actor, stored_z, num_episodes=episodes)
        adapted = self.evaluate(self.tasks, seed=seed)
        return {
            "train_stored_return": stored.post_adaptation_return,
            "train_adapted_return": adapted.post_adaptation_return,
            "train_task_identification": task_identification(loc, adapted.latents),
        }

    @torch.no_grad()
    def prior_context_return(self, tasks: TaskSet, *, seed: int = 0) -> float:
        """The return on ``tasks`` with z from a context gathered as the encoder replay's is.

        ``prior_episodes`` episodes of each task acting on prior samples of z (as collection
        fills the encoder replay), a context of ``embedding_batch_size`` of their transitions,
        z from its posterior, held for ``eval_episodes`` episodes; the last one's return. Set
        beside meta-test's return on the same tasks, it tells an encoder that cannot read new
        tasks from one that reads them from such data but not from meta-test's own episodes.
        Drawn with streams of its own, which leave training's alone.
        """
        N, Z = len(tasks), self.config.latent_dim
        generator = torch.Generator().manual_seed(seed)
        env = TransformedEnv(
            make_meta_env(tasks, seed=_CONTEXT_SEED_OFFSET + seed, device=self.device),
            LatentContext(torch.zeros(N, Z, device=self.device)),
        )
        episodes = []
        with torch.random.fork_rng(devices=[]), set_exploration_type(ExplorationType.RANDOM):
            torch.manual_seed(seed)  # the actor's action noise
            for _ in range(max(self.config.prior_episodes, 1)):
                env.transform.set_latents(torch.randn(N, Z, generator=generator).to(self.device))
                episodes.append(env.rollout(env.horizon, self.actor, break_when_any_done=False))
        data = torch.cat(episodes, dim=1)  # [N, episodes x horizon]
        picks = torch.randint(
            data.shape[1], (N, self.config.embedding_batch_size), generator=generator
        )
        context = data[torch.arange(N)[:, None], picks.to(self.device)]
        loc, scale = task_posterior(self.encoder, context, num_actions=self.loss.num_actions)
        if self.config.eval_posterior == "sample":
            loc = loc + scale * torch.randn(loc.shape, generator=generator).to(loc)
        held = evaluate_fixed_latents(
            make_meta_env(tasks, seed=seed, device=self.device),
            self.actor,
            loc,
            num_episodes=self.config.eval_episodes,
        )
        return held.post_adaptation_return

    def evaluate_prior(self, tasks: TaskSet, *, seed: int = 0) -> AdaptationResult:
        """The policy with z at the prior mean, knowing nothing of the task."""
        env = make_meta_env(tasks, seed=seed, device=self.device)
        latents = torch.zeros(len(tasks), self.config.latent_dim, device=self.device)
        return evaluate_fixed_latents(env, self.actor, latents)

    def close(self) -> None:
        """Nothing to release: PEARL steps its envs in this process."""

    # ---- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Networks (with targets), optimiser, both replays, generator and counters."""
        return {
            "config": config_fields(self.config),
            "family": self.tasks.family.name,
            "loss": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "rl_replay": self.rl_replay.state_dict(),
            "encoder_replay": self.encoder_replay.state_dict(),
            "generator": self.generator.get_state(),
            "pretrained": self.pretrained,
            "iteration": self.iteration,
            "real_frames": self.real_frames,
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores `state_dict`; refuses a state of another family or config."""
        check_trainer_state(
            state,
            what="PEARL",
            keys=self.STATE_KEYS,
            family=self.tasks.family.name,
            configs={"config": self.config},
        )
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.rl_replay.load_state_dict(state["rl_replay"])
        self.encoder_replay.load_state_dict(state["encoder_replay"])
        self.generator.set_state(state["generator"])
        self.pretrained = bool(state["pretrained"])
        self.iteration = int(state["iteration"])
        self.real_frames = int(state["real_frames"])
        self.updates = int(state["updates"])
