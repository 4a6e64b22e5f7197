"""Training the encoder-generative model on real context data (the first half of MetaDreamer).

`EncoderDecoderTrainer` owns the encoder, the decoder, `ContextVAELoss` and the optimiser; it
draws balanced context batches from a `TaskReplay` and is resumable through `state_dict`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from tensordict import TensorDict, TensorDictBase

from metadreamer_rl.algorithms.concurrency import backward_concurrently
from metadreamer_rl.algorithms.loop import Every, train_until
from metadreamer_rl.checkpoint import check_trainer_state
from metadreamer_rl.config import Config, config_fields
from metadreamer_rl.data import TaskReplay
from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.modules import make_context_encoder, make_decoder
from metadreamer_rl.objectives import ContextVAELoss

__all__ = ["EncoderDecoderConfig", "EncoderDecoderTrainer"]


@dataclass
class EncoderDecoderConfig(Config):
    """Hyperparameters of the encoder-decoder and its training."""

    latent_dim: int = 4
    """Z: latent dimensions, more than the factors (the inactive ones stay at the prior)."""
    encoder: str = "gru"
    """Encoder: "gru" (MetaDreamer), "mlp" (PEARL's product of Gaussians) or "attention"."""
    encoder_hidden_dim: int = 128
    """Width of the encoder's layers."""
    decoder_hidden_dim: int = 128
    """Width of the decoder's layers."""
    physics: bool = True
    """Physics-informed transition model where the family gives a prior (`MetaEnv.physics_prior`
    or `MetaEnv.transition_model`; a family without one gets the plain MLP); False: the plain
    MLP everywhere, the ablation."""
    physics_reward: bool = False
    """Physics-informed reward model: the family's known reward form with its task parameters
    read from z (`MetaEnv.reward_model`); False: the paper's plain network."""
    context_features: bool = False
    """Append the family's context features (`MetaEnv.context_features`) to every context tuple
    the encoder reads; False: the paper's tuples alone."""
    beta: float = 4.0
    """KL weight; 1 is a plain VAE."""
    beta_warmup_steps: int = 500
    """beta ramps linearly from 0 over these steps, which avoids early posterior collapse."""
    alpha_transition: float = 30.0
    """alpha_T, weight of the next-state error."""
    alpha_reward: float = 30.0
    """alpha_R, weight of the reward error."""
    alpha_intra: float = 10.0
    """alpha_c1, weight of the intra-cluster loss (0 drops it)."""
    alpha_inter: float = 50.0
    """alpha_c2, weight of the inter-cluster loss (0 drops it). A strong hinge keeps task means
    apart, which stops Navigation-2D settling on one latent dimension for its two factors."""
    sigma: float = 1.0
    """Hinge of the inter-cluster loss: task means closer than this are pushed apart."""
    lr: float = 2e-3
    """Adam learning rate."""
    grad_clip: float = 10.0
    """Global gradient-norm clip."""
    context_length: int = 32
    """L: context tuples per window."""
    windows_per_task: int = 8
    """M: windows of each task in a batch (the cluster losses compare them)."""
    tasks_per_batch: int = 16
    """Tasks drawn (without replacement) for each batch; all tasks if fewer. 16, so that every
    task of R16 is in every batch, as every task of R8 is."""
    min_context_length: int | None = None
    """If set, train posteriors after random prefixes of at least this many tuples (for online
    adaptation); None trains the whole-window posterior only."""
    alpha_imagined: float = 0.0
    """Weight of the imagined-context term of `ContextVAELoss` (0: the paper's objective): the
    encoder also learns to infer latents on the line between two real tasks' posterior means
    from windows the decoder imagines under them, i.e. tasks between the real ones (and beyond
    them with ``imagined_extrapolation``)."""
    imagined_extrapolation: float = 0.0
    """How far beyond the segment between two real tasks' latents the imagined-context term's
    targets may lie, as a fraction of it (`ContextVAELoss`; 0: between them only)."""
    imagined_windows_per_task: int | None = None
    """Windows of each task in a batch that the imagined-context term replays (None: all
    ``windows_per_task``); fewer costs less."""
    fit_terminal_transitions: bool = True
    """Whether the next-state error counts episode-ending transitions (see `ContextVAELoss`;
    Highway-Merging sets False: a crash's stop is no kinematics)."""
    reward_trains_transition: bool = True
    """Whether the reward error's gradient reaches the transition model through the predicted
    next state the reward model reads (see `ContextVAELoss`; Highway-Merging sets False)."""
    reward_trains_latent: bool = True
    """Whether the reward error's gradient reaches the latent and the encoder (see
    `ContextVAELoss`); False: the latent is shaped by the next-state error alone."""

    config_name: ClassVar[str] = "encoder-decoder config"
    positive: ClassVar[tuple[str, ...]] = (
        "latent_dim",
        "encoder_hidden_dim",
        "decoder_hidden_dim",
        "context_length",
        "windows_per_task",
        "tasks_per_batch",
        "lr",
        "grad_clip",
    )
    non_negative: ClassVar[tuple[str, ...]] = (
        "beta",
        "beta_warmup_steps",
        "alpha_transition",
        "alpha_reward",
        "alpha_intra",
        "alpha_inter",
        "sigma",
        "alpha_imagined",
        "imagined_extrapolation",
    )

    def _problems(self) -> list[str]:
        m = self.min_context_length
        if m is None or 1 <= m <= self.context_length:
            return []
        return [f"min_context_length={m} (need None or 1..context_length)"]


def _context_features(env_class: type[MetaEnv]) -> torch.nn.Module:
    features = env_class.context_features()
    if features is None:
        raise ValueError(
            f"context_features=True, but {env_class.__name__} defines no context features "
            "(MetaEnv.context_features)"
        )
    return features


def _bar_postfix(step: int, metrics: TensorDictBase) -> dict[str, str] | None:
    if step % 50:
        return None
    return {
        "loss": f"{metrics['loss'].item():.3f}",
        "reco": f"{metrics['reconstruction_error'].item():.3f}",
        "kl": f"{metrics['kl'].item():.2f}",
    }


class EncoderDecoderTrainer:
    """Fits encoder and decoder to a family's real transitions with Eq. 6.

    Args:
        env_class: the family's batched env class (for dimensions and physics prior).
        config: hyperparameters.
        device: where the networks live.
        seed: seeds network initialisation and batch sampling.
        replay: the real transitions `train_iteration` draws from (`train` sets it too).

    A `Trainer`: one iteration is one gradient step on a batch drawn from ``replay``.

    Example:
        >>> trainer = EncoderDecoderTrainer(Navigation2DEnv, EncoderDecoderConfig())
        >>> metrics = trainer.train(replay, num_steps=1000)   # replay: a filled TaskReplay
        >>> loc, scale = trainer.infer(replay.sample_context(4))   # [N, M, Z]
    """

    STATE_KEYS: ClassVar[tuple[str, ...]] = (
        "config",
        "family",
        "networks",
        "optimizer",
        "iteration",
        "generator",
    )
    """What `state_dict` holds."""

    def __init__(
        self,
        env_class: type[MetaEnv],
        config: EncoderDecoderConfig | None = None,
        *,
        device: torch.device | str = "cpu",
        seed: int = 0,
        replay: TaskReplay | None = None,
    ) -> None:
        self.env_class = env_class
        self.replay = replay
        self.config = config or EncoderDecoderConfig()
        self.device = torch.device(device)
        torch.manual_seed(seed)
        c = self.config
        self.encoder = make_context_encoder(
            c.encoder,
            observation_dim=env_class.state_dim,
            action_dim=env_class.action_dim,
            latent_dim=c.latent_dim,
            hidden_dim=c.encoder_hidden_dim,
            features=_context_features(env_class) if c.context_features else None,
        ).to(self.device)
        self.decoder = make_decoder(
            env_class,
            latent_dim=c.latent_dim,
            physics=c.physics,
            physics_reward=c.physics_reward,
            hidden_dim=c.decoder_hidden_dim,
        ).to(self.device)
        self.loss = ContextVAELoss(
            self.encoder,
            self.decoder,
            beta=c.beta,
            alpha_transition=c.alpha_transition,
            alpha_reward=c.alpha_reward,
            alpha_intra=c.alpha_intra,
            alpha_inter=c.alpha_inter,
            sigma=c.sigma,
            min_context=c.min_context_length,
            alpha_imagined=c.alpha_imagined,
            imagined_extrapolation=c.imagined_extrapolation,
            imagined_windows=c.imagined_windows_per_task,
            fit_terminal_transitions=c.fit_terminal_transitions,
            reward_trains_transition=c.reward_trains_transition,
            reward_trains_latent=c.reward_trains_latent,
            transition_weights=env_class.transition_error_weights,
        )
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=c.lr)
        # Every draw of a training step (tasks, windows, the loss's) comes from this one, not
        # torch's global stream: the steps may run beside a policy's updates on another thread
        # and stay reproducible.
        self.generator = torch.Generator().manual_seed(seed)
        self.loss.generator = self.generator
        self.iteration = 0

    def sample_batch(self, replay: TaskReplay) -> TensorDictBase:
        """A balanced context batch ``[tasks_per_batch, windows_per_task, L]``."""
        if replay.context_length != self.config.context_length:
            raise ValueError(
                f"replay windows have length {replay.context_length}, the config asks for "
                f"{self.config.context_length}"
            )
        ids = replay.task_ids
        pick = torch.randperm(len(ids), generator=self.generator)[: self.config.tasks_per_batch]
        return replay.sample_context(
            self.config.windows_per_task,
            [ids[i] for i in pick.tolist()],
            generator=self.generator,
        )

    def update(self, batch: TensorDictBase) -> TensorDict:
        """One gradient step on a context batch; returns the detached loss terms."""
        c = self.config
        warmup = min(1.0, self.iteration / c.beta_warmup_steps) if c.beta_warmup_steps else 1.0
        self.loss.beta = c.beta * warmup
        self.optimizer.zero_grad(set_to_none=True)
        out, imagined = self.loss.terms(batch.to(self.device))
        total = sum(value for key, value in out.items() if key.startswith("loss_"))
        # The imagined-context terms meet the others only at the parameters: they are
        # computed and backpropagated on the second core while these backpropagate here.
        imagined_terms = backward_concurrently(total, imagined)
        if imagined_terms is not None:
            out.update(imagined_terms)
            total = total + imagined_terms["loss_imagined"]
        if not torch.isfinite(total):  # before the step: the weights stay as they were
            raise FloatingPointError(
                f"encoder-decoder loss became {total.item()} at step {self.iteration}: "
                f"{ {k: float(v.detach()) for k, v in out.items() if k.startswith('loss_')} }"
            )
        torch.nn.utils.clip_grad_norm_(self.loss.parameters(), c.grad_clip)
        self.optimizer.step()
        self.iteration += 1
        out.set("loss", total.detach())
        out.set("beta", torch.tensor(self.loss.beta))
        return out.detach()

    def train_iteration(self) -> TensorDict:
        """One gradient step on a batch drawn from `replay`; returns the detached loss terms."""
        if self.replay is None:
            raise RuntimeError(
                "the encoder-decoder trainer has no replay to draw from: pass replay= to the "
                "constructor or call train(replay, ...)"
            )
        return self.update(self.sample_batch(self.replay))

    def train(
        self,
        replay: TaskReplay,
        num_steps: int,
        *,
        progress: bool = True,
        hooks: Sequence[Every] = (),
    ) -> TensorDictBase:
        """Runs updates on ``replay`` (now the trainer's) until ``iteration == num_steps``.

        A resumed trainer continues where it stopped. ``hooks`` run on their schedules
        (`train_until`: logging, checkpoints; ``Every(1, f)`` after every update). Returns the
        last update's metrics.
        """
        if len(replay) == 0:  # before the progress bar starts
            raise ValueError(
                "train's replay holds no transitions; fill it first, e.g. "
                "replay.extend(collect_transitions(tasks, ...))"
            )
        self.replay = replay
        return train_until(
            self.train_iteration,
            lambda: self.iteration,
            num_steps,
            hooks=hooks,
            progress=progress,
            desc="encoder-decoder",
            postfix=_bar_postfix,
        )

    @torch.no_grad()
    def infer(self, context: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior ``loc, scale`` ``[..., Z]`` after each whole context window ``[..., L]``."""
        return self.loss.infer(context.to(self.device))

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: networks, optimiser, step, config and sampler RNG."""
        return {
            "config": config_fields(self.config),
            "family": self.env_class.family.name,
            "networks": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "iteration": self.iteration,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores `state_dict`; refuses a checkpoint of another family or config."""
        check_trainer_state(
            state,
            what="encoder-decoder",
            keys=self.STATE_KEYS,
            family=self.env_class.family.name,
            configs={"config": self.config},
        )
        self.loss.load_state_dict(state["networks"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.iteration = int(state["iteration"])
        self.generator.set_state(state["generator"])
