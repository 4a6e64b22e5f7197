"""The MetaDreamer loop: config checks, the three data sources, gradient isolation, exact resume."""

from __future__ import annotations

import copy
import threading

import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.algorithms import (
    EncoderDecoderConfig,
    MetaDreamerConfig,
    MetaDreamerTrainer,
    normalised_factors,
)
from metadreamer_rl.algorithms import metadreamer as metadreamer_module
from metadreamer_rl.collectors.mixed_source import Source
from metadreamer_rl.collectors.worker_posterior import PolicyPosterior
from metadreamer_rl.data import collect_transitions
from metadreamer_rl.families import make_meta_env
from metadreamer_rl.families.cartpole import CARTPOLE
from metadreamer_rl.families.highway_merge import HIGHWAY_MERGE_V0
from metadreamer_rl.families.navigation2d import NAVIGATION2D
from metadreamer_rl.families.point_robot import POINT_ROBOT
from metadreamer_rl.modules.relabel import online_labelled, sample_labelable
from metadreamer_rl.objectives import weighted_sources

TINY_LOOP = {
    "iterations": 3,
    "initial_episodes": 1,
    "encoder_pretrain_steps": 3,
    "encoder_steps_per_iteration": 2,
    "policy_updates_per_iteration": 2,
    "batch_size": 16,
    "posterior_windows": 2,
    "imagined_rollouts_per_task": 2,
    "num_imaginary_tasks": 3,
    "imagination_horizon": 5,
    "hidden_dim": 16,
    # Every latent dimension active and every task its own instance, so that the close latents
    # of an untrained encoder still interpolate.
    "active_kl_threshold": 0.0,
    "interpolation_tolerance": 0.0,
}
TINY_MODEL = EncoderDecoderConfig(
    encoder_hidden_dim=16,
    decoder_hidden_dim=16,
    context_length=8,
    windows_per_task=2,
    tasks_per_batch=4,
    min_context_length=2,
)


def make_trainer(sources=("R",), family=NAVIGATION2D, seed=0, **loop) -> MetaDreamerTrainer:
    config = MetaDreamerConfig.from_dict({**TINY_LOOP, "sources": sources, **loop})
    return MetaDreamerTrainer(family.grid([2, 2]), config, TINY_MODEL, seed=seed)


class TestConfig:
    @pytest.mark.parametrize("sources", [(), ("IR",), ("R", "R"), ("R", "X"), ("I", "IR")], ids=str)
    def test_sources_must_hold_r_and_known_labels(self, sources):
        with pytest.raises(ValueError, match="sources"):
            MetaDreamerConfig(sources=sources)

    def test_oracle_learns_from_real_data_only(self):
        with pytest.raises(ValueError, match="oracle"):
            MetaDreamerConfig(sources=("R", "I"), oracle=True)

    @pytest.mark.parametrize(
        ("field", "value"),
        [("iterations", 0), ("batch_size", -1), ("alpha_pi", -0.5), ("gamma", 1.5), ("lr", 0.0)],
    )
    def test_bad_values_name_the_field(self, field, value):
        with pytest.raises(ValueError, match=field):
            MetaDreamerConfig(**{field: value})

    @pytest.mark.parametrize(
        ("fields", "message"),
        [
            ({"protocol": "greedy"}, "protocol must be one of"),
            ({"protocol": "explore_exploit"}, "episodes_per_iteration must be >= 2"),
            (
                {"protocol": "explore_exploit", "episodes_per_iteration": 2, "eval_episodes": 1},
                "eval_episodes must be >= 2",
            ),
            ({"eval_episodes": 0}, "eval_episodes"),
            ({"exploration": "curious"}, "exploration must be one of"),
            ({"label_encoder_tau": 0.0}, "label_encoder_tau"),
            ({"label_encoder_tau": 1.5}, "label_encoder_tau"),
        ],
    )
    def test_latent_path_fields_are_checked(self, fields, message):
        with pytest.raises(ValueError, match=message):
            MetaDreamerConfig(**fields)

    def test_real_workers_must_be_positive(self):
        with pytest.raises(ValueError, match="real_workers"):
            MetaDreamerConfig(real_workers=0)

    def test_unknown_field_and_kind_are_named(self):
        with pytest.raises(ValueError, match="polcy_lr"):
            MetaDreamerConfig.from_dict({"polcy_lr": 1.0})
        with pytest.raises(ValueError, match="imaginary_kinds"):
            MetaDreamerConfig(imaginary_kinds=("dreamy",))


class TestCollect:
    def test_each_source_lands_in_its_buffer_tagged_with_its_latent(self):
        trainer = make_trainer(("R", "IR", "I"))
        trainer.pretrain()
        N, T = 4, trainer.env_class.horizon
        assert trainer.real_frames == N * T  # one random episode per task
        frames = trainer.collect()
        assert frames == {"R": N * T, "IR": N * 2 * 5, "I": 3 * 2 * 5}
        assert trainer.real_frames == 2 * N * T
        assert len(trainer.replay) == 2 * N * T
        imagined = trainer.imagined[: len(trainer.imagined)]
        assert len(imagined) == frames["IR"] + frames["I"]
        source = imagined[keys.SOURCE]
        assert (source == Source.IMAGINED_REAL).sum() == frames["IR"]
        assert (source == Source.IMAGINARY).sum() == frames["I"]
        # IR rows carry the real tasks' latents (each repeated per rollout); I rows new ones.
        latents = imagined[keys.LATENT_SAMPLE]
        real = trainer.collector.real_latents
        ir = latents[source == Source.IMAGINED_REAL]
        assert all(bool((ir_row == real).all(-1).any()) for ir_row in ir)
        i_rows = latents[source == Source.IMAGINARY]
        assert not any(bool((row == real).all(-1).any()) for row in i_rows)
        torch.testing.assert_close(imagined[(keys.NEXT, *keys.LATENT_SAMPLE)], latents)

    def test_r_only_collects_no_imagination(self):
        trainer = make_trainer(("R",))
        trainer.pretrain()
        assert set(trainer.collect()) == {"R"}
        assert len(trainer.imagined) == 0


class TestPolicyUpdate:
    def test_policy_losses_never_reach_the_encoder_or_decoder(self):
        trainer = make_trainer(("R", "I"))
        trainer.pretrain()
        trainer.collect()
        world_model = trainer.encoder_decoder.loss
        for p in world_model.parameters():
            p.grad = None
        before = [p.detach().clone() for p in world_model.parameters()]
        actor_before = [p.detach().clone() for p in trainer.actor.parameters()]
        trainer.prepare_policy_data()
        metrics = trainer.policy_update()
        assert all(p.grad is None for p in world_model.parameters())
        for p, q in zip(world_model.parameters(), before, strict=True):
            assert torch.equal(p, q)
        assert any(
            not torch.equal(p, q)
            for p, q in zip(trainer.actor.parameters(), actor_before, strict=True)
        )
        assert {"loss_actor", "loss_qvalue", "loss_alpha", "alpha"} <= set(metrics.keys())

    @staticmethod
    def _spy_on_loss(trainer, monkeypatch) -> dict:
        """Records the real batch (the first source) of the update's loss mix."""
        seen = {}

        def spy(loss, sources):
            seen.setdefault("batch", sources[0][0])
            return weighted_sources(loss, sources)

        monkeypatch.setattr(metadreamer_module, "weighted_sources", spy)
        return seen

    def test_task_latent_names_the_transitions_task(self, monkeypatch):
        trainer = make_trainer(("R",), real_latent="task")
        trainer.pretrain()
        seen = self._spy_on_loss(trainer, monkeypatch)
        # One distinct latent per task, zero spread: each transition's z names its task.
        loc = torch.arange(4.0)[:, None, None].expand(4, 2, TINY_MODEL.latent_dim).clone()
        trainer._posteriors = (loc, torch.zeros_like(loc))
        trainer.policy_update()
        batch = seen["batch"]
        rows = trainer._row_of[batch[keys.TASK_ID]]
        torch.testing.assert_close(batch[keys.LATENT_SAMPLE][:, 0], rows.float())
        torch.testing.assert_close(
            batch[(keys.NEXT, *keys.LATENT_SAMPLE)], batch[keys.LATENT_SAMPLE]
        )

    def test_online_latent_is_the_meta_test_posterior_of_the_episode_so_far(self):
        trainer = make_trainer(("R",))
        trainer.pretrain()
        trainer.collect()  # a second episode per task, so that the labels span episodes
        L = TINY_MODEL.context_length
        encoder = trainer.encoder_decoder.encoder
        task = trainer.tasks.task_ids[1].item()
        stream = trainer.replay.transitions(task)
        rows = online_labelled(
            trainer.label_encoder,
            trainer.replay,
            *trainer.replay.task_positions(task),
            context_steps=L,
            episodes_per_pass=1,  # one episode a pass: the passes join as one would give
        )
        assert (rows[keys.OBSERVATION] == stream[keys.OBSERVATION]).all()
        for episode_start in (0, trainer.env_class.horizon):
            episode = stream[episode_start : episode_start + L]
            with torch.no_grad():
                loc, _ = encoder(
                    episode[keys.OBSERVATION],
                    episode[keys.ACTION],
                    episode[keys.NEXT, keys.REWARD],
                    episode[keys.NEXT, keys.OBSERVATION],
                )
            z = rows[keys.LATENT_SAMPLE][episode_start:]
            next_z = rows[(keys.NEXT, *keys.LATENT_SAMPLE)][episode_start:]
            torch.testing.assert_close(z[0], torch.zeros_like(z[0]))  # the prior at step 0
            torch.testing.assert_close(z[1 : L + 1], loc)  # after 1..L tuples
            torch.testing.assert_close(z[L + 5], loc[-1])  # held after L
            torch.testing.assert_close(next_z[:L], loc)

    def test_label_episodes_bounds_the_episodes_an_iterations_draws_come_from(self, monkeypatch):
        trainer = make_trainer(("R",), label_episodes=3)
        trainer.pretrain()
        trainer.collect()  # 8 episodes stored: more than 3
        drawn = []

        def spy(*args, **kwargs):
            drawn.append(sample_labelable(*args, **kwargs))
            return drawn[-1]

        monkeypatch.setattr(metadreamer_module, "sample_labelable", spy)
        trainer.prepare_policy_data()
        rows, positions = drawn[0]
        assert len(rows) == trainer.config.policy_updates_per_iteration * trainer.config.batch_size
        starts = trainer.replay.episode_starts(rows, positions)
        assert len(set(zip(rows.tolist(), starts.tolist(), strict=True))) <= 3


class TestLatentPath:
    def test_collection_acts_on_the_online_posterior_it_stores(self):
        """R transitions carry the online z their behaviour acted on; relabelling agrees."""
        trainer = make_trainer(("R",))
        trainer.pretrain()
        trainer.collect()
        task = trainer.tasks.task_ids[0].item()
        collected = trainer.replay.transitions(task)[trainer.env_class.horizon :]
        relabelled = online_labelled(
            trainer.label_encoder,
            trainer.replay,
            *trainer.replay.task_positions(task),
            context_steps=TINY_MODEL.context_length,
        )[trainer.env_class.horizon :]
        torch.testing.assert_close(collected[keys.LATENT_SAMPLE], relabelled[keys.LATENT_SAMPLE])
        assert bool(collected[keys.LATENT_SAMPLE][5].abs().sum() > 0)

    def test_label_encoder_moves_slowly_toward_the_trained_one(self):
        trainer = make_trainer(("R",), label_encoder_tau=0.25)
        label, trained = trainer.label_encoder, trainer.encoder_decoder.encoder
        assert label is not trained
        initial = [p.clone() for p in label.parameters()]
        trainer.pretrain()  # trains the encoder; the label encoder starts from its weights
        pairs = list(zip(label.parameters(), trained.parameters(), strict=True))
        assert all(torch.equal(a, b) for a, b in pairs)
        assert not all(torch.equal(a, b) for a, b in zip(initial, label.parameters(), strict=True))
        before = [p.clone() for p in label.parameters()]
        trainer.train_iteration()
        for old, new, target in zip(before, label.parameters(), trained.parameters(), strict=True):
            # One iteration's lerp: new = old + tau * (target - old), target after the update.
            torch.testing.assert_close(new, old + 0.25 * (target - old))

    def test_without_relabelling_the_stored_z_are_used(self):
        trainer = make_trainer(("R",), relabel=False)
        trainer.pretrain()
        trainer.collect()
        trainer.prepare_policy_data()
        batch = trainer._real_batch()
        stored = trainer.replay.transitions(batch[keys.TASK_ID][0].item())
        assert bool((stored[keys.LATENT_SAMPLE][: trainer.env_class.horizon] == 0).all())
        assert batch[keys.LATENT_SAMPLE].shape == (TINY_LOOP["batch_size"], TINY_MODEL.latent_dim)

    def test_fresh_imagination_keeps_only_the_latest_rollouts(self):
        trainer = make_trainer(("R", "I"), fresh_imagination=True)
        trainer.pretrain()
        first = trainer.collect()["I"]
        assert trainer.collect()["I"] == first
        assert len(trainer.imagined) == first  # the first round's rollouts are gone

    def test_explore_exploit_training_explores_on_the_prior(self):
        trainer = make_trainer(("R",), protocol="explore_exploit", episodes_per_iteration=2)
        trainer.pretrain()
        trainer.collect()
        T = trainer.env_class.horizon
        stream = trainer.replay.transitions(trainer.tasks.task_ids[0].item())[T:]
        assert bool((stream[keys.LATENT_SAMPLE][:T] == 0).all())  # the exploring episode
        held = stream[keys.LATENT_SAMPLE][T:]
        assert not bool((held == 0).all())
        torch.testing.assert_close(held, held[:1].expand_as(held))  # revealed once, then held
        result = trainer.evaluate(NAVIGATION2D.grid([2, 1]), num_episodes=2)
        assert result.returns.shape == (2, 2)

    @pytest.mark.parametrize("oracle", [False, True])
    def test_meta_test_runs_eval_episodes_and_episode_k_starts_alike(self, oracle):
        """The last episode of a 3-episode meta-test starts where PEARL's (3 episodes) does."""
        trainer = make_trainer(("R",), family=POINT_ROBOT, oracle=oracle, eval_episodes=3)
        tasks = POINT_ROBOT.grid([2, 1])  # starts drawn anew each episode
        result = trainer.evaluate(tasks)
        assert result.returns.shape == (2, 3)
        env = make_meta_env(tasks, seed=0)
        starts = [env.reset()[keys.OBSERVATION] for _ in range(3)]
        assert not torch.allclose(starts[1], starts[2])
        torch.testing.assert_close(result.last_episode[:, 0][keys.OBSERVATION], starts[2])

    def test_random_exploration_acts_on_the_posterior_of_a_stored_random_episode(self):
        trainer = make_trainer(("R",), protocol="explore_exploit", exploration="random")
        trainer.pretrain()
        T, N = trainer.env_class.horizon, len(trainer.tasks)
        frames = trainer.collect()
        assert frames["R"] == N * T  # the policy's episode; the exploration one comes on top
        assert trainer.real_frames == 3 * N * T
        for task_id in trainer.tasks.task_ids.tolist():
            stream = trainer.replay.transitions(task_id)[T:]
            explored, exploited = stream[:T], stream[T:]
            assert bool((explored[keys.LATENT_SAMPLE] == 0).all())  # labelled with the prior
            # The z the policy acted on: the revealed posterior of that random episode, by the
            # encoder called once on its first context window.
            L = trainer.model_config.context_length
            with torch.no_grad():
                loc, _ = trainer.label_encoder(
                    explored[keys.OBSERVATION][None, :L],
                    explored[keys.ACTION][None, :L],
                    explored[keys.NEXT, keys.REWARD][None, :L],
                    explored[keys.NEXT, keys.OBSERVATION][None, :L],
                )
            held = exploited[keys.LATENT_SAMPLE]
            torch.testing.assert_close(held, loc[0, -1].expand_as(held))
        first = trainer.evaluate(NAVIGATION2D.grid([2, 1]), num_episodes=2)
        again = trainer.evaluate(NAVIGATION2D.grid([2, 1]), num_episodes=2)
        torch.testing.assert_close(first.returns, again.returns)  # seeded exploration

    def test_explored_episodes_can_carry_the_z_revealed_after_them(self):
        trainer = make_trainer(
            ("R",), protocol="explore_exploit", exploration="random", label_explored=True
        )
        trainer.pretrain()
        trainer.collect()
        T = trainer.env_class.horizon
        for task_id in trainer.tasks.task_ids.tolist():
            stream = trainer.replay.transitions(task_id)[T:]
            explored, exploited = stream[:T], stream[T:]
            z = exploited[keys.LATENT_SAMPLE][0]
            assert not bool((z == 0).all())
            torch.testing.assert_close(explored[keys.LATENT_SAMPLE], z.expand(T, -1))
            torch.testing.assert_close(explored[keys.NEXT, keys.LATENT_SAMPLE], z.expand(T, -1))

    def test_random_exploration_with_task_labels_still_collects_under_the_protocol(
        self, monkeypatch
    ):
        trainer = make_trainer(
            ("R",), protocol="explore_exploit", exploration="random", real_latent="task"
        )
        trainer.pretrain()
        T, N = trainer.env_class.horizon, len(trainer.tasks)
        revealed = {}
        original = type(trainer).explore

        def spy(self):
            revealed["z"] = original(self)
            return revealed["z"]

        monkeypatch.setattr(type(trainer), "explore", spy)
        trainer.collect()
        assert trainer.real_frames == 3 * N * T  # pretraining's, the exploration, the policy's
        for row, task_id in enumerate(trainer.tasks.task_ids.tolist()):
            exploited = trainer.replay.transitions(task_id)[2 * T :]
            held = exploited[keys.LATENT_SAMPLE]
            torch.testing.assert_close(held, revealed["z"][row].expand_as(held))
        # The updates read the task's z of the label encoder now, not the z acted on.
        seen = TestPolicyUpdate._spy_on_loss(trainer, monkeypatch)
        trainer.prepare_policy_data()
        trainer.policy_update()
        batch = seen["batch"]
        loc, _ = trainer._posteriors
        rows = trainer._row_of[batch[keys.TASK_ID]]
        torch.testing.assert_close(batch[keys.LATENT_SAMPLE], loc.mean(1)[rows])

    @pytest.mark.parametrize(
        ("protocol", "exploration", "extra"),
        [
            ("online", "policy", 0),
            ("explore_exploit", "policy", 0),
            ("explore_exploit", "random", 1),
        ],
    )
    def test_the_replay_keeps_every_real_episode_of_a_run(self, protocol, exploration, extra):
        episodes = 2 if exploration == "policy" and protocol == "explore_exploit" else 1
        trainer = make_trainer(
            ("R",),
            protocol=protocol,
            exploration=exploration,
            iterations=2,
            episodes_per_iteration=episodes,
            policy_updates_per_iteration=1,
        )
        trainer.pretrain()
        while trainer.iteration < trainer.config.iterations:
            trainer.train_iteration()
        T = trainer.env_class.horizon
        per_task = (trainer.config.initial_episodes + 2 * (episodes + extra)) * T
        assert trainer.real_frames == per_task * len(trainer.tasks)
        for task_id in trainer.tasks.task_ids.tolist():
            assert trainer.replay.num_transitions(task_id) == per_task  # none dropped
            # Only keys every source writes: any other would hold uninitialised memory.
            assert "is_init" not in trainer.replay.transitions(task_id).keys(True)

    def test_random_exploration_needs_one_policy_episode_only(self):
        config = MetaDreamerConfig(protocol="explore_exploit", exploration="random")
        assert config.episodes_per_iteration == 1


class TestOracle:
    def test_oracle_reads_the_normalised_true_factors(self):
        trainer = make_trainer(("R",), oracle=True)
        loc, scale = trainer.task_posteriors()
        expected = normalised_factors(trainer.tasks)
        torch.testing.assert_close(loc[:, 0], expected)
        assert expected.min() == -1
        assert expected.max() == 1
        assert bool((scale == 0).all())
        trainer.pretrain()
        assert trainer.encoder_decoder.iteration == 0  # no encoder to train
        trainer.train_iteration()
        assert trainer.evaluate(NAVIGATION2D.grid([2, 1])).returns.shape == (2, 2)

    def test_blind_twin_sees_zeros_everywhere(self):
        with pytest.raises(ValueError, match="oracle=True"):
            MetaDreamerConfig(blind=True)
        trainer = make_trainer(("R",), oracle=True, blind=True)
        loc, _ = trainer.task_posteriors()
        assert loc.shape[-1] == NAVIGATION2D.num_factors
        assert bool((loc == 0).all())
        trainer.pretrain()
        trainer.train_iteration()
        # Collection stored zeros as every transition's latent.
        stored = trainer.replay.sample_context(4, trainer.tasks.task_ids.tolist())
        assert bool((stored.get(keys.LATENT_SAMPLE) == 0).all())
        # Meta-test: the same zeros for two different goals.
        result = trainer.evaluate(NAVIGATION2D.grid([2, 1]))
        assert bool((result.latents == 0).all())

    def test_the_oracle_has_no_decoder_to_measure_between_tasks(self):
        assert make_trainer(("R",), oracle=True).between_task_error() == {}


def test_a_trainer_measures_its_decoder_between_its_tasks():
    trainer = make_trainer()
    trainer.pretrain()
    errors = trainer.between_task_error(seed=0)
    assert len(errors) == 10  # reward and next state: 4 latents on random states, the policy's
    assert all(torch.isfinite(torch.tensor(value)) for value in errors.values())
    assert errors == trainer.between_task_error(seed=0)  # a function of the seed
    # Three pretraining steps leave the reward model far from the -distance rewards.
    assert errors["between_reward_error_interpolated"] > 0.1


def test_no_interpolation_yet_falls_back_to_the_mean_latent():
    trainer = make_trainer(("R", "I"), interpolation_tolerance=1e6)  # every task one instance
    loc = torch.randn(4, 2, TINY_MODEL.latent_dim)
    with pytest.warns(RuntimeWarning, match="Eq. 2 gave no imaginary task"):
        latents = trainer.imaginary_latents(loc, torch.ones_like(loc))
    torch.testing.assert_close(latents, loc.mean((0, 1)).expand(3, -1))


def test_train_iteration_needs_pretraining():
    with pytest.raises(RuntimeError, match="pretrain"):
        make_trainer().train_iteration()


def test_first_random_episodes_ignore_the_familys_exploration_weights():
    # They are the policy's first data: v0's skewed context exploration would starve it of
    # lane changes. Explore-exploit's exploring episodes keep the family's weights.
    config = MetaDreamerConfig.from_dict(
        {**TINY_LOOP, "protocol": "explore_exploit", "exploration": "random"}
    )
    tasks = HIGHWAY_MERGE_V0.sample_uniform(2, seed=0)
    trainer = MetaDreamerTrainer(tasks, config, TINY_MODEL, seed=0)
    assert trainer.env_class.exploration_action_weights is not None
    trainer.pretrain()
    T = trainer.env_class.horizon
    uniform = collect_transitions(tasks, seed=0, family_action_weights=False)
    for row, task_id in enumerate(tasks.task_ids.tolist()):
        stored = trainer.replay.transitions(task_id)[:T]
        torch.testing.assert_close(stored[keys.ACTION], uniform[row][keys.ACTION])
    seed = int(torch.randint(2**31, (1,), generator=copy.deepcopy(trainer.generator)))
    trainer.explore()
    weighted = collect_transitions(tasks, seed=seed)
    for row, task_id in enumerate(tasks.task_ids.tolist()):
        explored = trainer.replay.transitions(task_id)[T : 2 * T]
        torch.testing.assert_close(explored[keys.ACTION], weighted[row][keys.ACTION])


def test_real_workers_collect_each_task_on_its_latent():
    trainer = make_trainer(("R", "IR"), real_latent="task", real_workers=2)
    try:
        assert trainer.collector.real_workers == 2
        trainer.pretrain()
        N, T = 4, trainer.env_class.horizon
        metrics = trainer.train_iteration()
        assert torch.isfinite(torch.tensor(list(metrics.values()))).all()
        assert trainer.real_frames == 2 * N * T
        acted = trainer.collector.real_latents  # the iteration's z of each task
        for row, task_id in enumerate(trainer.tasks.task_ids.tolist()):
            collected = trainer.replay.transitions(task_id)[T:]
            assert len(collected) == T
            want = acted[row].expand(T, -1)
            torch.testing.assert_close(collected[keys.LATENT_SAMPLE], want)
            torch.testing.assert_close(collected[(keys.NEXT, *keys.LATENT_SAMPLE)], want)
            torch.testing.assert_close(collected[keys.TASK_ID], torch.full((T,), task_id))
    finally:
        trainer.close()


def test_real_workers_act_on_the_online_posterior_of_the_label_encoder():
    trainer = make_trainer(("R",), real_workers=2)  # real_latent="online"
    try:
        provider = trainer.collector.real_latent_provider
        assert isinstance(provider, PolicyPosterior)
        assert provider.encoder is trainer.label_encoder  # its weights reach the workers
        trainer.pretrain()
        metrics = trainer.train_iteration()
        assert torch.isfinite(torch.tensor(list(metrics.values()))).all()
        assert int(provider.task_round) == 1  # every iteration's round forgets the contexts
        assert trainer.real_frames == 2 * len(trainer.tasks) * trainer.env_class.horizon
    finally:
        trainer.close()


def test_discrete_actions_use_discrete_sac():
    trainer = make_trainer(("R", "I"), family=CARTPOLE)
    assert type(trainer.objective.loss).__name__ == "DiscreteSACLoss"
    trainer.pretrain()
    metrics = trainer.train_iteration()
    assert torch.isfinite(torch.tensor(list(metrics.values()))).all()
    result = trainer.evaluate(CARTPOLE.grid([2, 1]))
    assert result.returns.shape == (2, 2)


@pytest.mark.parametrize("concurrent", [True, False], ids=["concurrent", "sequential"])
@pytest.mark.parametrize("sources", [("R",), ("R", "IR", "I")], ids=["R", "R+IR+I"])
def test_resume_from_state_dict_is_exact(sources, concurrent):
    """Also with the encoder steps on a second thread: their draws are their own."""
    reference = make_trainer(sources, concurrent_updates=concurrent)
    reference.pretrain()
    reference.train_iteration()
    state = copy.deepcopy(reference.state_dict())  # a state holds live tensors, as torch's do
    rng = torch.get_rng_state()
    reference.train_iteration()

    # Other init: everything must come from the state.
    resumed = make_trainer(sources, seed=1, concurrent_updates=concurrent)
    resumed.load_state_dict(state)
    torch.set_rng_state(rng)
    assert resumed.iteration == 1
    assert resumed.real_frames == state["real_frames"]
    resumed.train_iteration()
    for p, q in zip(resumed.actor.parameters(), reference.actor.parameters(), strict=True):
        assert torch.equal(p, q)
    for p, q in zip(
        resumed.encoder_decoder.loss.parameters(),
        reference.encoder_decoder.loss.parameters(),
        strict=True,
    ):
        assert torch.equal(p, q)


@pytest.mark.parametrize("concurrent", [True, False])
def test_encoder_steps_run_beside_the_updates_when_concurrent(concurrent, monkeypatch):
    trainer = make_trainer(("R", "I"), concurrent_updates=concurrent)
    trainer.pretrain()
    seen = {}
    train, update = trainer.encoder_decoder.train, trainer.policy_update

    def spy_train(*args, **kwargs):
        seen["encoder"] = threading.current_thread().name
        return train(*args, **kwargs)

    def spy_update():
        seen["updates"] = threading.current_thread().name
        return update()

    monkeypatch.setattr(trainer.encoder_decoder, "train", spy_train)
    monkeypatch.setattr(trainer, "policy_update", spy_update)
    metrics = trainer.train_iteration()
    assert seen["updates"] == threading.current_thread().name
    assert (seen["encoder"] != seen["updates"]) == concurrent
    assert trainer.encoder_decoder.iteration == 3 + 2  # pretraining's steps, the iteration's
    assert "encoder_loss" in metrics.keys()  # noqa: SIM118 (a TensorDict)
    # The iteration's own profile: each phase, and collection by source.
    phases = ("collect", "labels", "updates", "encoder", "iteration", "R", "I")
    seconds = {name: float(metrics[f"seconds_{name}"]) for name in phases}
    assert all(value > 0 for value in seconds.values())
    assert seconds["iteration"] >= seconds["collect"] + seconds["labels"] + seconds["updates"]
    assert seconds["collect"] >= seconds["R"] + seconds["I"]


def test_load_state_dict_refuses_other_configs_and_families():
    state = make_trainer(("R",)).state_dict()
    with pytest.raises(ValueError, match="config"):
        make_trainer(("R", "I")).load_state_dict(state)
    with pytest.raises(ValueError, match="family"):
        make_trainer(("R",), family=CARTPOLE).load_state_dict(state)
    with pytest.raises(ValueError, match="lacks"):
        make_trainer(("R",)).load_state_dict({"config": state["config"]})
