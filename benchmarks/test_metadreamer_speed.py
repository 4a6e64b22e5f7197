"""Speed benchmarks of MetaDreamer's parts, each next to its reference measured in the same run.

* ``imagination_throughput``: `ImaginedMetaEnv` steps against the real batched env of the family.
* ``sac_update``: one update of the z-conditioned SAC agent against a plain TorchRL SAC agent
  and a hand-written plain-torch update of the same networks (`HandWrittenSAC`).
"""

from __future__ import annotations

import copy
import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import TensorSpec
from torchrl.envs import EnvBase
from torchrl.modules import (
    MLP,
    NormalParamExtractor,
    OneHotCategorical,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)
from torchrl.objectives import DiscreteSACLoss, SACLoss, SoftUpdate, ValueEstimators

from metadreamer_rl import keys
from metadreamer_rl.algorithms.encoder_decoder import EncoderDecoderConfig
from metadreamer_rl.families import CartPoleEnv, MetaEnv, Navigation2DEnv, Walker2DEnv
from metadreamer_rl.imagination import ImaginedMetaEnv
from metadreamer_rl.modules import make_decoder
from metadreamer_rl.modules.actor_critic import (
    make_discrete_sac_agent,
    make_sac_agent,
    make_sac_loss,
)

# Siblings in benchmarks/: the report's group names and the env-throughput suite's timed round.
from report import IMAGINATION_GROUP, SAC_GROUP
from test_env_throughput import ENV_STEPS_PER_ROUND, _run_round

LATENT_DIM = EncoderDecoderConfig.latent_dim
BATCH_SIZE = 256  # env rows, and transitions per SAC update
ENV_ROUNDS, ENV_WARMUP_ROUNDS = 15, 2
SAC_ROUNDS, SAC_WARMUP_ROUNDS = 60, 5
HIDDEN_DIM, NUM_LAYERS = 256, 2
# Loss settings given to both agents, so that they differ only in how the latent enters.
GAMMA, TAU, LR = 0.99, 0.005, 3e-4
LOSS_KWARGS = {"num_qvalue_nets": 2, "loss_function": "l2", "alpha_init": 1.0}

FAMILIES = [
    pytest.param(Navigation2DEnv, id="navigation2d"),
    pytest.param(CartPoleEnv, id="cartpole"),
]
# Imagination against a simulator that costs something: MuJoCo's Walker-2D.
IMAGINATION_FAMILIES = [*FAMILIES, pytest.param(Walker2DEnv, id="walker2d")]


# ---- imagined vs real env steps ---------------------------------------------------------------
@functools.cache
def _real_env_and_actions(env_cls: type[MetaEnv]) -> tuple[MetaEnv, torch.Tensor]:
    """The real env at `BATCH_SIZE` and the fixed actions ``[steps, B, A]`` both sources get."""
    env = env_cls(env_cls.family.sample_uniform(BATCH_SIZE, seed=0), seed=0)
    torch.manual_seed(0)
    return env, env.action_spec.rand(torch.Size([ENV_STEPS_PER_ROUND]))


def _imagined_env(env_cls: type[MetaEnv], real_env: MetaEnv) -> ImaginedMetaEnv:
    """An untrained decoder of `EncoderDecoderConfig`'s sizes, started from real observations.

    Physics-informed where the family has a physics prior (as its runs use), plain otherwise.
    """
    config = EncoderDecoderConfig()
    torch.manual_seed(0)
    physics = config.physics and env_cls.physics_prior() is not None
    decoder = make_decoder(
        env_cls,
        latent_dim=config.latent_dim,
        physics=physics,
        hidden_dim=config.decoder_hidden_dim,
    )
    latents = torch.randn(BATCH_SIZE, config.latent_dim)
    starts = real_env.reset()[keys.OBSERVATION]
    return ImaginedMetaEnv(env_cls, decoder, latents, starts, seed=0)


@pytest.mark.parametrize("source", ["real", "imagined"])
@pytest.mark.parametrize("env_cls", IMAGINATION_FAMILIES)
def test_imagined_vs_real_env_step(benchmark, env_cls: type[MetaEnv], source: str) -> None:
    real_env, actions = _real_env_and_actions(env_cls)
    env: EnvBase = real_env if source == "real" else _imagined_env(env_cls, real_env)
    state = {"td": env.reset(), "actions": actions}

    benchmark.group = IMAGINATION_GROUP
    benchmark.extra_info.update(
        family=env_cls.family.name,
        source=source,
        env=type(env).__name__,
        batch_size=BATCH_SIZE,
        env_steps_per_round=ENV_STEPS_PER_ROUND,
        transitions_per_round=ENV_STEPS_PER_ROUND * BATCH_SIZE,
        reference=source == "real",
    )
    benchmark.pedantic(
        _run_round,
        setup=lambda: ((env, state), {}),
        rounds=ENV_ROUNDS,
        warmup_rounds=ENV_WARMUP_ROUNDS,
    )

    # Outside the timing: full-batch steps with finite observations.
    observation = state["td"][keys.OBSERVATION]
    assert observation.shape == (BATCH_SIZE, env_cls.state_dim)
    assert bool(torch.isfinite(observation).all())


# ---- z-conditioned vs plain SAC update --------------------------------------------------------
def _plain_mlp(in_features: int, out_features: int) -> MLP:
    """The hidden layers of `make_sac_agent`'s networks: `NUM_LAYERS` x `HIDDEN_DIM`, ReLU."""
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=[HIDDEN_DIM] * NUM_LAYERS,
        activation_class=nn.ReLU,
    )


def _plain_agent(
    env_cls: type[MetaEnv], spec: TensorSpec, discrete: bool
) -> tuple[ProbabilisticActor, ValueOperator]:
    """TorchRL's textbook SAC networks on an ``"observation"`` that already holds ``s`` and z."""
    in_features = env_cls.state_dim + LATENT_DIM
    A = env_cls.action_dim
    if discrete:
        actor_net = TensorDictModule(
            _plain_mlp(in_features, A), in_keys=[keys.OBSERVATION], out_keys=["logits"]
        )
        actor = ProbabilisticActor(
            actor_net, in_keys=["logits"], spec=spec, distribution_class=OneHotCategorical
        )
        qvalue = ValueOperator(
            _plain_mlp(in_features, A), in_keys=[keys.OBSERVATION], out_keys=["action_value"]
        )
        return actor, qvalue
    actor_net = TensorDictModule(
        nn.Sequential(_plain_mlp(in_features, 2 * A), NormalParamExtractor()),
        in_keys=[keys.OBSERVATION],
        out_keys=["loc", "scale"],
    )
    actor = ProbabilisticActor(
        actor_net,
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
    )
    qvalue = ValueOperator(_plain_mlp(in_features + A, 1), in_keys=[keys.OBSERVATION, keys.ACTION])
    return actor, qvalue


def _plain_loss(
    actor: ProbabilisticActor, qvalue: ValueOperator, spec: TensorSpec, discrete: bool
) -> tuple[SACLoss | DiscreteSACLoss, SoftUpdate]:
    if discrete:
        loss = DiscreteSACLoss(
            actor, qvalue, action_space=spec, num_actions=spec.space.n, **LOSS_KWARGS
        )
    else:
        loss = SACLoss(actor, qvalue, action_spec=spec, **LOSS_KWARGS)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=GAMMA)
    return loss, SoftUpdate(loss, tau=TAU)


def _transitions(env_cls: type[MetaEnv], spec: TensorSpec, latent_in_observation: bool):
    """A fixed batch of `BATCH_SIZE` transitions, the latent under its key or in the observation."""
    generator = torch.Generator().manual_seed(0)
    N, S = BATCH_SIZE, env_cls.state_dim
    observation, next_observation = torch.randn(2, N, S, generator=generator)
    latent = torch.randn(N, LATENT_DIM, generator=generator)
    terminated = torch.rand(N, 1, generator=generator) < 0.05
    torch.manual_seed(0)
    step = {keys.ACTION: spec.rand(torch.Size([N]))}
    following = {
        keys.REWARD: torch.randn(N, 1, generator=generator),
        keys.DONE: terminated.clone(),
        keys.TERMINATED: terminated,
    }
    if latent_in_observation:
        step[keys.OBSERVATION] = torch.cat([observation, latent], -1)
        following[keys.OBSERVATION] = torch.cat([next_observation, latent], -1)
    else:
        step.update({keys.OBSERVATION: observation, keys.LATENT_SAMPLE: latent})
        following.update({keys.OBSERVATION: next_observation, keys.LATENT_SAMPLE: latent})
    return TensorDict({**step, keys.NEXT: following}, batch_size=[N])


def _sac_update(loss, updater: SoftUpdate, optimizer: torch.optim.Optimizer, batch) -> None:
    """Loss forward, backward of actor + critic + temperature losses, Adam step, soft update."""
    out = loss(batch)
    optimizer.zero_grad()
    (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
    optimizer.step()
    updater.step()


def _num_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _hand_mlp(in_features: int, out_features: int) -> nn.Sequential:
    layers, width = [], in_features
    for _ in range(NUM_LAYERS):
        layers += [nn.Linear(width, HIDDEN_DIM), nn.ReLU()]
        width = HIDDEN_DIM
    return nn.Sequential(*layers, nn.Linear(width, out_features))


class HandWrittenSAC:
    """The limit: a CleanRL-style SAC update in plain torch (no tensordict, no wrappers).

    The same networks (actor, twin Q-nets and their targets, a learned temperature) and loss
    settings as the TorchRL agents; one Adam per loss, as CleanRL steps them.
    """

    def __init__(self, env_cls: type[MetaEnv], spec: TensorSpec, discrete: bool) -> None:
        S, A = env_cls.state_dim + LATENT_DIM, env_cls.action_dim
        self.discrete = discrete
        self.actor = _hand_mlp(S, A if discrete else 2 * A)
        q_in, q_out = (S, A) if discrete else (S + A, 1)
        self.qvalues = nn.ModuleList([_hand_mlp(q_in, q_out) for _ in range(2)])
        self.targets = copy.deepcopy(self.qvalues).requires_grad_(False)
        self.log_alpha = torch.zeros(1, requires_grad=True)  # alpha_init 1
        self.target_entropy = -float(A)
        if not discrete:
            self.low, self.high = spec.space.low, spec.space.high
        self.q_optimizer = torch.optim.Adam(self.qvalues.parameters(), lr=LR)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=LR)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=LR)

    def parameters(self):
        return [*self.actor.parameters(), *self.qvalues.parameters(), self.log_alpha]

    def _policy(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised tanh-Gaussian action in the action box and its log-probability."""
        loc, raw_scale = self.actor(observation).chunk(2, -1)
        scale = nn.functional.softplus(raw_scale) + 1e-4
        noise = loc + scale * torch.randn_like(loc)
        squashed = torch.tanh(noise)
        log_prob = torch.distributions.Normal(loc, scale).log_prob(noise)
        log_prob = (log_prob - torch.log1p(-squashed.square() + 1e-6)).sum(-1, keepdim=True)
        action = self.low + (squashed + 1) * (self.high - self.low) / 2
        return action, log_prob

    def _q(self, nets, observation, action=None) -> list[torch.Tensor]:
        inputs = observation if action is None else torch.cat([observation, action], -1)
        return [net(inputs) for net in nets]

    def update(self, batch: dict[str, torch.Tensor]) -> None:
        """One CleanRL-style step of the critics, the actor and the temperature."""
        s, a, r, s2, done = batch["s"], batch["a"], batch["r"], batch["s2"], batch["done"]
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            if self.discrete:
                logits = self.actor(s2)
                probs, logp = logits.softmax(-1), logits.log_softmax(-1)
                q_next = torch.min(*self._q(self.targets, s2)) - alpha * logp
                next_value = (probs * q_next).sum(-1, keepdim=True)
            else:
                a2, logp2 = self._policy(s2)
                next_value = torch.min(*self._q(self.targets, s2, a2)) - alpha * logp2
            target = r + GAMMA * (1 - done) * next_value
        if self.discrete:
            taken = a.argmax(-1, keepdim=True)
            q_taken = [q.gather(-1, taken) for q in self._q(self.qvalues, s)]
        else:
            q_taken = self._q(self.qvalues, s, a)
        q_loss = sum(nn.functional.mse_loss(q, target) for q in q_taken)
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()

        if self.discrete:
            logits = self.actor(s)
            probs, logp = logits.softmax(-1), logits.log_softmax(-1)
            with torch.no_grad():
                q_now = torch.min(*self._q(self.qvalues, s))
            actor_loss = (probs * (alpha * logp - q_now)).sum(-1).mean()
            entropy_gap = (probs * (logp + self.target_entropy)).sum(-1).detach()
        else:
            action, logp = self._policy(s)
            actor_loss = (alpha * logp - torch.min(*self._q(self.qvalues, s, action))).mean()
            entropy_gap = (logp + self.target_entropy).detach()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()

        alpha_loss = -(self.log_alpha * entropy_gap).mean()
        self.alpha_optimizer.zero_grad()
        alpha_loss.backward()
        self.alpha_optimizer.step()
        with torch.no_grad():
            for target_param, param in zip(
                self.targets.parameters(), self.qvalues.parameters(), strict=True
            ):
                target_param.lerp_(param, TAU)


def _hand_batch(batch) -> dict[str, torch.Tensor]:
    """The plain agent's batch (latent inside the observation) as plain tensors."""
    return {
        "s": batch[keys.OBSERVATION],
        "a": batch[keys.ACTION].float(),
        "r": batch[keys.NEXT, keys.REWARD],
        "s2": batch[keys.NEXT, keys.OBSERVATION],
        "done": batch[keys.NEXT, keys.TERMINATED].float(),
    }


@pytest.mark.parametrize("agent", ["z-conditioned", "plain", "hand-written"])
@pytest.mark.parametrize("env_cls", FAMILIES)
def test_sac_update(benchmark, env_cls: type[MetaEnv], agent: str) -> None:
    discrete = env_cls is CartPoleEnv
    factory = make_discrete_sac_agent if discrete else make_sac_agent
    torch.manual_seed(0)
    z_actor, z_qvalue = factory(
        env_cls, latent_dim=LATENT_DIM, hidden_dim=HIDDEN_DIM, num_layers=NUM_LAYERS
    )
    spec = z_actor.spec[keys.ACTION]
    if agent == "hand-written":
        _hand_written_benchmark(benchmark, env_cls, spec, discrete, z_actor, z_qvalue)
        return
    if agent == "z-conditioned":
        actor, qvalue = z_actor, z_qvalue
        loss, updater = make_sac_loss(
            actor, qvalue, discrete=discrete, gamma=GAMMA, tau=TAU, **LOSS_KWARGS
        )
    else:
        actor, qvalue = _plain_agent(env_cls, spec, discrete)
        loss, updater = _plain_loss(actor, qvalue, spec, discrete)
    # Same networks but for where z enters: identical parameter counts.
    assert _num_params(actor) == _num_params(z_actor)
    assert _num_params(qvalue) == _num_params(z_qvalue)
    batch = _transitions(env_cls, spec, latent_in_observation=agent == "plain")
    optimizer = torch.optim.Adam(loss.parameters(), lr=LR)

    _describe(benchmark, env_cls, discrete, agent, type(loss).__name__, actor, qvalue)
    benchmark.pedantic(
        _sac_update,
        args=(loss, updater, optimizer, batch),
        rounds=SAC_ROUNDS,
        warmup_rounds=SAC_WARMUP_ROUNDS,
    )

    # Outside the timing: the update ran on finite losses.
    out = loss(batch)
    assert all(bool(torch.isfinite(out[name])) for name in ("loss_actor", "loss_qvalue"))


def _describe(benchmark, env_cls, discrete: bool, agent: str, loss: str, actor, qvalue) -> None:
    benchmark.group = SAC_GROUP
    benchmark.extra_info.update(
        family=env_cls.family.name,
        action_space="discrete" if discrete else "continuous",
        agent=agent,
        loss=loss,
        batch_size=BATCH_SIZE,
        hidden_dim=HIDDEN_DIM,
        num_layers=NUM_LAYERS,
        actor_params=_num_params(actor),
        qvalue_params=_num_params(qvalue),
        reference=agent == "plain",
    )


def _hand_written_benchmark(benchmark, env_cls, spec, discrete: bool, z_actor, z_qvalue) -> None:
    sac = HandWrittenSAC(env_cls, spec, discrete)
    # The same networks: one actor, one of the two Q-nets (the TorchRL agents hold one Q
    # module, which the loss copies into two), parameter for parameter.
    assert _num_params(sac.actor) == _num_params(z_actor)
    assert _num_params(sac.qvalues[0]) == _num_params(z_qvalue)
    batch = _hand_batch(_transitions(env_cls, spec, latent_in_observation=True))
    actor, qvalue = sac.actor, sac.qvalues[0]
    _describe(benchmark, env_cls, discrete, "hand-written", "plain torch", actor, qvalue)
    benchmark.pedantic(
        sac.update, args=(batch,), rounds=SAC_ROUNDS, warmup_rounds=SAC_WARMUP_ROUNDS
    )
    assert all(bool(torch.isfinite(p).all()) for p in sac.parameters())
