"""The real source in worker processes: TorchRL's MultiSyncCollector, latents with the policy."""

from __future__ import annotations

import copy
import subprocess
import sys
from functools import partial

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType

from metadreamer_rl import keys
from metadreamer_rl.collectors import (
    LatentContext,
    MixedSourceCollector,
    OnlinePosterior,
    TaskLatents,
)
from metadreamer_rl.data.collection import seeded_worker_env, split_tasks
from metadreamer_rl.families import CartPoleEnv, Navigation2DEnv
from metadreamer_rl.modules import make_context_encoder
from metadreamer_rl.modules.actor_critic import make_discrete_sac_agent, make_sac_agent

torch.set_num_threads(1)

Z, N, STEPS = 3, 4, 12
NEXT_LATENT = (keys.NEXT, *keys.LATENT_SAMPLE)
TASKS = Navigation2DEnv.family.sample_uniform(N, seed=3)


def _latents(scale: float = 1.0) -> torch.Tensor:
    return scale * torch.arange(N * Z, dtype=torch.float32).reshape(N, Z)


def _factories(seed: int = 0, tasks=TASKS) -> list:
    return [
        partial(seeded_worker_env, part, 1, seed + i, "cpu")
        for i, part in enumerate(split_tasks(tasks, 2))
    ]


@pytest.fixture(scope="module")
def worker_run():
    """A deterministic actor collected by two workers, and the same in this process."""
    torch.manual_seed(0)
    actor, _ = make_sac_agent(Navigation2DEnv, latent_dim=Z, hidden_dim=8)
    initial = copy.deepcopy(actor)
    collector = MixedSourceCollector(
        actor,
        _factories(),
        _latents(),
        frames_per_batch=N * STEPS,
        exploration_type=ExplorationType.DETERMINISTIC,
    )
    try:
        first = collector.next()["R"]
        collector.set_latents(_latents(-1.0))
        second = collector.next()["R"]
        with torch.no_grad():  # a trainer's update, after which the workers must act on it
            for param in actor.parameters():
                param.add_(0.5)
        third = collector.next()["R"]
        state = collector.state_dict()
        collector.load_state_dict(state)
        resumed = collector.next()["R"]
    finally:
        collector.shutdown()
    return initial, actor, first, second, third, state, resumed


def _in_process(actor, latents: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """Each worker's slice collected here with TorchRL's Collector and `LatentContext`."""
    parts = []
    for factory, rows in zip(_factories(seed), latents.split(2), strict=True):
        env = TransformedEnv(factory(), LatentContext(rows))
        collector = Collector(
            env,
            actor,
            frames_per_batch=2 * STEPS,
            total_frames=-1,
            exploration_type=ExplorationType.DETERMINISTIC,
            auto_register_policy_transforms=False,
        )
        parts.append(collector.next())
        collector.shutdown()
    return torch.cat(parts)


def test_workers_step_the_same_transitions_as_this_process(worker_run):
    initial, _, first, *_ = worker_run
    here = _in_process(initial, _latents())
    assert first.shape == (N, STEPS)
    torch.testing.assert_close(first[keys.TASK_ID][:, 0], TASKS.task_ids)
    for key in (keys.OBSERVATION, keys.ACTION, (keys.NEXT, keys.OBSERVATION)):
        torch.testing.assert_close(first[key], here[key], msg=str(key))
    torch.testing.assert_close(first[(keys.NEXT, keys.REWARD)], here[(keys.NEXT, keys.REWARD)])


def test_every_transition_carries_its_tasks_latent_for_s_and_s_next(worker_run):
    _, _, first, second, *_ = worker_run
    for batch, latents in ((first, _latents()), (second, _latents(-1.0))):
        want = latents[:, None].expand(N, STEPS, Z)
        torch.testing.assert_close(batch[keys.LATENT_SAMPLE], want)
        torch.testing.assert_close(batch[NEXT_LATENT], want)


def test_new_latents_and_weights_reach_the_workers_at_the_next_batch(worker_run):
    _, actor, _, second, third, *_ = worker_run
    # After set_latents the episodes restart: the first step acts on the new latents.
    assert bool((second[keys.STEP_COUNT][:, 0] == 0).all())
    with torch.no_grad():
        acted = actor(third[:, :1].select(keys.OBSERVATION, keys.LATENT_SAMPLE).clone())
    torch.testing.assert_close(third["loc"][:, 0], acted["loc"][:, 0])


def test_state_dict_holds_counters_and_resumed_workers_collect(worker_run):
    *_, state, resumed = worker_run
    assert state["frames"] == 3 * N * STEPS
    assert state["sources"] == {}  # the workers' env states are theirs
    torch.testing.assert_close(state["real_latents"], _latents(-1.0))
    assert resumed.shape == (N, STEPS)
    assert bool((resumed[keys.STEP_COUNT][:, 0] == 0).all())


def test_a_resume_reseeds_the_workers_from_the_runs_own_saved_generator():
    # CartPole: its start states are random (Navigation-2D's are the origin).
    factories = _factories(tasks=CartPoleEnv.family.sample_uniform(N, seed=3))
    torch.manual_seed(5)
    actor, _ = make_discrete_sac_agent(CartPoleEnv, latent_dim=Z, hidden_dim=8)
    before = torch.get_rng_state()
    collector = MixedSourceCollector(
        actor,
        factories,
        _latents(),
        frames_per_batch=N * STEPS,
        exploration_type=ExplorationType.DETERMINISTIC,
    )
    try:
        # Probing the factories here left this process's stream alone.
        torch.testing.assert_close(torch.get_rng_state(), before)
        # Seeded from torch's seed (5), whatever the factories seed in their workers.
        state = collector.state_dict()
        torch.testing.assert_close(
            state["generators"]["R"], torch.Generator().manual_seed(5).get_state()
        )
        # Another run (torch seeded with 1) checkpointed at the same frame count.
        other = {**state, "generators": {"R": torch.Generator().manual_seed(1).get_state()}}
        starts = []
        for saved in (state, state, other):
            collector.load_state_dict(saved)
            starts.append(collector.next()["R"][keys.OBSERVATION][:, 0])
    finally:
        collector.shutdown()
    torch.testing.assert_close(starts[0], starts[1])  # the same checkpoint, the same resume
    assert not torch.allclose(starts[0], starts[2])  # another run's resume is its own


def test_worker_collector_is_torchrls_multisync():
    actor, _ = make_sac_agent(Navigation2DEnv, latent_dim=Z, hidden_dim=8)
    collector = MixedSourceCollector(actor, _factories(), _latents(), frames_per_batch=N * 2)
    try:
        assert isinstance(collector.source_collectors["R"], MultiSyncCollector)
        assert collector.real_workers == 2
        assert collector.real_env is None
    finally:
        collector.shutdown()


_NEVER_SHUT_DOWN = """
import torch
from functools import partial
from metadreamer_rl.collectors import MixedSourceCollector
from metadreamer_rl.data.collection import seeded_worker_env, split_tasks
from metadreamer_rl.families import Navigation2DEnv
from metadreamer_rl.modules.actor_critic import make_sac_agent

if __name__ == "__main__":
    tasks = Navigation2DEnv.family.sample_uniform(4, seed=0)
    actor, _ = make_sac_agent(Navigation2DEnv, latent_dim=3, hidden_dim=8)
    factories = [partial(seeded_worker_env, part, 1, 0, "cpu") for part in split_tasks(tasks, 2)]
    collector = MixedSourceCollector(actor, factories, torch.zeros(4, 3), frames_per_batch=8)
    collector.next()
    print("collected")
"""


def test_a_collector_never_shut_down_lets_the_interpreter_exit(tmp_path):
    script = tmp_path / "never_shut_down.py"  # spawned workers re-import a main file
    script.write_text(_NEVER_SHUT_DOWN)
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "collected" in done.stdout


def test_workers_reject_an_env_transform_latent_provider():
    actor, _ = make_sac_agent(Navigation2DEnv, latent_dim=Z, hidden_dim=8)
    encoder = make_context_encoder("gru", observation_dim=2, action_dim=2, latent_dim=Z)
    provider = OnlinePosterior(encoder, context_steps=4)
    with pytest.raises(ValueError, match="real_latent_provider"):
        MixedSourceCollector(
            actor, _factories(), _latents(), real_latent_provider=provider, frames_per_batch=8
        )
    with pytest.raises(TypeError, match="env factories"):
        MixedSourceCollector(actor, [], _latents(), frames_per_batch=8)
    with pytest.raises(ValueError, match="one row per real env row"):
        MixedSourceCollector(actor, _factories(), _latents()[:3], frames_per_batch=8)


def test_task_latents_look_up_rows_by_task_id():
    table = TaskLatents(torch.tensor([5, 2, 9]), torch.eye(3))
    td = TensorDict({keys.TASK_ID: torch.tensor([9, 5, 5, 2])}, batch_size=[4])
    torch.testing.assert_close(table(td)[keys.LATENT_SAMPLE], torch.eye(3)[[2, 0, 0, 1]])
    table.set_latents(2 * torch.eye(3))
    torch.testing.assert_close(table(td)[keys.LATENT_SAMPLE], 2 * torch.eye(3)[[2, 0, 0, 1]])
    assert set(dict(table.named_buffers())) == {"latents", "row_of"}  # synced with the policy
    with pytest.raises(KeyError, match="no latent"):
        table(TensorDict({keys.TASK_ID: torch.tensor([3])}, batch_size=[1]))
    with pytest.raises(KeyError, match="no latent"):
        table(TensorDict({keys.TASK_ID: torch.tensor([10])}, batch_size=[1]))
    with pytest.raises(ValueError, match="distinct task id"):
        TaskLatents(torch.tensor([1, 1, 2]), torch.eye(3))
    with pytest.raises(ValueError, match="shape"):
        table.set_latents(torch.eye(2))
    with pytest.raises(ValueError, match="non-finite"):
        table.set_latents(torch.full((3, 3), float("nan")))
