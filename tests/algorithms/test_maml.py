"""MAML-RL: the inner step against hand-computed REINFORCE, second-order terms, TRPO, resume."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from metadreamer_rl.algorithms import MAMLConfig, MAMLTrainer
from metadreamer_rl.algorithms.maml import (
    CategoricalMLPPolicy,
    GaussianMLPPolicy,
    Trajectories,
    adapt,
    conjugate_gradient,
    discounted_returns,
    fit_linear_baseline,
    trpo_step,
)
from metadreamer_rl.evaluation.adaptation import AdaptationResult
from metadreamer_rl.families.cartpole import CARTPOLE
from metadreamer_rl.families.navigation2d import NAVIGATION2D

TINY = {"meta_batch_size": 2, "trajectories_per_task": 3, "hidden_dim": 8, "iterations": 2}


def tiny_trainer(family=NAVIGATION2D, seed=0, **overrides) -> MAMLTrainer:
    return MAMLTrainer(family.grid([2, 2]), MAMLConfig(**{**TINY, **overrides}), seed=seed)


def hand_built_batch(action: torch.Tensor) -> tuple[Trajectories, torch.Tensor]:
    """Two tasks, three trajectories of two steps each; task 0's third one ends after a step."""
    generator = torch.Generator().manual_seed(3)
    observation = torch.randn(2, 3, 2, 2, generator=generator)
    mask = torch.ones(2, 3, 2, dtype=torch.bool)
    mask[0, 2, 1] = False
    reward = torch.zeros(2, 3, 2)
    advantage = torch.randn(2, 6, generator=generator) * mask.reshape(2, 6)
    return Trajectories(observation, action, reward, mask), advantage


class TestInnerStep:
    LR = 0.1

    def test_gaussian_step_equals_hand_computed_reinforce(self):
        policy = GaussianMLPPolicy(2, 2, num_layers=0, init_log_std=-0.3)
        action = torch.randn(2, 3, 2, 2, generator=torch.Generator().manual_seed(4))
        batch, advantage = hand_built_batch(action)
        params = dict(policy.named_parameters())
        adapted = adapt(policy, params, batch, advantage, lr=self.LR)

        W, b, log_std = (
            params[k].detach().numpy() for k in ("mean.0.weight", "mean.0.bias", "log_std")
        )
        sigma2 = np.exp(2 * log_std)
        obs, act = batch.observation.numpy(), action.numpy()
        mask, adv = batch.mask.reshape(2, 6).numpy(), advantage.numpy()
        for task in range(2):
            gW, gb, gs, n = np.zeros_like(W), np.zeros_like(b), np.zeros_like(log_std), 0
            for step in range(6):
                if not mask[task, step]:
                    continue
                s, a = obs[task].reshape(6, 2)[step], act[task].reshape(6, 2)[step]
                # Closed-form gradients of log N(a; W s + b, sigma^2).
                d = (a - (W @ s + b)) / sigma2
                A = adv[task, step]
                gW -= A * np.outer(d, s)
                gb -= A * d
                gs -= A * ((a - (W @ s + b)) ** 2 / sigma2 - 1)
                n += 1
            expected = {
                "mean.0.weight": W - self.LR * gW / n,
                "mean.0.bias": b - self.LR * gb / n,
                "log_std": log_std - self.LR * gs / n,
            }
            for name, value in expected.items():
                np.testing.assert_allclose(
                    adapted[name][task].detach().numpy(), value, rtol=1e-5, atol=1e-6
                )

    def test_categorical_step_equals_hand_computed_reinforce(self):
        policy = CategoricalMLPPolicy(2, 3, num_layers=0)
        action = torch.randint(3, (2, 3, 2), generator=torch.Generator().manual_seed(5))
        batch, advantage = hand_built_batch(action)
        params = dict(policy.named_parameters())
        adapted = adapt(policy, params, batch, advantage, lr=self.LR)

        W, b = (params[k].detach().numpy() for k in ("logits.0.weight", "logits.0.bias"))
        obs, act = batch.observation.numpy(), action.numpy()
        mask, adv = batch.mask.reshape(2, 6).numpy(), advantage.numpy()
        for task in range(2):
            gW, gb, n = np.zeros_like(W), np.zeros_like(b), 0
            for step in range(6):
                if not mask[task, step]:
                    continue
                s, a = obs[task].reshape(6, 2)[step], act[task].reshape(6)[step]
                logits = W @ s + b
                p = np.exp(logits - logits.max())
                p /= p.sum()
                d = np.eye(3)[a] - p  # d log softmax(logits)[a] / d logits
                gW -= adv[task, step] * np.outer(d, s)
                gb -= adv[task, step] * d
                n += 1
            np.testing.assert_allclose(
                adapted["logits.0.weight"][task].detach().numpy(),
                W - self.LR * gW / n,
                rtol=1e-5,
                atol=1e-6,
            )
            np.testing.assert_allclose(
                adapted["logits.0.bias"][task].detach().numpy(),
                b - self.LR * gb / n,
                rtol=1e-5,
                atol=1e-6,
            )


def double_objective(first_order: bool, num_layers: int = 0):
    """A (by default linear-Gaussian) MAML objective in float64, from Navigation-2D episodes."""
    trainer = tiny_trainer(num_layers=num_layers, hidden_dim=4, init_log_std=-0.5)
    index = torch.tensor([0, 3])
    pre, pre_advantage, _, post = trainer.adapt_and_collect(trainer.tasks, index, trainer.generator)
    trainer.policy.double()
    with torch.no_grad():
        for p in trainer.policy.parameters():  # a policy whose inner step matters
            p.add_(0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(0)))

    def as_double(batch: Trajectories) -> Trajectories:
        return Trajectories(
            batch.observation.double(), batch.action.double(), batch.reward.double(), batch.mask
        )

    pre, post = as_double(pre), as_double(post)
    objective = trainer.outer_objective(pre, pre_advantage.double(), post, first_order=first_order)
    params = {k: v.detach().clone() for k, v in trainer.params().items()}
    return objective, params


def gradient(loss_fn, params):
    leaves = {k: v.clone().requires_grad_() for k, v in params.items()}
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss_fn(leaves), leaves.values())])


class TestOuterGradient:
    def test_second_order_gradient_matches_finite_differences(self):
        (loss_fn, _, _), params = double_objective(first_order=False)
        (loss_fo, _, _), _ = double_objective(first_order=True)
        full, first = gradient(loss_fn, params), gradient(loss_fo, params)
        direction = torch.randn(full.shape, generator=torch.Generator().manual_seed(1)).double()
        eps = 1e-5

        def shifted(sign: float) -> float:
            out, start = {}, 0
            for k, v in params.items():
                out[k] = v + sign * eps * direction[start : start + v.numel()].view_as(v)
                start += v.numel()
            return float(loss_fn(out))

        numeric = (shifted(1.0) - shifted(-1.0)) / (2 * eps)
        assert numeric == pytest.approx(float(full @ direction), rel=1e-6, abs=1e-9)
        # The first-order gradient misses the terms through grad L_i(theta): a clear difference.
        assert abs(float(first @ direction) - numeric) > 1e-3 * abs(numeric)
        assert (full - first).norm() > 1e-2 * full.norm()


class TestHessianVectorProduct:
    @pytest.mark.parametrize("first_order", [False, True])
    @pytest.mark.parametrize("num_layers", [0, 1])
    def test_structured_product_equals_double_backward_through_the_kl(
        self, first_order, num_layers
    ):
        (_, kl_fn, hvp), params = double_objective(first_order, num_layers)
        leaves = {k: v.clone().requires_grad_() for k, v in params.items()}
        kl_grad = torch.cat(
            [
                g.reshape(-1)
                for g in torch.autograd.grad(kl_fn(leaves), leaves.values(), create_graph=True)
            ]
        )
        generator = torch.Generator().manual_seed(2)
        for _ in range(2):
            v = torch.randn(kl_grad.shape, generator=generator).double()
            exact = torch.autograd.grad(kl_grad @ v, list(leaves.values()), retain_graph=True)
            exact = torch.cat([g.reshape(-1) for g in exact])
            torch.testing.assert_close(hvp(v), exact, rtol=1e-7, atol=1e-10)

    def test_second_order_terms_change_the_product(self):
        (_, _, full), params = double_objective(first_order=False)
        (_, _, first), _ = double_objective(first_order=True)
        v = torch.ones(sum(p.numel() for p in params.values()), dtype=torch.float64)
        assert (full(v) - first(v)).norm() > 1e-3 * full(v).norm()


class TestTRPO:
    def test_conjugate_gradient_solves_a_spd_system(self):
        generator = torch.Generator().manual_seed(0)
        B = torch.randn(6, 6, generator=generator, dtype=torch.float64)
        A = B @ B.T + 6 * torch.eye(6, dtype=torch.float64)
        b = torch.randn(6, generator=generator, dtype=torch.float64)
        x = conjugate_gradient(lambda v: A @ v, b, iterations=6)
        torch.testing.assert_close(x, torch.linalg.solve(A, b))

    @pytest.mark.parametrize("max_kl", [1e-3, 1e-2])
    def test_step_improves_the_surrogate_within_the_kl_bound(self, max_kl):
        (loss_fn, kl_fn, hvp), params = double_objective(first_order=False)
        new, info = trpo_step(params, loss_fn, kl_fn, max_kl=max_kl, hvp=hvp)
        assert info["backtracks"] >= 0, "the line search rejected every step"
        kl = float(kl_fn(new))
        assert 0 < kl <= max_kl
        assert kl == pytest.approx(info["kl"])
        assert float(loss_fn(new)) < float(loss_fn(params))
        assert any(not torch.equal(new[k], params[k]) for k in params)

    def test_rejected_step_leaves_the_parameters(self):
        (_, kl_fn, _), params = double_objective(first_order=False)
        # A surrogate that no step can improve on: the loss is minimised at theta already.
        flat = torch.cat([v.reshape(-1) for v in params.values()])

        def bowl(p):
            return (torch.cat([v.reshape(-1) for v in p.values()]) - flat).square().sum() - 1.0

        new, info = trpo_step(params, bowl, kl_fn, max_kl=1e-2, max_backtracks=3)
        assert info["backtracks"] == -1
        for k in params:
            assert torch.equal(new[k], params[k])


class TestBaselineAndReturns:
    def test_linear_baseline_equals_numpy_ridge_lstsq(self):
        generator = torch.Generator().manual_seed(0)
        features = torch.randn(2, 12, 5, generator=generator)
        targets = torch.randn(2, 12, generator=generator)
        mask = torch.rand(2, 12, generator=generator) > 0.3
        reg = 1e-2
        coef = fit_linear_baseline(features, targets, mask, reg)
        for task in range(2):
            X = features[task][mask[task]].double().numpy()
            y = targets[task][mask[task]].double().numpy()
            # Ridge regression as an ordinary least-squares problem on augmented data.
            X_aug = np.vstack([X, math.sqrt(reg) * np.eye(5)])
            y_aug = np.concatenate([y, np.zeros(5)])
            expected = np.linalg.lstsq(X_aug, y_aug, rcond=None)[0]
            np.testing.assert_allclose(coef[task].numpy(), expected, rtol=1e-8, atol=1e-10)

    def test_discounted_returns_stop_at_the_end_of_an_episode(self):
        reward = torch.tensor([[1.0, 2.0, 4.0, 8.0]])
        mask = torch.tensor([[True, True, True, False]])
        out = discounted_returns(reward, mask, 0.5)
        torch.testing.assert_close(out, torch.tensor([[1 + 1 + 1.0, 2 + 2.0, 4.0, 0.0]]))


class TestConfig:
    @pytest.mark.parametrize(
        ("field", "value"),
        [
            ("iterations", 0),
            ("meta_batch_size", -1),
            ("trajectories_per_task", 2.5),
            ("inner_lr", 0.0),
            ("inner_lr", float("nan")),
            ("gamma", 1.5),
            ("max_kl", -0.01),
            ("cg_iterations", True),
            ("backtrack_ratio", 1.0),
            ("num_layers", -1),
            ("cg_damping", -1.0),
            ("first_order", 1),
            ("hidden_dim", "100"),
        ],
    )
    def test_bad_values_are_named(self, field, value):
        with pytest.raises(ValueError, match=field):
            MAMLConfig(**{field: value})

    def test_unknown_field_is_named(self):
        with pytest.raises(ValueError, match="inner_steps"):
            MAMLConfig.from_dict({"inner_steps": 2})

    def test_trainer_rejects_a_non_taskset(self):
        with pytest.raises(TypeError, match="TaskSet"):
            MAMLTrainer(torch.zeros(4, 2))

    def test_evaluate_rejects_tasks_of_another_family(self):
        with pytest.raises(ValueError, match="cartpole"):
            tiny_trainer().evaluate(CARTPOLE.grid([2, 2]))


class TestTrainer:
    @pytest.mark.parametrize("family", [NAVIGATION2D, CARTPOLE], ids=lambda f: f.name)
    def test_one_iteration_runs_and_counts_every_collected_step(self, family):
        trainer = tiny_trainer(family)
        before = {k: v.detach().clone() for k, v in trainer.params().items()}
        metrics = trainer.train_iteration()
        assert isinstance(metrics, TensorDict)  # the trainer contract
        assert metrics.batch_size == ()
        assert all(math.isfinite(v) for v in metrics.values()), metrics
        c, horizon = trainer.config, trainer.env_class.horizon
        bound = 2 * c.meta_batch_size * c.trajectories_per_task * horizon
        assert trainer.real_frames == metrics["real_frames"]
        if family is NAVIGATION2D:
            assert trainer.real_frames == bound
        else:  # a random cart-pole policy drops the pole well before the horizon
            assert 0 < trainer.real_frames < bound
        assert metrics["trpo_kl"] <= c.max_kl
        changed = any(not torch.equal(v, before[k]) for k, v in trainer.params().items())
        assert changed == (metrics["trpo_backtracks"] >= 0)

    def test_cartpole_rollouts_mask_everything_after_done(self):
        trainer = tiny_trainer(CARTPOLE)
        index = torch.tensor([0, 1])
        batch = trainer.rollout(trainer.tasks, index, trainer._expanded(2), trainer.generator)
        mask = batch.mask.float()
        assert bool((mask[..., 1:] <= mask[..., :-1]).all()), "a row resumed after its done"
        lengths = batch.mask.sum(-1)
        assert bool((lengths < trainer.env_class.horizon).all())
        # No valid step starts from a state the family's rule calls terminal.
        terminal = trainer.env_class.is_terminal(batch.observation).squeeze(-1)
        assert not bool((terminal & batch.mask).any())
        assert batch.action.dtype == torch.int64
        assert batch.action.shape == mask.shape

    def test_continuous_actions_keep_the_unclipped_sample(self):
        trainer = tiny_trainer(init_log_std=1.0)
        batch = trainer.rollout(
            trainer.tasks, torch.tensor([0, 1]), trainer._expanded(2), trainer.generator
        )
        assert batch.action.abs().max() > 1.0  # sampled beyond the env's bounds, stored as drawn

    def test_meta_batch_larger_than_the_task_set_draws_with_replacement(self):
        trainer = tiny_trainer(meta_batch_size=6)
        index = trainer.sample_tasks()
        assert len(index) == 6
        assert int(index.max()) < 4
        assert math.isfinite(trainer.train_iteration()["post_update_return"])

    def test_evaluate_gives_pre_and_post_update_returns_without_touching_training(self):
        trainer = tiny_trainer()
        state = copy.deepcopy(trainer.state_dict())
        held_out = NAVIGATION2D.sample_uniform(3, seed=5)
        result = trainer.evaluate(held_out, seed=2)
        assert isinstance(result, AdaptationResult)
        assert result.returns.shape == (3, 2)
        assert torch.equal(result.task_ids, held_out.task_ids)
        assert result.first_episode_return == pytest.approx(float(result.returns[:, 0].mean()))
        again = trainer.evaluate(held_out, seed=2)
        assert torch.equal(result.returns, again.returns)
        assert torch.equal(trainer.generator.get_state(), state["generator"])
        assert trainer.real_frames == 0

    def test_resume_from_state_dict_is_bit_identical(self):
        trainer = tiny_trainer()
        trainer.train_iteration()
        state = copy.deepcopy(trainer.state_dict())
        expected = trainer.train_iteration()
        resumed = tiny_trainer(seed=7)  # another seed: everything must come from the state
        resumed.load_state_dict(state)
        got = resumed.train_iteration()
        expected.pop("seconds"), got.pop("seconds")
        assert (got == expected).all()
        for (name, a), (_, b) in zip(
            trainer.policy.state_dict().items(), resumed.policy.state_dict().items(), strict=True
        ):
            assert torch.equal(a, b), name

    def test_load_refuses_another_config_or_family(self):
        state = tiny_trainer().state_dict()
        with pytest.raises(ValueError, match="inner_lr"):
            tiny_trainer(inner_lr=0.5).load_state_dict(state)
        with pytest.raises(ValueError, match="lacks"):
            tiny_trainer().load_state_dict({"config": state["config"]})
        cartpole_state = tiny_trainer(CARTPOLE).state_dict()
        with pytest.raises(ValueError, match="family"):
            tiny_trainer().load_state_dict(cartpole_state)
