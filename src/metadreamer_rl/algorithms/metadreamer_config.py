"""`MetaDreamerConfig`: the hyperparameters of MetaDreamer's meta-training loop and their checks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from metadreamer_rl.collectors.mixed_source import Source
from metadreamer_rl.config import Config
from metadreamer_rl.imagination.interpolation import KINDS
from metadreamer_rl.modules.latent import COLLECTION_PROTOCOLS, EXPLORATIONS

__all__ = ["REAL_LATENTS", "MetaDreamerConfig"]

REAL_LATENTS = ("online", "task", "mean", "sample")


@dataclass
class MetaDreamerConfig(Config):
    """Hyperparameters of the meta-training loop (the encoder-decoder has its own config)."""

    sources: tuple[str, ...] = ("R",)
    """Data sources: "R" always, plus "IR" (MDP-imagination of the real tasks) and/or "I"."""
    oracle: bool = False
    """Condition on the normalised true factors instead of z (the oracle; R only)."""
    blind: bool = False
    """With ``oracle``: condition on zeros instead, the task-blind SAC trained on every task."""
    iterations: int = 30
    """Meta-training iterations after pretraining."""
    initial_episodes: int = 4
    """Random-policy episodes per task collected before training starts."""
    episodes_per_iteration: int = 1
    """Real episodes per task collected with the policy in every iteration."""
    real_workers: int = 1
    """Processes stepping the real tasks' envs (TorchRL's `MultiSyncCollector`), the tasks
    split between them; worth it where an env is slow to step (the highway-env reference,
    MuJoCo). The online posterior then runs with each worker's policy copy
    (`PolicyPosterior`)."""
    encoder_pretrain_steps: int = 1000
    """Encoder-decoder updates on the initial data."""
    encoder_steps_per_iteration: int = 50
    """Encoder-decoder updates per iteration."""
    policy_updates_per_iteration: int = 250
    """SAC updates per iteration."""
    concurrent_updates: bool = True
    """Run an iteration's encoder-decoder steps on a second thread while its SAC updates run
    (two cores busy). The SAC labels are then the label encoder's before this iteration's
    encoder steps; False: the steps, then the labels and updates, one after the other."""
    batch_size: int = 256
    """Transitions per SAC batch (each source: real and imagined)."""
    posterior_windows: int = 16
    """Context windows per task whose posteriors give the real transitions' z."""
    real_latent: str = "online"
    """z of a real transition. "online": the z of the meta-test ``protocol``, which real
    episodes are also collected under (the behaviour acts on it; `modules.latent`). Or, from
    ``posterior_windows`` random context windows of its task, recomputed with the label
    encoder before every round of policy updates (so that labels move with it), with
    episodes collected on the task's "task" z (under random exploration: on the z the
    protocol reveals): "task", the mean of their posterior means; "mean", one window's
    posterior mean; "sample", a sample of it (PEARL's choice)."""
    protocol: str = "online"
    """Meta-test protocol, reproduced by collection: "online" (each episode's posterior,
    updated online) or "explore_exploit" (an episode explores, later ones act on its
    posterior)."""
    exploration: str = "policy"
    """How "explore_exploit" explores: "policy" (the policy on the prior z; the exploration
    episode is one of ``episodes_per_iteration``, which must be >= 2) or "random" (an extra
    random-action episode per task and iteration, labelled with the prior z as pretraining's
    are; the ``episodes_per_iteration`` that follow act on its posterior)."""
    eval_episodes: int = 2
    """Meta-test episodes per task (`MetaDreamerTrainer.evaluate`); the last is post-adaptation.
    Episode k of every method starts from the same draws, so methods compared on their last
    episodes should run as many (PEARL's oyster protocol runs 3)."""
    label_explored: bool = False
    """With random exploration: label the exploration episode with the z revealed after it
    (the z the policy then acts on in that task) instead of the prior z, which every task's
    random episodes share."""
    relabel: bool = True
    """With ``real_latent="online"`` and the online protocol, label the real transitions of
    each round of policy updates with the label encoder's online z, when the round's batches
    are drawn (False: keep the z they acted on)."""
    label_episodes: int | None = None
    """With relabelling: the most episodes one iteration's real draws come from, where they
    would meet more (`sample_labelable`'s ``max_episodes``), so that labelling costs the same
    however many short episodes the replay holds; the draws then come grouped by episode.
    None: every draw independent."""
    label_encoder_tau: float = 1.0
    """Polyak rate, per iteration, of the label encoder toward the trained encoder. The label
    encoder gives every z the policy sees (collection, labels, imagination's task latents,
    meta-test); 1 uses the trained encoder itself, smaller values move the policy's inputs
    slowly."""
    fresh_imagination: bool = False
    """Keep only the latest iteration's imagined transitions in B~ (their z are the current
    label encoder's), rather than ``imagined_capacity`` of them."""
    imagined_rollouts_per_task: int = 4
    """Parallel decoder rollouts of each imagined task (IR and I)."""
    num_imaginary_tasks: int = 8
    """Imaginary tasks drawn from the Eq. 2 set in every iteration."""
    imaginary_kinds: tuple[str, ...] = ("hybrid", "interpolated")
    """Which kinds of imaginary task to draw from (see `interpolate_latents`)."""
    imagination_horizon: int = 20
    """Steps of each decoder rollout (short: model error compounds)."""
    interpolation_density: int = 2
    """D_k of Eq. 2 on every active dimension."""
    interpolation_noise: float = 0.05
    """Standard deviation of Eq. 2's noise on lambda."""
    interpolation_tolerance: float = 0.1
    """Task latents closer than this on a dimension are one instance of its factor."""
    active_kl_threshold: float = 0.1
    """Mean KL (nats) above which a latent dimension counts as active."""
    imagined_capacity: int = 50_000
    """Transitions kept in the imagined buffer (oldest dropped first)."""
    alpha_pr: float = 1.0
    """Weight alpha_PR of the losses on real data."""
    alpha_pi: float = 1.0
    """Weight alpha_PI of the losses on imagined data."""
    hidden_dim: int = 128
    """Width of the actor's and critic's hidden layers."""
    num_layers: int = 2
    """Hidden layers of each network."""
    lr: float = 1e-3
    """Adam learning rate of actor, critic and temperature."""
    gamma: float = 0.95
    """Discount."""
    tau: float = 0.005
    """Soft-update rate of the target critics."""
    alpha_init: float = 0.2
    """Initial entropy temperature."""

    config_name: ClassVar[str] = "MetaDreamer config"
    positive: ClassVar[tuple[str, ...]] = (
        "iterations",
        "initial_episodes",
        "episodes_per_iteration",
        "real_workers",
        "policy_updates_per_iteration",
        "batch_size",
        "eval_episodes",
        "label_episodes",
        "posterior_windows",
        "imagined_rollouts_per_task",
        "num_imaginary_tasks",
        "imagination_horizon",
        "interpolation_density",
        "imagined_capacity",
        "hidden_dim",
        "num_layers",
        "lr",
        "tau",
        "alpha_init",
    )
    non_negative: ClassVar[tuple[str, ...]] = (
        "encoder_pretrain_steps",
        "encoder_steps_per_iteration",
        "interpolation_noise",
        "interpolation_tolerance",
        "active_kl_threshold",
        "alpha_pr",
        "alpha_pi",
    )
    unit_interval: ClassVar[tuple[str, ...]] = ("label_encoder_tau",)
    omitted_when_none: ClassVar[tuple[str, ...]] = ("label_episodes",)  # runs recorded before it

    def __post_init__(self) -> None:
        self.sources = tuple(self.sources)  # a YAML or JSON list reads as a tuple
        self.imaginary_kinds = tuple(self.imaginary_kinds)
        super().__post_init__()

    def _problems(self) -> list[str]:
        problems = []
        labels = {s.label for s in Source}
        bad = [s for s in self.sources if s not in labels]
        if bad or "R" not in self.sources or len(set(self.sources)) != len(self.sources):
            problems.append(
                f"sources must hold 'R' and optionally 'IR' and 'I', each once; got {self.sources}"
            )
        if self.blind and not self.oracle:
            problems.append("blind=True is the oracle's task-blind twin: it needs oracle=True")
        if self.oracle and self.sources != ("R",):
            problems.append(f"the oracle learns from real data only; got sources {self.sources}")
        for name, allowed in (
            ("real_latent", REAL_LATENTS),
            ("protocol", COLLECTION_PROTOCOLS),
            ("exploration", EXPLORATIONS),
        ):
            if getattr(self, name) not in allowed:
                problems.append(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        policy_explores = self.protocol == "explore_exploit" and self.exploration == "policy"
        if policy_explores and self.episodes_per_iteration < 2:
            problems.append(
                "protocol='explore_exploit' collects an exploration and an exploitation episode "
                f"per task: episodes_per_iteration must be >= 2, got {self.episodes_per_iteration}"
            )
        if self.protocol == "explore_exploit" and self.eval_episodes < 2:
            problems.append(
                "protocol='explore_exploit' meta-tests an exploration episode and then acts: "
                f"eval_episodes must be >= 2, got {self.eval_episodes}"
            )
        unknown = sorted(set(self.imaginary_kinds) - set(KINDS))
        if unknown or not self.imaginary_kinds:
            problems.append(
                f"imaginary_kinds must be a non-empty subset of {KINDS}, got {self.imaginary_kinds}"
            )
        if not 0 <= self.gamma <= 1:
            problems.append(f"gamma={self.gamma} (need 0..1)")
        return problems

    @property
    def explores_randomly(self) -> bool:
        """Whether each iteration adds a random-action exploration episode per task."""
        random_exploration = self.protocol == "explore_exploit" and self.exploration == "random"
        return not self.oracle and random_exploration

    @property
    def acts_on_online_posterior(self) -> bool:
        """Whether real episodes act on the online posterior (else on a fixed z per task)."""
        online = not self.oracle and self.real_latent == "online"
        return online and not self.explores_randomly

    @property
    def real_episodes(self) -> int:
        """Real episodes per task over a whole run: pretraining's, then every iteration's."""
        per_iteration = self.episodes_per_iteration + int(self.explores_randomly)
        return self.initial_episodes + self.iterations * per_iteration
