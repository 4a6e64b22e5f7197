# Over 400 lines: one trainer; collection, labels, imagination and SAC share its state.
"""MetaDreamer's meta-training loop: the alternation of the paper's meta-training pseudocode.

Each `MetaDreamerTrainer.iteration` (after a first `pretrain` on random-policy data):

1. collects, through one `MixedSourceCollector`, real episodes of every training task with the
   policy conditioned on the task's posterior z (R), decoder rollouts conditioned on the same
   latents (IR) and decoder rollouts of imaginary latents interpolated by Eq. 2 (I), each from
   real start states; R goes to the per-task replay B, IR and I to the imagined buffer B~;
2. trains the encoder-decoder on context windows of B (Eq. 6);
3. trains the z-conditioned SAC agent: each update is ``alpha_PR * L(B) + alpha_PI * L(B~)``
   (critic, actor and temperature losses of TorchRL's `SACLoss` / `DiscreteSACLoss`, in one
   call on both batches, `weighted_sources`). Real
   transitions get the z the policy acts on at meta-test: the online posterior of the steps
   before them in their episode (``real_latent``; PEARL's sample of a random context window's
   posterior is an option); imagined ones carry the latent they were imagined with. z enters
   the agent detached: no policy gradient reaches the encoder or decoder.

Steps 2 and 3 run at once by default (``concurrent_updates``): the encoder steps on a second
thread, beside the SAC updates, whose labels are then drawn first.

Imagination uses the latents and decoder of the previous iteration's end, i.e. step 1 of
iteration k is the imagination step of the pseudocode's iteration k-1; the order of work is the
same. ``oracle=True`` replaces z by the normalised true factors (no encoder, no imagination),
the upper bound the paper's policies are compared with. Everything is resumable through
`state_dict` at iteration boundaries.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Iterator
from functools import partial
from typing import Any, ClassVar

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import LazyTensorStorage, OneHot, TensorDictReplayBuffer

from metadreamer_rl import keys
from metadreamer_rl.algorithms.concurrency import beside
from metadreamer_rl.algorithms.encoder_decoder import EncoderDecoderConfig, EncoderDecoderTrainer
from metadreamer_rl.algorithms.metadreamer_config import MetaDreamerConfig
from metadreamer_rl.algorithms.timing import PhaseTimes, timed_call
from metadreamer_rl.checkpoint import check_trainer_state, with_current_names
from metadreamer_rl.collectors.mixed_source import MixedSourceCollector, Source
from metadreamer_rl.collectors.worker_posterior import PolicyPosterior
from metadreamer_rl.config import config_fields
from metadreamer_rl.data import TaskReplay, collect_transitions
from metadreamer_rl.data.collection import seeded_worker_env, split_tasks
from metadreamer_rl.evaluation.adaptation import (
    AdaptationResult,
    evaluate_fixed_latents,
    meta_test,
)
from metadreamer_rl.evaluation.between_tasks import between_task_error
from metadreamer_rl.evaluation.latent_quality import latent_quality
from metadreamer_rl.evaluation.metrics.base import task_mean_posterior, window_posterior
from metadreamer_rl.families import get_env_class, make_meta_env
from metadreamer_rl.imagination import (
    ImaginedMetaEnv,
    active_dimensions,
    interpolate_latents,
    start_observation_pool,
)
from metadreamer_rl.modules.actor_critic import (
    make_discrete_sac_agent,
    make_sac_agent,
    make_sac_loss,
)
from metadreamer_rl.modules.latent import OnlinePosterior, explored_latents
from metadreamer_rl.modules.latent import normalised_factors as _normalised
from metadreamer_rl.modules.relabel import online_labelled, sample_labelable
from metadreamer_rl.objectives.source_mix import weighted_sources
from metadreamer_rl.tasks import TaskSet

__all__ = ["MetaDreamerConfig", "MetaDreamerTrainer", "normalised_factors"]

_SAC_TERMS = ("loss_actor", "loss_qvalue", "loss_alpha")


def normalised_factors(tasks: TaskSet) -> torch.Tensor:
    """The tasks' true factors mapped to [-1, 1] over the family's ranges: the oracle's latent."""
    return _normalised(tasks.factors, tasks.family)


class MetaDreamerTrainer:
    """The whole of MetaDreamer's meta-training for one family and one set of real tasks.

    Args:
        tasks: the real meta-training tasks (one env row each).
        config: loop hyperparameters.
        model_config: encoder-decoder hyperparameters.
        device: where networks and envs live.
        seed: seeds networks, envs and sampling.

    Example:
        >>> trainer = MetaDreamerTrainer(splits.train, MetaDreamerConfig(sources=("R", "I")))
        >>> trainer.pretrain()
        >>> while trainer.iteration < trainer.config.iterations:
        ...     metrics = trainer.train_iteration()
        >>> trainer.evaluate(splits.interpolation).post_adaptation_return
    """

    STATE_KEYS: ClassVar[tuple[str, ...]] = (
        "config",
        "model_config",
        "family",
        "encoder_decoder",
        "label_encoder",
        "sac",
        "optimizer",
        "replay",
        "imagined",
        "collector",
        "generator",
        "pretrained",
        "iteration",
        "real_frames",
        "updates",
    )
    """What `state_dict` holds."""
    RENAMED: ClassVar[dict[str, str]] = {"policy_updates": "updates"}
    """State keys of checkpoints written before the counters had one name each."""

    def __init__(
        self,
        tasks: TaskSet,
        config: MetaDreamerConfig | None = None,
        model_config: EncoderDecoderConfig | None = None,
        *,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        self.tasks = tasks
        self.config = c = config or MetaDreamerConfig()
        self.model_config = model_config or EncoderDecoderConfig()
        self.env_class = get_env_class(tasks.family.name)
        self.device = torch.device(device)
        self.seed = seed
        self.encoder_decoder = EncoderDecoderTrainer(
            self.env_class, self.model_config, device=self.device, seed=seed
        )
        encoder = self.encoder_decoder.encoder
        # The encoder every z the policy sees comes from (see `label_encoder_tau`).
        self.label_encoder = copy.deepcopy(encoder) if c.label_encoder_tau < 1 else encoder
        self.label_encoder.requires_grad_(c.label_encoder_tau == 1)
        horizon = self.env_class.horizon
        L = self.model_config.context_length
        # Room for every real episode of the run: none is dropped.
        self.replay = TaskReplay(
            capacity_per_task=max(c.real_episodes * horizon, L),
            context_length=L,
            device=self.device,
        )
        self.imagined = TensorDictReplayBuffer(
            storage=LazyTensorStorage(c.imagined_capacity), batch_size=c.batch_size
        )
        latent_dim = tasks.family.num_factors if c.oracle else self.model_config.latent_dim
        real_env = make_meta_env(tasks, seed=seed, device=self.device)
        make_agent = (
            make_discrete_sac_agent if isinstance(real_env.action_spec, OneHot) else make_sac_agent
        )
        self.actor, self.qvalue = make_agent(
            self.env_class,
            latent_dim=latent_dim,
            hidden_dim=c.hidden_dim,
            num_layers=c.num_layers,
            device=self.device,
        )
        self.objective = make_sac_loss(
            self.actor,
            self.qvalue,
            discrete=make_agent is make_discrete_sac_agent,
            gamma=c.gamma,
            tau=c.tau,
            alpha_init=c.alpha_init,
        )
        self.optimizer = torch.optim.Adam(self.objective.loss.parameters(), lr=c.lr)
        self.collector = self._make_collector(real_env, latent_dim)
        # Row of each real task id, to look up a sampled transition's posterior.
        ids = tasks.task_ids.to(self.device)
        self._row_of = torch.full((int(ids.max()) + 1,), -1, dtype=torch.long, device=self.device)
        self._row_of[ids] = torch.arange(len(ids), device=self.device)
        self.generator = torch.Generator().manual_seed(seed)
        self._posteriors: tuple[torch.Tensor, torch.Tensor] | None = None
        self._online_batches: Iterator[TensorDictBase] | None = None
        self.last_real_return = float("nan")
        self.times = PhaseTimes()
        """Wall-clock seconds of the last iteration's phases (its ``seconds_*`` metrics)."""
        self.pretrained = False
        self.iteration = 0
        self.real_frames = 0
        self.updates = 0
        """SAC updates so far."""

    # ---- construction -------------------------------------------------------------------------
    def _make_collector(self, real_env, latent_dim: int) -> MixedSourceCollector:
        c, N, S = self.config, len(self.tasks), self.env_class.state_dim
        frames = N * self.env_class.horizon * c.episodes_per_iteration
        imagined_envs: dict[str, ImaginedMetaEnv] = {}
        ratios = {"R": 1.0}
        for label, num_tasks in (("IR", N), ("I", c.num_imaginary_tasks)):
            if label not in c.sources:
                continue
            rows = num_tasks * c.imagined_rollouts_per_task
            imagined_envs[label] = ImaginedMetaEnv(
                self.env_class,
                self.encoder_decoder.decoder,
                torch.zeros(rows, latent_dim),  # placeholders until the first iteration
                torch.zeros(rows, 1, S),
                horizon=c.imagination_horizon,
                device=self.device,
                seed=self.seed + len(imagined_envs) + 1,
            )
            ratios[label] = rows * c.imagination_horizon / frames
        if c.real_workers > 1:
            real_env.close()  # it gave the specs; the workers build their own
            real_env = [
                partial(seeded_worker_env, part, 1, self.seed + i, self.device)
                for i, part in enumerate(split_tasks(self.tasks, c.real_workers))
            ]
        provider = None
        if c.acts_on_online_posterior:
            # In workers the posterior runs with the policy, whose weights TorchRL syncs.
            posterior = PolicyPosterior if c.real_workers > 1 else OnlinePosterior
            provider = posterior(
                self.label_encoder,
                context_steps=self.model_config.context_length,
                protocol=c.protocol,
            )
        return MixedSourceCollector(
            self.actor,
            real_env,
            torch.zeros(N, latent_dim),
            real_latent_provider=provider,
            imagined_real_env=imagined_envs.get("IR"),
            imaginary_env=imagined_envs.get("I"),
            frames_per_batch=frames,
            ratios=ratios,
        )

    # ---- latents ------------------------------------------------------------------------------
    @property
    def online_latents(self) -> bool:
        """Whether real episodes act on, and are labelled with, the protocol's online z."""
        return not self.config.oracle and self.config.real_latent == "online"

    @property
    def explores_randomly(self) -> bool:
        """Whether each iteration's real episodes act on the posterior of a random episode.

        Whatever ``real_latent`` labels them with: collection reproduces the protocol.
        """
        return self.config.explores_randomly

    def _oracle_latents(self, tasks: TaskSet) -> torch.Tensor:
        """The oracle's input: the normalised true factors, or zeros for the blind twin."""
        z = normalised_factors(tasks).to(self.device)
        return torch.zeros_like(z) if self.config.blind else z

    @torch.no_grad()
    def task_posteriors(
        self, *, encoder: nn.Module | None = None, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posteriors of ``posterior_windows`` stored windows per task: ``[N, W, Z]``.

        ``encoder``: the label encoder by default; ``generator``: draws the windows (None:
        torch's global one).
        """
        if self.config.oracle:
            z = self._oracle_latents(self.tasks)[:, None]
            return z, torch.zeros_like(z)
        context = self.replay.sample_context(
            self.config.posterior_windows, self.tasks.task_ids.tolist(), generator=generator
        )
        return window_posterior(self.label_encoder if encoder is None else encoder, context)

    @torch.no_grad()
    def _update_label_encoder(self) -> None:
        tau = self.config.label_encoder_tau
        if tau == 1:
            return  # the label encoder is the trained encoder
        trained = self.encoder_decoder.encoder.parameters()
        for label, param in zip(self.label_encoder.parameters(), trained, strict=True):
            label.lerp_(param, tau)

    def imaginary_latents(self, task_latents: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        """``num_imaginary_tasks`` latents drawn from the Eq. 2 set of the task latents."""
        c = self.config
        active = active_dimensions(
            task_latents.reshape(-1, task_latents.shape[-1]),
            scale.reshape(-1, scale.shape[-1]),
            kl_threshold=c.active_kl_threshold,
        )
        candidates = interpolate_latents(
            task_latents.mean(1),
            active,
            density=c.interpolation_density,
            noise=c.interpolation_noise,
            tolerance=c.interpolation_tolerance,
            kinds=c.imaginary_kinds,
            generator=self.generator,
        ).latents
        if len(candidates) == 0:
            # The encoder separates no two tasks on any active dimension yet (early training):
            # imagine around the centre of the real tasks rather than stop the run.
            warnings.warn(
                f"Eq. 2 gave no imaginary task of kinds {c.imaginary_kinds} (no active latent "
                "dimension separates the real tasks yet); imagining the real tasks' mean latent",
                RuntimeWarning,
                stacklevel=2,
            )
            candidates = task_latents.mean((0, 1))[None]
        pick = torch.randint(len(candidates), (c.num_imaginary_tasks,), generator=self.generator)
        return candidates[pick]

    # ---- training -----------------------------------------------------------------------------
    def pretrain(self, *, progress: bool = False) -> None:
        """Random-policy episodes of every task, then the first encoder-decoder training."""
        if self.pretrained:
            return
        c = self.config
        # These episodes are SAC's first data as well as the encoder's context, so their
        # actions are uniform: a family's exploration weights, tuned for context (v0's rare
        # lane changes), would leave the policy few examples of the actions it rarely draws.
        self._store_real(
            self._random_episodes(c.initial_episodes, seed=self.seed, family_action_weights=False)
        )
        if not c.oracle:
            self.encoder_decoder.train(self.replay, c.encoder_pretrain_steps, progress=progress)
            # The label encoder starts from the pretrained weights: averaging toward them from
            # the random initialisation would mix two unrelated networks for many iterations.
            self.label_encoder.load_state_dict(self.encoder_decoder.encoder.state_dict())
        self.pretrained = True

    def _random_episodes(
        self, episodes: int, *, seed: int, family_action_weights: bool = True
    ) -> TensorDictBase:
        """``episodes`` random-policy episodes per task ``[N * e, T]``, labelled with z = 0."""
        data = collect_transitions(
            self.tasks,
            rollouts_per_task=episodes,
            policy="random",
            seed=seed,
            device=self.device,
            family_action_weights=family_action_weights,
        )
        # The replay's keys are the collector's: a key only these episodes carry would hold
        # uninitialised memory in the rows the collector writes.
        data = data.exclude(keys.IS_INIT, (keys.NEXT, keys.IS_INIT))
        # The random policy acted on no z: the prior's, what an exploration episode acts on.
        latent_dim = self.collector.real_latents.shape[-1]
        self._label(data, torch.zeros(len(data), latent_dim, device=data.device))
        return data

    @staticmethod
    def _label(data: TensorDictBase, latents: torch.Tensor) -> None:
        """Sets one z per row ``[E, Z]`` on episodes ``[E, T]`` (for s and s')."""
        z = latents[:, None].expand(*data.shape, latents.shape[-1]).clone()
        data.set(keys.LATENT_SAMPLE, z)
        data.set((keys.NEXT, *keys.LATENT_SAMPLE), z.clone())

    def _store_real(self, data: TensorDictBase) -> None:
        """Real transitions into B, counted.

        B keeps the entries it started with (the random episodes'): the collector's
        transitions also carry the policy's outputs (loc, scale, its latent input), which SAC
        recomputes and the later random episodes of explore-exploit lack.
        """
        entries = self.replay.entries
        if entries:
            data = data.select(*entries)
        self.replay.extend(data)
        self.real_frames += data.numel()

    def explore(self) -> torch.Tensor:
        """A random-action episode per task into B; ``[N, Z]``: the z revealed after each."""
        seed = int(torch.randint(2**31, (1,), generator=self.generator))
        with self.times.phase("seconds_explore"):
            data = self._random_episodes(1, seed=seed)
        z = explored_latents(
            self.label_encoder, data, context_steps=self.model_config.context_length
        )
        if self.config.label_explored:
            self._label(data, z)
        self._store_real(data)
        return z

    def collect(self) -> dict[str, int]:
        """Step 1: real, imagined-real and imaginary rollouts into B and B~; frames per source."""
        c, rows = self.config, self.config.imagined_rollouts_per_task
        loc, scale = self.task_posteriors()
        real = self.explore() if self.explores_randomly else loc.mean(1)
        update: dict[str, torch.Tensor] = {"real": real}
        if "IR" in c.sources:
            update["imagined_real_starts"] = self._start_pool().repeat_interleave(rows, 0)
        if "I" in c.sources:
            update["imaginary"] = self.imaginary_latents(loc, scale).repeat_interleave(rows, 0)
            # Each imaginary task starts from the real states of a randomly chosen real task.
            owner = torch.randint(len(real), (c.num_imaginary_tasks,), generator=self.generator)
            update["imaginary_starts"] = self._start_pool()[owner].repeat_interleave(rows, 0)
        provider = self.collector.real_latent_provider
        if isinstance(provider, OnlinePosterior | PolicyPosterior):
            provider.start_task()  # fresh contexts for every task
        self.collector.set_latents(**update)
        batch = self.collector.next()
        if c.fresh_imagination:
            self.imagined.empty()
        frames = {}
        for label in batch.keys():  # noqa: SIM118 (iterating a TensorDict walks its batch dim)
            data = batch[label].exclude("collector")
            frames[label] = data.numel()
            if label == Source.REAL.label:
                self._store_real(data)
                episodes = len(data) * c.episodes_per_iteration  # rows are tasks
                self.last_real_return = float(data.get((keys.NEXT, keys.REWARD)).sum() / episodes)
            else:
                self.imagined.extend(data.reshape(-1).exclude(keys.STEP_COUNT))
        return frames

    def _start_pool(self) -> torch.Tensor:
        """``[N, P, S]``: every observation of two fresh windows per task, to imagine from."""
        return start_observation_pool(
            self.replay, task_ids=self.tasks.task_ids.tolist(), windows_per_task=2
        )

    def prepare_policy_data(self) -> None:
        """Draws or labels what the next policy updates need of the real transitions.

        Under the online protocol with relabelling: this iteration's real batches, drawn now
        and labelled with the label encoder's online z (`online_labelled`), so that labelling
        costs what the batches hold, not what the replay does.
        """
        c = self.config
        self._posteriors, self._online_batches = None, None
        if not self.online_latents:
            self._posteriors = self.task_posteriors()
        elif c.relabel and c.protocol == "online":
            drawn = c.policy_updates_per_iteration * c.batch_size
            labelled = online_labelled(
                self.label_encoder,
                self.replay,
                *sample_labelable(self.replay, drawn, max_episodes=c.label_episodes),
                context_steps=self.model_config.context_length,
            )
            self._online_batches = iter(labelled.split(c.batch_size))

    def _real_batch(self) -> TensorDictBase:
        c = self.config
        if self._online_batches is not None:
            return next(self._online_batches)
        real = self.replay.sample(c.batch_size)
        if self._posteriors is None:
            return real  # the z each transition's behaviour acted on, stored by collection
        loc, scale = self._posteriors
        rows = self._row_of[real.get(keys.TASK_ID).reshape(-1).to(self.device)]
        if c.real_latent == "task" or c.oracle:
            z = loc.mean(1)[rows]
        else:
            window = torch.randint(loc.shape[1], rows.shape, device=self.device)
            z = loc[rows, window]
            if c.real_latent == "sample":
                z = z + scale[rows, window] * torch.randn_like(z)
        real.set(keys.LATENT_SAMPLE, z)
        real.set((keys.NEXT, *keys.LATENT_SAMPLE), z)
        return real

    def policy_update(self) -> TensorDict:
        """One SAC step on ``alpha_PR * L(B) + alpha_PI * L(B~)``; returns detached metrics.

        Both means come from one loss call on the two batches together (`weighted_sources`).
        Call `prepare_policy_data` first (`train_iteration` does).
        """
        c = self.config
        sources = [(self._real_batch(), c.alpha_pr)]
        if len(self.imagined) > 0 and c.alpha_pi > 0:
            sources.append((self.imagined.sample().to(self.device), c.alpha_pi))
        batch, factor = weighted_sources(self.objective.loss, sources)
        out = self.objective.loss(batch)
        loss = factor * sum(out[k] for k in _SAC_TERMS)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.objective.target_updater.step()
        self.updates += 1
        return TensorDict({k: out[k].detach() for k in (*_SAC_TERMS, "alpha", "entropy")}, [])

    def train_iteration(self) -> TensorDict:
        """One pass of collect, encoder-decoder training and policy training; its metrics."""
        if not self.pretrained:
            raise RuntimeError("call pretrain() before train_iteration()")
        c = self.config
        self.times = times = PhaseTimes()
        with times.phase("seconds_iteration"):
            with times.phase("seconds_collect"):
                frames = self.collect()
            encoder_steps = None
            if not c.oracle and c.encoder_steps_per_iteration > 0:
                target = self.encoder_decoder.iteration + c.encoder_steps_per_iteration
                steps = partial(self.encoder_decoder.train, self.replay, target, progress=False)
                encoder_steps = timed_call(times, "seconds_encoder", steps)
            ed_metrics = TensorDict({}, [])
            if encoder_steps is not None and not c.concurrent_updates:
                ed_metrics, encoder_steps = encoder_steps(), None
                self._update_label_encoder()
            # The labels are drawn before the encoder steps that may run beside the updates.
            # The encoder's trainer draws from its own generator, SAC from torch's.
            with times.phase("seconds_labels"):
                self.prepare_policy_data()
            sac_metrics = TensorDict({}, [])
            with beside(encoder_steps) as pending, times.phase("seconds_updates"):
                for _ in range(c.policy_updates_per_iteration):
                    sac_metrics = self.policy_update()
            if pending is not None:
                ed_metrics = pending.result()
                self._update_label_encoder()
        self.iteration += 1
        out = {f"frames_{label}": float(n) for label, n in frames.items()}
        out["real_frames"] = float(self.real_frames)
        out["real_return"] = self.last_real_return  # per task and episode, while collecting
        for name in ("loss", "reconstruction_error", "kl"):
            if name in ed_metrics:
                out[f"encoder_{name}"] = float(ed_metrics[name])
        out.update({k: float(v) for k, v in sac_metrics.items()})
        # Where the time went: the phases above (exploration's among them), collection by source.
        times.update({f"seconds_{label}": s for label, s in self.collector.seconds.items()})
        out.update(times)
        return TensorDict(out, [])

    # ---- evaluation ---------------------------------------------------------------------------
    def evaluate(
        self,
        tasks: TaskSet,
        *,
        num_episodes: int | None = None,
        seed: int = 0,
        protocol: str | None = None,
        exploration: str | None = None,
    ) -> AdaptationResult:
        """Meta-test on held-out tasks (the oracle acts on the true factors).

        ``num_episodes`` defaults to ``eval_episodes``, ``protocol`` and ``exploration`` to
        those training reproduces (`MetaDreamerConfig`).
        """
        num_episodes = num_episodes or self.config.eval_episodes
        env = make_meta_env(tasks, seed=seed, device=self.device)
        if self.config.oracle:
            latents = self._oracle_latents(tasks)
            return evaluate_fixed_latents(env, self.actor, latents, num_episodes=num_episodes)
        return meta_test(
            env,
            self.label_encoder,
            self.actor,
            num_episodes=num_episodes,
            context_steps=self.model_config.context_length,
            protocol=protocol or self.config.protocol,
            exploration=exploration or self.config.exploration,
            seed=seed,
        )

    @torch.no_grad()
    def own_latents(self, tasks: TaskSet, *, seed: int = 0) -> torch.Tensor:
        """Each task's own z ``[M, Z]``, from plenty of its own data.

        The label encoder's mean posterior over the windows of two random-policy episodes of
        the task (the kind of data the encoder is pretrained on).
        """
        data = collect_transitions(
            tasks, rollouts_per_task=2, policy="random", seed=seed, device=self.device
        )
        return task_mean_posterior(
            self.label_encoder, data, len(tasks), self.model_config.context_length
        )

    def latent_quality(
        self, tasks: TaskSet, adapted: AdaptationResult, *, seed: int = 0
    ) -> dict[str, float]:
        """`evaluation.latent_quality` of meta-test's z on ``tasks`` (empty for the oracle)."""
        if self.config.oracle or adapted.latents is None:
            return {}
        return latent_quality(
            self.tasks.family,
            self.task_posteriors()[0].mean(1),
            self.tasks.factors,
            adapted.latents,
            tasks.factors,
            self.own_latents(tasks, seed=seed),
        )

    @torch.no_grad()
    def between_task_error(self, *, seed: int = 0) -> dict[str, float]:
        """`evaluation.between_task_error` of the trained encoder-decoder (empty for the oracle).

        The training tasks' z are the trained encoder's mean posteriors of their stored
        context, as the imagined-context term mixes them.
        """
        if self.config.oracle:
            return {}
        encoder = self.encoder_decoder.encoder
        generator = torch.Generator().manual_seed(seed)
        return between_task_error(
            encoder,
            self.encoder_decoder.decoder,
            self.tasks,
            self.task_posteriors(encoder=encoder, generator=generator)[0].mean(1),
            context_length=self.model_config.context_length,
            seed=seed,
            device=self.device,
            actor=self.actor,
        )

    def evaluate_prior(self, tasks: TaskSet, *, seed: int = 0) -> AdaptationResult:
        """The same policy with z at the prior mean: what it does knowing nothing of the task."""
        env = make_meta_env(tasks, seed=seed, device=self.device)
        latent_dim = self.collector.real_latents.shape[-1]
        return evaluate_fixed_latents(env, self.actor, torch.zeros(len(tasks), latent_dim))

    def close(self) -> None:
        """Shuts down the collector (and its worker processes, with ``real_workers > 1``)."""
        self.collector.shutdown()

    # ---- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers, replay (B and B~), collector, generators and counters."""
        return {
            "config": config_fields(self.config),
            "model_config": config_fields(self.model_config),
            "family": self.tasks.family.name,
            "encoder_decoder": self.encoder_decoder.state_dict(),
            "label_encoder": self.label_encoder.state_dict(),
            "sac": self.objective.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay": self.replay.state_dict(),
            "imagined": self.imagined.state_dict(),
            "collector": self.collector.state_dict(),
            "generator": self.generator.get_state(),
            "pretrained": self.pretrained,
            "iteration": self.iteration,
            "real_frames": self.real_frames,
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores `state_dict`; refuses a state of another family or config."""
        state = with_current_names(state, self.RENAMED)
        check_trainer_state(
            state,
            what="MetaDreamer",
            keys=self.STATE_KEYS,
            family=self.tasks.family.name,
            configs={"config": self.config, "model_config": self.model_config},
        )
        self.encoder_decoder.load_state_dict(state["encoder_decoder"])
        self.label_encoder.load_state_dict(state["label_encoder"])
        self.objective.loss.load_state_dict(state["sac"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.replay.load_state_dict(state["replay"])
        self.imagined.load_state_dict(state["imagined"])
        # `collect` starts every source's episodes with its first `set_latents`.
        self.collector.load_state_dict(state["collector"], reset=False)
        self.generator.set_state(state["generator"])
        self.pretrained = bool(state["pretrained"])
        self.iteration = int(state["iteration"])
        self.real_frames = int(state["real_frames"])
        self.updates = int(state["updates"])
