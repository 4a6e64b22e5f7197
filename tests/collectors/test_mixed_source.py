"""Mixed-source collector: source tags, frame ratios, latents per transition, checkpoints."""

from __future__ import annotations

import io

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import BaseCollector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from metadreamer_rl import keys
from metadreamer_rl.collectors import SOURCE_DTYPE, LatentContext, MixedSourceCollector, Source
from metadreamer_rl.families import CartPoleEnv, MetaEnv, Navigation2DEnv
from metadreamer_rl.imagination import ImaginedMetaEnv, interpolate_latents
from metadreamer_rl.modules import make_decoder
from metadreamer_rl.modules.actor_critic import make_discrete_sac_agent, make_sac_agent

torch.set_num_threads(1)

Z, N, REPEATS = 3, 4, 2
NEXT_LATENT = (keys.NEXT, *keys.LATENT_SAMPLE)


def _real_latents(seed: int = 0) -> torch.Tensor:
    """Four tasks on a 2 x 2 grid of the first two latent dimensions (the third inactive)."""
    grid = torch.tensor([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]])
    noise = 0.01 * torch.randn(N, 2, generator=torch.Generator().manual_seed(seed))
    return torch.cat([grid + noise, torch.zeros(N, 1)], dim=-1)


def _imaginary_latents(real: torch.Tensor) -> torch.Tensor:
    active = torch.tensor([True, True, False])
    out = interpolate_latents(real, active, density=2, noise=0.0, tolerance=0.5)
    return out.latents  # 4 hybrid + 1 interpolated


def _setup(env_class: type[MetaEnv] = Navigation2DEnv, seed: int = 0):
    torch.manual_seed(seed)
    discrete = env_class is CartPoleEnv
    factory = make_discrete_sac_agent if discrete else make_sac_agent
    actor, _ = factory(env_class, latent_dim=Z, hidden_dim=8)
    decoder = make_decoder(env_class, latent_dim=Z, physics=False, hidden_dim=8).eval()
    real = _real_latents(seed)
    imaginary = _imaginary_latents(real)
    S = env_class.state_dim
    starts = 0.05 * torch.rand(N * REPEATS, 3, S, generator=torch.Generator().manual_seed(seed))
    ir_env = ImaginedMetaEnv(
        env_class, decoder, torch.zeros(N * REPEATS, Z), starts, horizon=6, seed=seed
    )
    i_env = ImaginedMetaEnv(
        env_class, decoder, imaginary, torch.zeros(len(imaginary), S), horizon=6, seed=seed + 1
    )
    real_env = env_class(env_class.family.sample_uniform(N, seed=seed), seed=seed)
    return actor, real_env, real, ir_env, i_env


def _collector(ratios=None, frames_per_batch=40, env_class=Navigation2DEnv, seed=0, **kwargs):
    actor, real_env, real, ir_env, i_env = _setup(env_class, seed)
    return MixedSourceCollector(
        actor,
        real_env,
        real,
        imagined_real_env=ir_env,
        imaginary_env=i_env,
        frames_per_batch=frames_per_batch,
        ratios={"R": 1.0, "IR": 1.0, "I": 0.5} if ratios is None else ratios,
        **kwargs,
    )


def _assert_latents(batch, collector) -> None:
    """Every transition carries its source's latent, at t and at t+1."""
    expected = {
        "R": collector.real_latents,
        "IR": collector.real_latents.repeat_interleave(REPEATS, 0),
        "I": collector.imaginary_latents,
    }
    for label in collector.sources:
        data = batch[label]
        want = expected[label].unsqueeze(1).expand(*data.shape, Z)
        torch.testing.assert_close(data[keys.LATENT_SAMPLE], want)
        torch.testing.assert_close(data[NEXT_LATENT], want)


def test_is_a_torchrl_collector_with_tags_and_exact_ratios():
    collector = _collector()
    assert isinstance(collector, BaseCollector)
    assert collector.frames_per_source == {"R": 40, "IR": 40, "I": 20}
    for _ in range(2):  # episodes continue across batches
        batch = collector.next()
        assert isinstance(batch, TensorDict)
        assert set(batch.keys()) == {"R", "IR", "I"}
        assert batch["R"].shape == (N, 10)
        assert batch["IR"].shape == (N * REPEATS, 5)
        assert batch["I"].shape == (5, 4)
        for label, source in (
            ("R", Source.REAL),
            ("IR", Source.IMAGINED_REAL),
            ("I", Source.IMAGINARY),
        ):
            tag = batch[label, keys.SOURCE]
            assert tag.dtype == SOURCE_DTYPE
            assert tag.shape == batch[label].shape
            assert (tag == int(source)).all()
            assert Source.from_label(label) is source
            assert source.label == label
        assert batch["R"].numel() / batch["IR"].numel() == 1.0
        assert batch["I"].numel() / batch["R"].numel() == 0.5
        _assert_latents(batch, collector)
        # real rows keep their ground truth for metrics; imagined rows have none
        assert (batch["R", keys.TASK_ID][:, 0] == collector.real_env.base_env.task_ids).all()
        assert keys.TASK_ID not in batch["I"]
    stats = collector.stats()
    assert stats["frames"] == 200
    assert stats["requested_frames_per_batch"] == 100
    # trajectory ids are unique across the sources
    ids = [batch[label, "collector", "traj_ids"][:, 0] for label in collector.sources]
    assert len(torch.cat(ids).unique()) == sum(len(i) for i in ids)
    collector.update_policy_weights_()  # shared policy: a no-op that must not raise
    collector.shutdown()


@pytest.mark.parametrize(
    ("ratios", "sources"),
    [
        pytest.param({"R": 1.0}, ("R",), id="R8"),
        pytest.param({"R": 1.0, "IR": 1.0}, ("R", "IR"), id="R8IR8"),
        pytest.param({"R": 1.0, "IR": 0.0, "I": 0.5}, ("R", "I"), id="R8I8"),
        pytest.param({"R": 2.0, "I": 0.5}, ("R", "I"), id="R16I8"),
    ],
)
def test_ratio_zero_disables_a_source(ratios, sources):
    collector = _collector(ratios)
    i_state = collector.imaginary_env._generator.get_state()
    batch = collector.next()
    assert collector.sources == sources
    assert tuple(sorted(batch.keys())) == tuple(sorted(sources))
    for label in sources:
        assert batch[label].numel() == ratios[label] * 40
    if "I" not in sources:  # a disabled env is never stepped nor reset
        assert torch.equal(collector.imaginary_env._generator.get_state(), i_state)
    _assert_latents(batch, collector)


def test_configuration_errors():
    with pytest.raises(ValueError, match="not a whole multiple"):
        _collector({"R": 1.0, "I": 0.3})
    with pytest.raises(ValueError, match="ratio 0"):
        _collector({"R": 0.0})
    with pytest.raises(ValueError, match="unknown data source"):
        _collector({"R": 1.0, "X": 1.0})
    actor, real_env, real, _, _ = _setup()
    with pytest.raises(ValueError, match="no env was given"):
        MixedSourceCollector(actor, real_env, real, frames_per_batch=8, ratios={"R": 1, "I": 1})
    with pytest.raises(ValueError, match="one row per real env row"):
        MixedSourceCollector(actor, real_env, real[:2], frames_per_batch=8)


def test_set_latents_changes_what_is_written():
    collector = _collector()
    collector.next()
    new_real = _real_latents(seed=5) * 2
    new_imaginary = _imaginary_latents(new_real)
    collector.set_latents(new_real, new_imaginary)
    torch.testing.assert_close(collector.real_latents, new_real)
    torch.testing.assert_close(collector.imaginary_latents, new_imaginary)
    batch = collector.next()
    _assert_latents(batch, collector)  # from the first step on: new episodes started
    torch.testing.assert_close(batch["IR", keys.LATENT_SAMPLE][1, 0], new_real[0])
    with pytest.raises(ValueError, match="shape"):
        collector.set_latents(torch.zeros(N + 1, Z))


def test_cartpole_latents_survive_partial_resets():
    collector = _collector({"R": 1.0, "IR": 1.0}, frames_per_batch=400, env_class=CartPoleEnv)
    batch = collector.next()
    assert batch["R", keys.ACTION].dtype == torch.int64  # one-hot actions, as the spec says
    assert batch["R", keys.NEXT, keys.DONE].any()  # episodes ended and restarted mid-batch
    _assert_latents(batch, collector)


def test_total_frames_ends_iteration():
    collector = _collector({"R": 1.0}, frames_per_batch=8, total_frames=20)
    batches = list(collector)
    assert len(batches) == 3
    assert collector.stats()["frames"] == 24


def test_state_dict_round_trip():
    source = _collector()
    before = [source.next()]
    source.set_latents(_real_latents(seed=7), _imaginary_latents(_real_latents(seed=7)))
    before.append(source.next())
    buffer = io.BytesIO()
    torch.save(source.state_dict(), buffer)

    resumed = []
    for k in (1, 2):  # two collectors in different states, both restored from the same one
        collector = _collector()  # same (external) policy and decoder weights as the source
        collector.set_seed(100 * k)
        collector.set_latents(k * _real_latents(), k * _imaginary_latents(_real_latents()))
        for _ in range(k):
            collector.next()
        buffer.seek(0)
        collector.load_state_dict(torch.load(buffer, weights_only=False))
        torch.testing.assert_close(collector.real_latents, source.real_latents)
        torch.testing.assert_close(collector.imaginary_latents, source.imaginary_latents)
        torch.testing.assert_close(
            collector.imagined_real_env.start_observations,
            source.imagined_real_env.start_observations,
        )
        assert collector.stats()["frames"] == source.stats()["frames"]
        torch.manual_seed(0)
        resumed.append(collector.next())
    for label in source.sources:
        torch.testing.assert_close(resumed[0][label], resumed[1][label])
    used = torch.cat(
        [b[label, "collector", "traj_ids"].reshape(-1) for b in before for label in source.sources]
    )
    for label in source.sources:  # ids are not reused
        assert not torch.isin(resumed[0][label, "collector", "traj_ids"], used).any(), label
    _assert_latents(resumed[0], source)


def test_latent_context_is_a_valid_transform():
    latents = _real_latents()
    env = TransformedEnv(
        Navigation2DEnv(Navigation2DEnv.family.sample_uniform(N, seed=0), seed=0),
        LatentContext(latents),
    )
    check_env_specs(env)
    data = env.rollout(3, break_when_any_done=False)
    torch.testing.assert_close(data[NEXT_LATENT][:, -1], latents)
    assert not data[keys.LATENT_SAMPLE].requires_grad
    env.transform.set_latents(-latents)
    torch.testing.assert_close(env.reset()[keys.LATENT_SAMPLE], -latents)
    small = TransformedEnv(
        Navigation2DEnv(Navigation2DEnv.family.sample_uniform(2, seed=0)), LatentContext(latents)
    )
    with pytest.raises(ValueError, match="batch size"):
        small.reset()
    with pytest.raises(ValueError, match="batch size"):
        small.observation_spec  # noqa: B018
