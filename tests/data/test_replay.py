"""Real data: collection over a task set, exploration policies, and the per-task replay."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import InitTracker, TransformedEnv

from metadreamer_rl import keys
from metadreamer_rl.data import TaskReplay, collect_transitions
from metadreamer_rl.data.exploration import make_exploration_policy
from metadreamer_rl.families import CartPoleEnv, Navigation2DEnv
from metadreamer_rl.families.cartpole import CARTPOLE
from metadreamer_rl.families.navigation2d import NAVIGATION2D
from metadreamer_rl.tasks import TaskSet

FAMILIES = [pytest.param(NAVIGATION2D, id="navigation2d"), pytest.param(CARTPOLE, id="cartpole")]
RUNNING = "running_index"  # added by the tests: position in its task's transition stream


def _tasks(family, n: int = 3) -> TaskSet:
    """``n`` tasks with non-contiguous ids."""
    tasks = family.sample_uniform(n, seed=0)
    return TaskSet(family, tasks.factors, task_ids=torch.arange(n) * 10 + 5)


def _with_running_index(td: TensorDict) -> TensorDict:
    """Adds each transition's index in its task's stream, in the order `extend` stores them."""
    flat = td.reshape(-1)
    ids = flat.get(keys.TASK_ID)
    running = torch.empty_like(ids)
    for tid in torch.unique(ids):
        mask = ids == tid
        running[mask] = torch.arange(int(mask.sum()))
    flat.set(RUNNING, running)
    return flat.reshape(td.shape)


def _stream(task_id: int, start: int, n: int, dim: int = 2) -> TensorDict:
    """``n`` transitions of one task, numbered ``start, start + 1, ...``."""
    index = torch.arange(start, start + n)
    return TensorDict(
        {
            keys.TASK_ID: torch.full((n,), task_id),
            RUNNING: index,
            keys.OBSERVATION: index[:, None].float().expand(n, dim),
            keys.NEXT: {keys.REWARD: -index[:, None].float()},
        },
        batch_size=[n],
    )


class TestCollectTransitions:
    @pytest.mark.parametrize("family", FAMILIES)
    @pytest.mark.parametrize(("rollouts", "steps"), [(1, 5), (3, 12)])
    def test_shapes_grouping_and_ground_truth(self, family, rollouts, steps):
        tasks = _tasks(family, 3)
        td = collect_transitions(tasks, rollouts_per_task=rollouts, steps=steps, seed=0)
        N = len(tasks)
        assert td.shape == (N * rollouts, steps)
        env_class = {"navigation2d": Navigation2DEnv, "cartpole": CartPoleEnv}[family.name]
        assert td[keys.OBSERVATION].shape == (N * rollouts, steps, env_class.state_dim)
        assert td[keys.NEXT, keys.REWARD].shape == (N * rollouts, steps, 1)
        expected_ids = tasks.task_ids.repeat_interleave(rollouts)  # rows grouped by task
        assert torch.equal(td[keys.TASK_ID], expected_ids[:, None].expand(-1, steps))
        # the ground truth is state, carried on each transition's root and not in "next"
        assert keys.TASK_ID not in td[keys.NEXT]
        expected_factors = tasks.factors.repeat_interleave(rollouts, dim=0)
        assert torch.equal(td[keys.FACTORS], expected_factors[:, None].expand(-1, steps, -1))
        assert torch.isfinite(td[keys.NEXT, keys.OBSERVATION]).all()

    def test_default_steps_is_the_horizon(self):
        td = collect_transitions(_tasks(NAVIGATION2D, 2), seed=0)
        assert td.shape == (2, Navigation2DEnv.horizon)

    def test_episodes_reset_in_place(self):
        """CartPole episodes end early under random pushes; rows still hold every step."""
        td = collect_transitions(_tasks(CARTPOLE, 2), rollouts_per_task=4, steps=100, seed=0)
        assert td.shape == (8, 100)
        done = td[keys.NEXT, keys.DONE].squeeze(-1)
        assert done[:, :-1].any()  # some episode ended before the last step
        # After an end the next step starts afresh (step_count back at 0).
        rows, cols = done[:, :-1].nonzero(as_tuple=True)
        assert (td[keys.STEP_COUNT][rows, cols + 1] == 0).all()

    @pytest.mark.parametrize(
        ("family", "policy"),
        [(NAVIGATION2D, "random"), (NAVIGATION2D, "ou"), (CARTPOLE, "random")],
        ids=["navigation2d-random", "navigation2d-ou", "cartpole-random"],  # 'ou': continuous only
    )
    def test_seeded(self, family, policy):
        tasks = _tasks(family, 2)
        a = collect_transitions(tasks, rollouts_per_task=2, steps=10, policy=policy, seed=3)
        b = collect_transitions(tasks, rollouts_per_task=2, steps=10, policy=policy, seed=3)
        c = collect_transitions(tasks, rollouts_per_task=2, steps=10, policy=policy, seed=4)
        for key in (keys.ACTION, (keys.NEXT, keys.OBSERVATION), (keys.NEXT, keys.REWARD)):
            assert torch.equal(a[key], b[key]), key
        assert not torch.equal(a[keys.ACTION], c[keys.ACTION])

    def test_takes_a_policy_module(self):
        tasks = _tasks(NAVIGATION2D, 2)
        env = Navigation2DEnv(tasks)
        policy = make_exploration_policy(env.action_spec, "random")
        td = collect_transitions(tasks, steps=4, policy=policy, seed=0)
        assert td.shape == (2, 4)

    @pytest.mark.parametrize(
        ("field", "value"),
        [("rollouts_per_task", 0), ("steps", 0), ("steps", -1), ("steps", 2.5), ("workers", 0)],
    )
    def test_a_bad_count_is_named(self, field, value):
        # steps=0 once ran a whole horizon; -1 failed deep inside TorchRL's rollout.
        with pytest.raises(ValueError, match=f"{field} must be a positive integer"):
            collect_transitions(_tasks(NAVIGATION2D, 2), **{field: value})

    def test_no_tasks_is_named(self):
        with pytest.raises(ValueError, match="needs at least one task"):
            collect_transitions(_tasks(NAVIGATION2D, 2)[:0])


class TestCollectInWorkers:
    """``workers > 1``: TorchRL's MultiSyncCollector, one process per part of the tasks."""

    def test_rows_grouped_by_task_reset_in_place_and_seeded(self):
        tasks = _tasks(CARTPOLE, 3)
        runs = [
            collect_transitions(tasks, rollouts_per_task=2, steps=40, seed=seed, workers=2)
            for seed in (5, 5, 6)
        ]
        for td in runs:
            assert td.shape == (6, 40)
            expected_ids = tasks.task_ids.repeat_interleave(2)
            assert torch.equal(td[keys.TASK_ID], expected_ids[:, None].expand(-1, 40))
            expected_factors = tasks.factors.repeat_interleave(2, dim=0)
            assert torch.equal(td[keys.FACTORS], expected_factors[:, None].expand(-1, 40, -1))
            done = td[keys.NEXT, keys.DONE].squeeze(-1)
            rows, cols = done[:, :-1].nonzero(as_tuple=True)
            assert len(rows) > 0  # random pushes end CartPole episodes early
            assert (td[keys.STEP_COUNT][rows, cols + 1] == 0).all()
        for key in (keys.ACTION, (keys.NEXT, keys.OBSERVATION), (keys.NEXT, keys.REWARD)):
            assert torch.equal(runs[0][key], runs[1][key]), key  # the same seed, the same data
        assert not torch.equal(runs[0][keys.ACTION], runs[2][keys.ACTION])  # another seed


class TestExploration:
    def test_ou_covers_more_of_navigation2d_than_random(self):
        tasks = _tasks(NAVIGATION2D, 2)
        distance = {}
        for kind in ("random", "ou"):
            td = collect_transitions(tasks, rollouts_per_task=16, policy=kind, seed=0)
            reached = td[keys.NEXT, keys.OBSERVATION].norm(dim=-1)  # from the origin
            distance[kind] = reached.max(-1).values.mean().item()
        assert distance["ou"] > 2 * distance["random"], distance

    def test_ou_actions_are_correlated_and_in_bounds(self):
        td = collect_transitions(_tasks(NAVIGATION2D, 2), rollouts_per_task=8, policy="ou", seed=0)
        action = td[keys.ACTION]
        assert (action.abs() <= 1).all()
        lag1 = torch.corrcoef(torch.stack([action[:, :-1].flatten(), action[:, 1:].flatten()]))
        assert lag1[0, 1] > 0.5
        random = collect_transitions(_tasks(NAVIGATION2D, 2), rollouts_per_task=8, seed=0)
        action = random[keys.ACTION]
        lag1 = torch.corrcoef(torch.stack([action[:, :-1].flatten(), action[:, 1:].flatten()]))
        assert lag1[0, 1].abs() < 0.2

    def test_ou_on_discrete_actions_raises(self):
        with pytest.raises(ValueError, match="'ou' exploration needs continuous bounded actions"):
            collect_transitions(_tasks(CARTPOLE, 2), steps=3, policy="ou")
        env = CartPoleEnv(_tasks(CARTPOLE, 2), categorical_action_encoding=True)
        with pytest.raises(ValueError, match="continuous"):
            make_exploration_policy(env.action_spec, "ou")

    def test_unknown_kind_raises(self):
        env = Navigation2DEnv(_tasks(NAVIGATION2D, 2))
        with pytest.raises(ValueError, match="unknown exploration kind 'levy'"):
            make_exploration_policy(env.action_spec, "levy")

    @pytest.mark.parametrize("categorical", [False, True], ids=["one_hot", "index"])
    def test_weighted_random_draws_discrete_actions_with_the_given_probabilities(self, categorical):
        env = CartPoleEnv(_tasks(CARTPOLE, 4), categorical_action_encoding=categorical, seed=0)
        policy = make_exploration_policy(env.action_spec, "random", action_weights=(1.0, 3.0))
        torch.manual_seed(0)
        td = env.rollout(500, policy=policy, break_when_any_done=False)
        action = td[keys.ACTION]
        assert env.action_spec.is_in(action[:, 0])
        index = action.long() if categorical else action.argmax(-1)
        if not categorical:
            assert torch.equal(action.sum(-1), torch.ones(4, 500))  # one-hot rows
        assert (index == 1).float().mean().item() == pytest.approx(0.75, abs=0.03)

    def test_zero_weight_actions_never_appear(self):
        env = CartPoleEnv(_tasks(CARTPOLE, 2), seed=0)
        policy = make_exploration_policy(env.action_spec, "random", action_weights=[0, 2])
        td = env.rollout(50, policy=policy, break_when_any_done=False)
        assert bool((td[keys.ACTION].argmax(-1) == 1).all())

    @pytest.mark.parametrize(
        ("weights", "message"),
        [
            ((1.0,), "must be 2 finite numbers"),
            ((1.0, float("nan")), "must be 2 finite numbers"),
            ((1.0, -1.0), "non-negative with a positive sum"),
            ((0.0, 0.0), "non-negative with a positive sum"),
        ],
    )
    def test_bad_action_weights_are_named(self, weights, message):
        env = CartPoleEnv(_tasks(CARTPOLE, 2))
        with pytest.raises(ValueError, match=message):
            make_exploration_policy(env.action_spec, "random", action_weights=weights)

    def test_action_weights_need_discrete_actions(self):
        env = Navigation2DEnv(_tasks(NAVIGATION2D, 2))
        with pytest.raises(ValueError, match="need discrete actions, got Bounded"):
            make_exploration_policy(env.action_spec, "random", action_weights=(1.0, 1.0))

    def test_ou_policy_runs_in_an_env_with_init_tracker(self):
        env = TransformedEnv(Navigation2DEnv(_tasks(NAVIGATION2D, 3), seed=0), InitTracker())
        policy = make_exploration_policy(env.action_spec, "ou")
        td = env.rollout(6, policy=policy, break_when_any_done=False)
        assert td[keys.ACTION].shape == (3, 6, 2)
        assert td[keys.ACTION].abs().sum() > 0


class TestTaskReplay:
    def _create_mock_replay(self, family=NAVIGATION2D, capacity=200, L=8, rollouts=2, steps=30):
        tasks = _tasks(family, 3)
        td = _with_running_index(
            collect_transitions(tasks, rollouts_per_task=rollouts, steps=steps, seed=0)
        )
        replay = TaskReplay(capacity_per_task=capacity, context_length=L)
        replay.extend(td)
        return replay, tasks, td

    @pytest.mark.parametrize("family", FAMILIES)
    def test_extend_counts_per_task(self, family):
        replay, tasks, _ = self._create_mock_replay(family, rollouts=2, steps=30)
        assert replay.task_ids == sorted(tasks.task_ids.tolist())
        for tid in tasks.task_ids.tolist():
            assert replay.num_transitions(tid) == 60
        assert replay.num_transitions(12345) == 0
        assert len(replay) == 180

    @pytest.mark.parametrize("family", FAMILIES)
    @pytest.mark.parametrize("M", [1, 6])
    def test_sample_context_windows(self, family, M):
        L = 8
        replay, tasks, _ = self._create_mock_replay(family, L=L)
        torch.manual_seed(0)
        context = replay.sample_context(M)
        assert context.shape == (3, M, L)
        task_id = context[keys.TASK_ID]
        # Each task's windows come in the order of replay.task_ids; a window holds one task.
        expected = torch.tensor(replay.task_ids)[:, None, None].expand(3, M, L)
        assert torch.equal(task_id, expected)
        # Consecutive transitions of the task's stream, in order.
        assert (context[RUNNING].diff(dim=-1) == 1).all()
        # The windows are real stored transitions: ground truth agrees with the task.
        for n, tid in enumerate(replay.task_ids):
            row = tasks.task_ids.tolist().index(tid)
            assert torch.equal(context[keys.FACTORS][n], tasks.factors[row].expand(M, L, -1))

    def test_sample_context_of_chosen_tasks(self):
        replay, tasks, _ = self._create_mock_replay()
        ids = [tasks.task_ids[2].item(), tasks.task_ids[0].item()]
        context = replay.sample_context(4, task_ids=ids)
        assert context.shape == (2, 4, 8)
        assert torch.equal(context[keys.TASK_ID][:, 0, 0], torch.tensor(ids))

    def test_windows_cover_the_stream(self):
        """Every start position is drawn: windows are not stuck at row or episode starts."""
        replay = TaskReplay(capacity_per_task=50, context_length=5)
        replay.extend(_stream(1, 0, 20))
        torch.manual_seed(0)
        starts = replay.sample_context(400)[RUNNING][0, :, 0]
        assert set(starts.tolist()) == set(range(16))

    def test_sample_returns_stored_transitions_of_chosen_tasks(self):
        replay, tasks, td = self._create_mock_replay()
        stored = {
            (tid, i, *obs)
            for tid, i, obs in zip(
                td[keys.TASK_ID].flatten().tolist(),
                td[RUNNING].flatten().tolist(),
                td[keys.OBSERVATION].reshape(-1, 2).tolist(),
                strict=True,
            )
        }
        chosen = tasks.task_ids[[0, 2]].tolist()
        torch.manual_seed(0)
        sample = replay.sample(300, task_ids=chosen)
        assert sample.shape == (300,)
        got = list(
            zip(
                sample[keys.TASK_ID].tolist(),
                sample[RUNNING].tolist(),
                sample[keys.OBSERVATION].tolist(),
                strict=True,
            )
        )
        assert all((tid, i, *obs) in stored for tid, i, obs in got)
        assert set(sample[keys.TASK_ID].tolist()) == set(chosen)
        all_tasks = replay.sample(50)
        assert set(all_tasks[keys.TASK_ID].tolist()) <= set(tasks.task_ids.tolist())

    def test_sample_is_proportional_to_task_sizes(self):
        replay = TaskReplay(capacity_per_task=100, context_length=2)
        replay.extend(_stream(0, 0, 90))
        replay.extend(_stream(1, 0, 10))
        torch.manual_seed(0)
        share = (replay.sample(4000)[keys.TASK_ID] == 0).float().mean().item()
        assert share == pytest.approx(0.9, abs=0.03)

    def test_capacity_drops_oldest(self):
        replay = TaskReplay(capacity_per_task=10, context_length=4)
        replay.extend(_stream(0, 0, 8))
        replay.extend(_stream(0, 8, 6))  # 14 in all: 0..3 are dropped
        replay.extend(_stream(1, 0, 5))
        assert replay.num_transitions(0) == 10
        assert replay.num_transitions(1) == 5
        torch.manual_seed(0)
        kept = set(replay.sample(500, task_ids=[0])[RUNNING].tolist())
        assert kept == set(range(4, 14))
        # Windows still follow the stream across the storage's wrap-around.
        windows = replay.sample_context(300, task_ids=[0])[RUNNING][0]
        assert (windows.diff(dim=-1) == 1).all()
        assert set(windows[:, 0].tolist()) == set(range(4, 11))

    def test_exactly_one_window(self):
        replay = TaskReplay(capacity_per_task=6, context_length=6)
        replay.extend(_stream(0, 0, 6))
        windows = replay.sample_context(3)[RUNNING]
        assert torch.equal(windows, torch.arange(6).expand(1, 3, 6))
        replay.extend(_stream(0, 6, 2))  # full storage, written past its end
        windows = replay.sample_context(3)[RUNNING]
        assert torch.equal(windows, torch.arange(2, 8).expand(1, 3, 6))

    def test_an_empty_replay_is_named_by_every_sampler(self):
        # sample_context and sample_per_task once failed with "'NoneType' object is not
        # subscriptable".
        replay = TaskReplay(capacity_per_task=20, context_length=6)
        empty = "the replay holds no transitions; extend it before sampling"
        for sample in (
            lambda: replay.sample_context(2),
            lambda: replay.sample(4),
            lambda: replay.sample_per_task(4, task_ids=None),
        ):
            with pytest.raises(ValueError, match=empty):
                sample()
        with pytest.raises(ValueError, match=r"tasks \[3\] hold no transitions"):
            replay.sample_per_task(4, task_ids=[3])
        replay.extend(_stream(0, 0, 10))
        replay.clear(0)  # a replay whose every task was cleared is empty again
        with pytest.raises(ValueError, match=empty):
            replay.sample_context(2)

    def test_an_empty_task_list_is_named(self):
        replay = TaskReplay(capacity_per_task=20, context_length=6)
        replay.extend(_stream(0, 0, 10))
        with pytest.raises(ValueError, match="task_ids is empty; name at least one task"):
            replay.sample_per_task(4, task_ids=[])

    @pytest.mark.parametrize(
        ("sample", "name"),
        [
            (lambda replay, n: replay.sample_context(n), "windows_per_task"),
            (lambda replay, n: replay.sample(n), "batch_size"),
            (lambda replay, n: replay.sample_per_task(n, task_ids=[0]), "batch_size"),
        ],
    )
    @pytest.mark.parametrize("count", [0, -1])
    def test_a_bad_sample_size_is_named(self, sample, name, count):
        replay = TaskReplay(capacity_per_task=20, context_length=6)
        replay.extend(_stream(0, 0, 10))
        with pytest.raises(ValueError, match=rf"{name} must be a positive integer \(1 or more\)"):
            sample(replay, count)

    def test_too_few_transitions_raises(self):
        replay = TaskReplay(capacity_per_task=20, context_length=6)
        replay.extend(_stream(0, 0, 10))
        replay.extend(_stream(3, 0, 5))
        with pytest.raises(ValueError, match=r"tasks \[3\] hold fewer than context_length=6"):
            replay.sample_context(2)
        with pytest.raises(ValueError, match=r"tasks \[7\]"):
            replay.sample_context(2, task_ids=[0, 7])  # a task with no data at all
        assert replay.sample_context(2, task_ids=[0]).shape == (1, 2, 6)

    @pytest.mark.parametrize(("capacity", "L"), [(5, 6), (10, 0)])
    def test_bad_context_length_raises(self, capacity, L):
        with pytest.raises(ValueError, match="context_length"):
            TaskReplay(capacity_per_task=capacity, context_length=L)

    def test_extend_needs_task_id(self):
        replay = TaskReplay(capacity_per_task=10, context_length=2)
        td = _stream(0, 0, 5)
        del td[keys.TASK_ID]
        with pytest.raises(KeyError, match="task_id"):
            replay.extend(td)

    def test_one_extend_of_many_tasks_keeps_each_tasks_newest_in_order(self):
        """Rows of one task in one batch keep row-major time order; overflow drops the oldest."""
        replay = TaskReplay(capacity_per_task=5, context_length=2)
        rows = torch.stack([_stream(7, 0, 4), _stream(3, 100, 4), _stream(7, 4, 4)])  # [3, 4]
        replay.extend(rows)
        assert replay.task_ids == [3, 7]
        assert replay.transitions(7)[RUNNING].tolist() == [3, 4, 5, 6, 7]
        assert replay.transitions(3)[RUNNING].tolist() == [100, 101, 102, 103]
        replay.extend(_stream(7, 8, 12))  # more than the capacity in one go
        assert replay.transitions(7)[RUNNING].tolist() == [15, 16, 17, 18, 19]

    def test_growing_past_the_allocated_tasks_keeps_what_is_stored(self):
        replay = TaskReplay(capacity_per_task=4, context_length=2)
        for tid in range(9):  # each new task may reallocate the rows
            replay.extend(_stream(100 - tid, 10 * tid, 3))
        assert replay.task_ids == list(range(92, 101))
        for tid in range(9):
            expected = [10 * tid + i for i in range(3)]
            assert replay.transitions(100 - tid)[RUNNING].tolist() == expected

    def test_a_missing_entry_is_refused_and_a_new_one_reads_zero_elsewhere(self):
        replay = TaskReplay(capacity_per_task=4, context_length=2)
        assert replay.entries == []
        replay.extend(_stream(0, 0, 3))
        assert set(replay.entries) == {
            keys.TASK_ID,
            RUNNING,
            keys.OBSERVATION,
            (keys.NEXT, keys.REWARD),
        }
        missing = _stream(1, 0, 2).exclude(keys.OBSERVATION)
        with pytest.raises(ValueError, match=r"lack the stored entries \['observation'\]"):
            replay.extend(missing)
        assert replay.task_ids == [0]  # nothing was written
        extra = _stream(0, 3, 1)
        extra.set("bonus", torch.full((1,), 7.0))
        replay.extend(extra)
        replay.extend(_stream(5, 0, 1).update({"bonus": torch.full((1,), 3.0)}))  # grows rows
        assert replay.transitions(0)["bonus"].tolist() == [0.0, 0.0, 0.0, 7.0]
        assert replay.transitions(5)["bonus"].tolist() == [3.0]

    def test_an_empty_extend_changes_nothing(self):
        replay = TaskReplay(capacity_per_task=4, context_length=2)
        replay.extend(_stream(0, 0, 0))
        assert len(replay) == 0
        assert replay.task_ids == []


def test_state_dict_round_trip_restores_every_task():
    tasks = NAVIGATION2D.grid([2, 2])
    replay = TaskReplay(capacity_per_task=300, context_length=8)
    replay.extend(collect_transitions(tasks, rollouts_per_task=2, seed=0))
    restored = TaskReplay(capacity_per_task=300, context_length=8)
    restored.extend(collect_transitions(tasks[:1], rollouts_per_task=1, seed=1))  # replaced
    restored.load_state_dict(replay.state_dict())
    assert restored.task_ids == replay.task_ids
    for tid in replay.task_ids:
        n = replay.num_transitions(tid)
        assert restored.num_transitions(tid) == n
        torch.testing.assert_close(
            restored.transitions(tid)["observation"],
            replay.transitions(tid)["observation"],
        )
    torch.manual_seed(0)
    expected = replay.sample(64)
    torch.manual_seed(0)
    torch.testing.assert_close(restored.sample(64)["observation"], expected["observation"])


@pytest.mark.parametrize("written", [14, 10, 7], ids=["wrapped", "just-full", "not-full"])
def test_a_restored_replay_samples_as_the_original_does(written):
    """A full buffer keeps windows from crossing its newest-to-oldest seam after a resume."""
    replay = TaskReplay(capacity_per_task=10, context_length=4)
    replay.extend(_stream(0, 0, written))
    replay.extend(_stream(1, 0, 6))
    restored = TaskReplay(capacity_per_task=10, context_length=4)
    restored.load_state_dict(replay.state_dict())
    drawn = {}
    for name, source in (("original", replay), ("restored", restored)):
        torch.manual_seed(0)
        drawn[name] = source.sample_context(200, task_ids=[0, 1])[RUNNING]
        assert (drawn[name].diff(dim=-1) == 1).all()  # never across the seam
    assert torch.equal(drawn["restored"], drawn["original"])
    assert torch.equal(restored.transitions(0)[RUNNING], replay.transitions(0)[RUNNING])
    assert restored.transitions(0)[RUNNING].tolist() == list(range(max(0, written - 10), written))


def test_state_dict_survives_a_weights_only_load(tmp_path):
    """Checkpoints load with ``weights_only=True``: the state is plain tensors."""
    replay = TaskReplay(capacity_per_task=10, context_length=4)
    replay.extend(torch.cat([_stream(0, 0, 14), _stream(5, 0, 6)]))
    torch.save(replay.state_dict(), tmp_path / "replay.pt")
    restored = TaskReplay(capacity_per_task=10, context_length=4)
    restored.load_state_dict(torch.load(tmp_path / "replay.pt", weights_only=True))
    for tid in (0, 5):
        assert torch.equal(restored.transitions(tid)[RUNNING], replay.transitions(tid)[RUNNING])
    empty = TaskReplay(capacity_per_task=10, context_length=4)
    restored.load_state_dict(empty.state_dict())
    assert len(restored) == 0


def test_load_state_dict_names_an_older_format():
    replay = TaskReplay(capacity_per_task=10, context_length=4)
    old = {"capacity_per_task": 10, "context_length": 4, "buffers": {}}
    with pytest.raises(KeyError, match="older TaskReplay"):
        replay.load_state_dict(old)


def test_load_state_dict_refuses_other_sizes():
    replay = TaskReplay(capacity_per_task=300, context_length=8)
    with pytest.raises(ValueError, match="capacity_per_task"):
        TaskReplay(capacity_per_task=400, context_length=8).load_state_dict(replay.state_dict())


class TestSamplePerTask:
    def test_each_row_holds_its_own_tasks_transitions(self):
        replay = TaskReplay(capacity_per_task=50, context_length=1)
        replay.extend(torch.cat([_stream(1, 0, 10), _stream(2, 100, 20)]))
        generator = torch.Generator().manual_seed(0)
        batch = replay.sample_per_task(7, [2, 1, 2], generator=generator)
        assert batch.shape == (3, 7)
        assert batch.get(keys.TASK_ID).tolist() == [[2] * 7, [1] * 7, [2] * 7]
        assert batch.get(RUNNING)[1].max() < 10
        assert batch.get(RUNNING)[0].min() >= 100
        again = replay.sample_per_task(7, [2, 1, 2], generator=torch.Generator().manual_seed(0))
        assert torch.equal(batch.get(RUNNING), again.get(RUNNING))

    def test_empty_task_is_named(self):
        replay = TaskReplay(capacity_per_task=50, context_length=1)
        replay.extend(_stream(1, 0, 10))
        with pytest.raises(ValueError, match=r"\[3\]"):
            replay.sample_per_task(4, [1, 3])

    def test_clear_forgets_one_task(self):
        replay = TaskReplay(capacity_per_task=50, context_length=1)
        replay.extend(torch.cat([_stream(1, 0, 10), _stream(2, 100, 20)]))
        replay.clear(1)
        replay.clear(7)  # unknown: nothing to forget
        assert replay.task_ids == [2]
        assert len(replay) == 20
        replay.extend(_stream(1, 50, 3))
        assert replay.transitions(1).get(RUNNING).tolist() == [50, 51, 52]
        replay.clear([2, 1, 9])  # several at once
        assert len(replay) == 0
