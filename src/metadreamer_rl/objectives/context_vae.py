"""The encoder-decoder objective of MetaDreamer: a beta-VAE with two cluster losses (Eq. 3-6).

``L = sum_t alpha_T ||s'_hat - s'||^2 + alpha_R (r_hat - r)^2     (Eq. 4, over the window)
    + beta KL(q(z|c) || N(0, I))                                  (Eq. 3)
    + alpha_c1 L_intra + alpha_c2 L_inter                         (Eq. 5)``
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from metadreamer_rl import keys
from metadreamer_rl.modules.decoders import ContextDecoder
from metadreamer_rl.modules.encoders import ContextEncoder, latent_prior_kl

__all__ = ["ContextVAELoss", "cluster_losses"]

# The square root is smoothed so that its gradient stays finite when two latents coincide.
_DISTANCE_EPS = 1e-12


def _distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return ((x - y).square().sum(-1) + _DISTANCE_EPS).sqrt()


def cluster_losses(
    latents: torch.Tensor, task_ids: torch.Tensor, *, sigma: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Intra- and inter-cluster losses of Eq. 5 for latents ``[B, Z]`` grouped by ``task_ids [B]``.

    * intra: for each task, the mean Euclidean distance of its latents to their mean; averaged
      over tasks.
    * inter: ``clip(sigma - d(mean_i, mean_j), 0, sigma)`` over task pairs ``i < j``; averaged
      over pairs (zero with a single task).

    Eq. 5 sums over tasks and pairs; we average so that the weights do not need retuning when
    the number of tasks in a batch changes (a constant factor for a fixed task count).
    """
    unique, group = torch.unique(task_ids, return_inverse=True)
    N = len(unique)
    counts = torch.bincount(group, minlength=N).to(latents.dtype)  # [N]
    means = torch.zeros(N, latents.shape[-1], dtype=latents.dtype, device=latents.device)
    means = means.index_add(0, group, latents) / counts[:, None]
    spread = _distance(latents, means[group])  # [B]
    intra = (torch.zeros_like(counts).index_add(0, group, spread) / counts).mean()
    if N < 2:
        return intra, latents.new_zeros(())
    i, j = torch.triu_indices(N, N, offset=1, device=latents.device)
    gaps = _distance(means[i], means[j])
    inter = (sigma - gaps).clamp(0.0, sigma).mean()
    return intra, inter


class ContextVAELoss(LossModule):
    """Eq. 6 for context windows ``[..., L]``: encode each window, decode its transitions.

    The posterior after the whole window (the last step) gives the latent of that window: its
    sample (reparameterised) conditions the decoder on every transition of the window, its KL to
    the prior is the beta term, and its mean enters the cluster losses, grouped by task id.
    With ``min_context`` set, each window's posterior is instead taken after a random prefix of
    ``min_context`` to L tuples, which still has to explain the whole window: this trains the
    posteriors of short contexts too, which online adaptation at meta-test acts on.

    Args:
        encoder: a `ContextEncoder` (plain module; the loss reads its inputs by key).
        decoder: a `ContextDecoder`.
        beta: KL weight (beta > 1 for disentanglement).
        alpha_transition: weight alpha_T of the next-state error.
        alpha_reward: weight alpha_R of the reward error.
        alpha_intra: weight alpha_c1 of the intra-cluster loss.
        alpha_inter: weight alpha_c2 of the inter-cluster loss.
        sigma: minimal inter-cluster distance of the hinge.
        active_kl_threshold: a latent dimension whose mean KL exceeds this (nats) is reported
            active in the diagnostics.
        min_context: if given, the shortest prefix whose posterior is trained (see above);
            None trains the whole-window posterior only.
        alpha_imagined: weight of the imagined-context term (0, the paper's objective, leaves
            it out): each window's actions are replayed from its first state through the
            decoder (no gradient) under a latent z* on the line through the posterior means of
            two random windows of the batch (``lambda`` uniform in [-e, 1 + e], e =
            ``imagined_extrapolation``), and the encoder's posterior of that imagined
            window, after every prefix of at least ``min_context`` tuples, is trained to have
            z* as its mean (squared error). The encoder thus learns to infer the tasks between
            the real ones that the decoder imagines, where the real tasks alone leave it to
            memorise them.
        imagined_windows: how many windows (along the batch's last dimension before L, a
            task's windows in a trainer's [tasks, windows, L] batch) the imagined-context term
            replays, the first ones (None: all). Fewer costs less; the windows are drawn at
            random, so the first ones are a random subset.
        imagined_extrapolation: how far beyond the segment between the two anchors z* may
            lie, as a fraction of it (0: between the real tasks only). The anchors are the
            encoder's own posterior means, so targets beyond them push those means apart,
            which moves the next targets further out: with 16 Navigation-2D tasks, 0.25 made
            this feedback run away during pretraining (see docs/results.md).
        fit_terminal_transitions: whether the next-state error counts the transitions that end
            an episode (``("next", "terminated")``). False leaves them out (their reward still
            counts): on Highway-Merging a crash stops the vehicles within the decision, a jump
            that a decoder of bounded accelerations cannot and need not predict, since imagined
            episodes end by the family's terminal rule on positions.
        reward_trains_transition: whether the reward error's gradient reaches the transition
            model through the predicted next state that the reward model reads. False detaches
            that input (the latent and the reward model still learn from the reward): where
            rewards are large against the normalised states, their error would otherwise
            shape the predicted states to suit the reward model rather than the dynamics, as
            on Highway-Merging (see its `run_defaults`).
        reward_trains_latent: whether the reward error's gradient reaches the latent (and so
            the encoder). False detaches the latent the reward model reads: the latent is then
            shaped by the dynamics alone, where rewards are per-window events (Highway-Merging's
            bonuses and crashes) that it would otherwise learn to encode instead of the task.
            With ``reward_trains_transition`` the reward still reaches it through s'.
        transition_weights: ``(observation, next_observation) -> weights [..., S]`` of each
            dimension's squared next-state error, e.g. a family's
            `MetaEnv.transition_error_weights`, which leaves out what is no dynamics (None,
            or a callable returning None: every dimension weighs 1). ``transition_error`` is
            the weighted error too.
        generator: a CPU generator for the loss's random draws (the latent sample, the
            prefix lengths, the imagined-context targets); None: torch's global one. A trainer
            whose steps run beside other work on another thread passes its own.

    Returns (``forward``): ``loss_transition``, ``loss_reward``, ``loss_kl``, ``loss_intra``,
    ``loss_inter`` (weighted; their sum is Eq. 6), and detached diagnostics: the unweighted
    ``transition_error``, ``reward_error``, ``reconstruction_error`` (their sum), ``kl``,
    ``intra``, ``inter``, ``kl_dim_0`` ... ``kl_dim_{Z-1}`` (the KL of each latent dimension)
    and ``num_active_dims`` (those above ``active_kl_threshold``); with ``alpha_imagined`` also
    ``loss_imagined`` and the unweighted ``imagined_error``. Every entry is a scalar.
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of the input tensordict; remap with `set_keys`."""

        observation: NestedKey = keys.OBSERVATION
        action: NestedKey = keys.ACTION
        reward: NestedKey = (keys.NEXT, keys.REWARD)
        next_observation: NestedKey = (keys.NEXT, keys.OBSERVATION)
        task_id: NestedKey = keys.TASK_ID
        terminated: NestedKey = (keys.NEXT, keys.TERMINATED)

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = [  # noqa: RUF012 (TorchRL declares out_keys as a class list)
        "loss_transition",
        "loss_reward",
        "loss_kl",
        "loss_intra",
        "loss_inter",
    ]

    def __init__(
        self,
        encoder: ContextEncoder,
        decoder: ContextDecoder,
        *,
        beta: float = 4.0,
        alpha_transition: float = 1.0,
        alpha_reward: float = 1.0,
        alpha_intra: float = 1.0,
        alpha_inter: float = 1.0,
        sigma: float = 1.0,
        active_kl_threshold: float = 0.1,
        min_context: int | None = None,
        alpha_imagined: float = 0.0,
        imagined_extrapolation: float = 0.0,
        imagined_windows: int | None = None,
        fit_terminal_transitions: bool = True,
        reward_trains_transition: bool = True,
        reward_trains_latent: bool = True,
        transition_weights: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        for name, count in (("min_context", min_context), ("imagined_windows", imagined_windows)):
            if count is not None and (int(count) != count or count < 1):
                raise ValueError(f"{name} must be a positive integer or None, got {count}")
        weights = {
            "beta": beta,
            "alpha_transition": alpha_transition,
            "alpha_reward": alpha_reward,
            "alpha_intra": alpha_intra,
            "alpha_inter": alpha_inter,
            "sigma": sigma,
            "alpha_imagined": alpha_imagined,
            "imagined_extrapolation": imagined_extrapolation,
        }
        bad = {k: v for k, v in weights.items() if not (v >= 0 and torch.isfinite(torch.tensor(v)))}
        if bad:
            raise ValueError(f"loss weights must be finite and non-negative, got {bad}")
        self.encoder = encoder
        self.decoder = decoder
        self.beta = beta
        self.alpha_transition = alpha_transition
        self.alpha_reward = alpha_reward
        self.alpha_intra = alpha_intra
        self.alpha_inter = alpha_inter
        self.sigma = sigma
        self.active_kl_threshold = active_kl_threshold
        self.min_context = min_context
        self.alpha_imagined = alpha_imagined
        self.imagined_extrapolation = imagined_extrapolation
        self.imagined_windows = imagined_windows
        self.fit_terminal_transitions = bool(fit_terminal_transitions)
        self.reward_trains_transition = bool(reward_trains_transition)
        self.reward_trains_latent = bool(reward_trains_latent)
        self.transition_weights = transition_weights
        self.generator = generator

    @property
    def in_keys(self) -> list[NestedKey]:
        """The input keys, after any `set_keys` remapping."""
        k = self.tensor_keys
        needed = [k.observation, k.action, k.reward, k.next_observation, k.task_id]
        return needed if self.fit_terminal_transitions else [*needed, k.terminated]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: in_keys are read from tensor_keys directly

    def _read(self, tensordict: TensorDictBase, name: str) -> torch.Tensor:
        key = getattr(self.tensor_keys, name)
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"ContextVAELoss needs {key!r} ({name}) in the input; remap it with "
                f"set_keys({name}=...) if it is stored under another key"
            )
        return value

    def _posteriors(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encoder(
            self._read(tensordict, "observation"),
            self._read(tensordict, "action"),
            self._read(tensordict, "reward"),
            self._read(tensordict, "next_observation"),
        )

    def infer(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior ``loc, scale`` ``[..., Z]`` after each whole context window ``[..., L]``."""
        loc, scale = self._posteriors(tensordict)
        return loc[..., -1, :], scale[..., -1, :]

    def _randint(self, low: int, high: int, shape: tuple[int, ...]) -> torch.Tensor:
        return torch.randint(low, high, shape, generator=self.generator)

    def _trained_posterior(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The posterior the loss trains: after the window, or after a random prefix of it."""
        loc, scale = self._posteriors(tensordict)  # [..., L, Z]
        L = loc.shape[-2]
        if self.min_context is None or self.min_context >= L:
            return loc[..., -1, :], scale[..., -1, :]
        last = self._randint(self.min_context - 1, L, loc.shape[:-2]).to(loc.device)
        index = last[..., None, None].expand(*last.shape, 1, loc.shape[-1])
        return loc.gather(-2, index).squeeze(-2), scale.gather(-2, index).squeeze(-2)

    def imagined_context_error(
        self, observation: torch.Tensor, action: torch.Tensor, anchors: torch.Tensor
    ) -> torch.Tensor:
        """Mean squared error of the posterior means of imagined windows from their z*.

        Each window ``[..., L]`` keeps its first state and its actions; the decoder, under a
        latent z* per window drawn around ``anchors`` ``[..., Z]`` (the windows' posterior
        means; see ``alpha_imagined``) and without gradient, imagines its states and rewards.
        """
        start, L = observation[..., 0, :], observation.shape[-2]
        flat = anchors.detach().reshape(-1, anchors.shape[-1])
        n = len(flat)
        first_end = flat[self._randint(0, n, (n,)).to(flat.device)]
        second_end = flat[self._randint(0, n, (n,)).to(flat.device)]
        e = self.imagined_extrapolation
        lam = torch.empty(n, 1).uniform_(-e, 1.0 + e, generator=self.generator).to(flat.device)
        target = (first_end + lam * (second_end - first_end)).reshape(anchors.shape)
        states, rewards, state = [], [], start
        with torch.no_grad():
            for t in range(L):
                next_state, reward = self.decoder(state, action[..., t, :], target)
                states.append(state)
                rewards.append(reward)
                state = next_state
            states.append(state)
        imagined = torch.stack(states, dim=-2)  # [..., L + 1, S]
        loc, _ = self.encoder(
            imagined[..., :-1, :], action, torch.stack(rewards, dim=-2), imagined[..., 1:, :]
        )
        first = 0 if self.min_context is None else min(self.min_context, L) - 1
        # The squared error of the posterior mean, not the likelihood: a learnt scale lets the
        # encoder shrink it on imagined windows alone, which it was seen to do.
        return (loc[..., first:, :] - target.unsqueeze(-2)).square().sum(-1).mean()

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Loss terms and diagnostics for context windows ``[..., L]`` (at least two dims)."""
        out, imagined = self.terms(tensordict)
        if imagined is not None:
            out.update(imagined())
        return out

    def terms(
        self, tensordict: TensorDictBase
    ) -> tuple[TensorDict, Callable[[], TensorDict] | None]:
        """`forward`'s terms of the real windows, and a function giving the imagined ones.

        The imagined-context terms (``loss_imagined``, ``imagined_error``; the function is None
        when ``alpha_imagined`` is 0) read the real terms' graph only detached: the two graphs
        meet at the parameters alone, so their backward passes may run at once (see
        `algorithms.concurrency.backward_concurrently`).
        """
        if tensordict.ndim < 2:
            raise ValueError(
                "ContextVAELoss needs context windows [..., L], got batch "
                f"{tuple(tensordict.shape)}"
            )
        observation = self._read(tensordict, "observation")
        action = self._read(tensordict, "action")
        reward = self._read(tensordict, "reward")
        next_observation = self._read(tensordict, "next_observation")
        task_id = self._read(tensordict, "task_id")

        loc, scale = self._trained_posterior(tensordict)  # [..., Z]
        noise = torch.randn(scale.shape, dtype=scale.dtype, generator=self.generator)
        latent = loc + scale * noise.to(scale.device)
        L = observation.shape[-2]
        latent_per_step = latent.unsqueeze(-2).expand(*latent.shape[:-1], L, latent.shape[-1])
        predicted_next = self.decoder.transition(observation, action, latent_per_step)
        reward_input = predicted_next if self.reward_trains_transition else predicted_next.detach()
        reward_latent = latent_per_step if self.reward_trains_latent else latent_per_step.detach()
        predicted_reward = self.decoder.reward(observation, action, reward_input, reward_latent)

        # Errors per transition (the reported reconstruction error); the loss uses their sum over
        # the window, the Gaussian log-likelihood of the whole context, so that beta = 1 is the
        # plain VAE and beta > 1 a beta-VAE whatever the context length.
        squared = (predicted_next - next_observation).square()
        weights = (
            self.transition_weights(observation, next_observation)
            if self.transition_weights is not None
            else None
        )
        if weights is not None:
            squared = squared * weights
        squared = squared.sum(-1)  # [..., L]
        if self.fit_terminal_transitions:
            transition_error = squared.mean()
        else:
            fitted = ~self._read(tensordict, "terminated").reshape(squared.shape)
            transition_error = (squared * fitted).sum() / fitted.sum().clamp_min(1)
        reward_error = (predicted_reward - reward).square().sum(-1).mean()
        kl_per_dim = latent_prior_kl(loc, scale).reshape(-1, loc.shape[-1]).mean(0)  # [Z]
        kl = kl_per_dim.sum()
        if task_id.shape != observation.shape[:-1]:
            raise ValueError(
                f"task_id must have the batch shape {tuple(observation.shape[:-1])} of the "
                f"context, got {tuple(task_id.shape)}"
            )
        window_task = task_id[..., 0]  # a window never mixes tasks
        intra, inter = cluster_losses(
            loc.reshape(-1, loc.shape[-1]), window_task.reshape(-1), sigma=self.sigma
        )
        imagined = None
        if self.alpha_imagined > 0:
            windows = slice(self.imagined_windows)
            anchors = loc.detach()[..., windows, :]
            replayed = observation[..., windows, :, :], action[..., windows, :, :]

            def imagined() -> TensorDict:
                nll = self.imagined_context_error(*replayed, anchors)
                return TensorDict(
                    {"loss_imagined": self.alpha_imagined * nll, "imagined_error": nll.detach()},
                    batch_size=[],
                )

        return TensorDict(
            {
                "loss_transition": self.alpha_transition * L * transition_error,
                "loss_reward": self.alpha_reward * L * reward_error,
                "loss_kl": self.beta * kl,
                "loss_intra": self.alpha_intra * intra,
                "loss_inter": self.alpha_inter * inter,
                "transition_error": transition_error.detach(),
                "reward_error": reward_error.detach(),
                "reconstruction_error": (transition_error + reward_error).detach(),
                "kl": kl.detach(),
                "intra": intra.detach(),
                "inter": inter.detach(),
                # Scalars only, as TorchRL's losses return, so generic loggers take every entry.
                **{f"kl_dim_{i}": kl_i for i, kl_i in enumerate(kl_per_dim.detach())},
                "num_active_dims": (kl_per_dim.detach() > self.active_kl_threshold).sum().float(),
            },
            batch_size=[],
        ), imagined
