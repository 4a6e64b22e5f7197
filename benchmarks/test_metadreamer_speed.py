"""Speed benchmarks of MetaDreamer's parts, each next to its reference measured in the same run.

* ``imagination_throughput``: `ImaginedMetaEnv` steps against the real batched env of the family.
* ``sac_update``: one update of the z-conditioned SAC agent against a plain TorchRL SAC agent.
"""

from __future__ import annotations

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


@pytest.mark.parametrize("agent", ["z-conditioned", "plain"])
@pytest.mark.parametrize("env_cls", FAMILIES)
def test_sac_update(benchmark, env_cls: type[MetaEnv], agent: str) -> None:
    discrete = env_cls is CartPoleEnv
    factory = make_discrete_sac_agent if discrete else make_sac_agent
    torch.manual_seed(0)
    z_actor, z_qvalue = factory(
        env_cls, latent_dim=LATENT_DIM, hidden_dim=HIDDEN_DIM, num_layers=NUM_LAYERS
    )
    spec = z_actor.spec[keys.ACTION]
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

    benchmark.group = SAC_GROUP
    benchmark.extra_info.update(
        family=env_cls.family.name,
        action_space="discrete" if discrete else "continuous",
        agent=agent,
        loss=type(loss).__name__,
        batch_size=BATCH_SIZE,
        hidden_dim=HIDDEN_DIM,
        num_layers=NUM_LAYERS,
        actor_params=_num_params(actor),
        qvalue_params=_num_params(qvalue),
        reference=agent == "plain",
    )
    benchmark.pedantic(
        _sac_update,
        args=(loss, updater, optimizer, batch),
        rounds=SAC_ROUNDS,
        warmup_rounds=SAC_WARMUP_ROUNDS,
    )

    # Outside the timing: the update ran on finite losses.
    out = loss(batch)
    assert all(bool(torch.isfinite(out[name])) for name in ("loss_actor", "loss_qvalue"))
