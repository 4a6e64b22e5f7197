"""Highway-Merging's vehicle decoder: patterns a-d, their switches, errors and a fitting run."""

from __future__ import annotations

import itertools
from typing import ClassVar

import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.families.highway_merge import HIGHWAY_MERGE_V0, HighwayMergeV0Env, layout
from metadreamer_rl.families.highway_merge.decoder import (
    MAX_ACCELERATION,
    VehicleKinematicsTransition,
    VehiclePatterns,
)
from metadreamer_rl.modules import make_decoder
from metadreamer_rl.modules.decoders import MLPTransition, RewardModel

NAMES = ("partition", "acceleration_outputs", "bounded", "kinematics")
ALL_COMBOS = [
    dict(zip(NAMES, flags, strict=True)) for flags in itertools.product((True, False), repeat=4)
]
VALID = [
    c for c in ALL_COMBOS if c["acceleration_outputs"] or not (c["bounded"] or c["kinematics"])
]
INVALID = [c for c in ALL_COMBOS if c not in VALID]
ALL_OFF = VehiclePatterns(
    partition=False, acceleration_outputs=False, bounded=False, kinematics=False
)
SLOT = {name: i for i, name in enumerate(layout.VEHICLE_SLOTS)}
# The model's output goes through `normalise` and back, which offsets values by up to 300 m (the
# dy range's width): a float32 round trip then errs by a few ulps at 300.
ROUND_TRIP_ATOL = 4 * 300 * torch.finfo(torch.float32).eps  # 1.4e-4 m


def _assert_physically_close(got: torch.Tensor, expected: torch.Tensor) -> None:
    torch.testing.assert_close(got, expected, atol=ROUND_TRIP_ATOL, rtol=0)


def _combo_id(combo: dict[str, bool]) -> str:
    return "-".join(name for name in NAMES if combo[name]) or "none"


def _inputs(batch: tuple[int, ...], Z: int = 3, seed: int = 0):
    """Normalised observation, one-hot action and latent ``[*batch, *]``."""
    g = torch.Generator().manual_seed(seed)
    observation = 1.8 * torch.rand(*batch, 20, generator=g) - 0.9
    action = torch.nn.functional.one_hot(torch.randint(5, batch, generator=g), 5)
    return observation, action, 2 * torch.randn(*batch, Z, generator=g)


def _model(patterns: VehiclePatterns | None = None, Z: int = 3, seed: int = 0, **kwargs):
    torch.manual_seed(seed)
    return VehicleKinematicsTransition(Z, hidden_dim=16, patterns=patterns, **kwargs)


class TestVehicleDecoder:
    @pytest.mark.parametrize("combo", VALID, ids=_combo_id)
    @pytest.mark.parametrize("batch", [(7,), (3, 4)], ids=str)
    def test_shapes(self, combo, batch):
        model = _model(VehiclePatterns(**combo))
        observation, action, latent = _inputs(batch)
        next_obs = model(observation, action, latent)
        assert next_obs.shape == (*batch, 20)
        assert torch.isfinite(next_obs).all()
        if combo["acceleration_outputs"]:
            assert model.accelerations(observation, action, latent).shape == (*batch, 5, 2)
        else:
            with pytest.raises(ValueError, match="no acceleration outputs"):
                model.accelerations(observation, action, latent)

    @pytest.mark.parametrize("combo", INVALID, ids=_combo_id)
    def test_inconsistent_patterns_raise(self, combo):
        with pytest.raises(ValueError, match="acceleration_outputs=False"):
            VehiclePatterns(**combo)

    def test_non_bool_pattern_raises(self):
        with pytest.raises(TypeError, match="partition must be a bool"):
            VehiclePatterns(partition=1)

    @pytest.mark.parametrize("batch", [(64,), (4, 8)], ids=str)
    def test_kinematic_law_holds_for_predicted_accelerations(self, batch):
        model = _model()
        observation, action, latent = _inputs(batch)
        acceleration = model.accelerations(observation, action, latent)  # [..., 5, 2] m/s^2
        next_obs = model(observation, action, latent)
        _assert_physically_close(
            layout.denormalise(next_obs), _hand_kinematics(observation, acceleration)
        )
        # The latent matters.
        other = model.accelerations(observation, action, latent + 1)
        assert not torch.allclose(other, acceleration)

    def test_constant_acceleration_position_update(self):
        euler, exact = _model(), _model(position_update="constant_acceleration")  # same weights
        observation, action, latent = _inputs((64,))
        acceleration = exact.accelerations(observation, action, latent)
        relative = torch.cat(
            [acceleration[:, :1], acceleration[:, 1:] - acceleration[:, :1]], dim=1
        )  # [64, 5, 2]
        half = relative * layout.DT**2 / 2
        half[:, 0, 1] = -half[:, 0, 1]  # the ego's y counts down to the merge end
        expected = _hand_kinematics(observation, acceleration).unflatten(-1, (5, 4))
        expected[..., :2] += half
        got = layout.denormalise(exact(observation, action, latent)).unflatten(-1, (5, 4))
        _assert_physically_close(got, expected)
        # Velocities are the same law in both.
        torch.testing.assert_close(
            got[..., 2:],
            layout.denormalise(euler(observation, action, latent)).unflatten(-1, (5, 4))[..., 2:],
        )
        with pytest.raises(ValueError, match="position_update must be 'euler' or"):
            _model(position_update="rk4")

    @pytest.mark.parametrize("isolate_ego", [False, True])
    def test_isolated_ego_learns_from_its_own_slot_only(self, isolate_ego):
        model = _model(isolate_ego=isolate_ego)
        observation, action, latent = _inputs((32,))
        next_obs = model(observation, action, latent)
        ego_params = list(model.ego_net.parameters())
        # An error on the other vehicles' slots reaches the ego's network only without
        # isolation (their relative motion and the rear vehicle's input both use a_ego) ...
        others = next_obs[..., 4:].square().sum()
        grads = torch.autograd.grad(others, ego_params, retain_graph=True, allow_unused=True)
        reached = any(g is not None and bool(g.abs().sum() > 0) for g in grads)
        assert reached is not isolate_ego
        # ... while the ego's own slot trains it either way, and the prediction is the same.
        grads = torch.autograd.grad(next_obs[..., :4].square().sum(), ego_params)
        assert all(bool(g.abs().sum() > 0) for g in grads)
        twin = _model(isolate_ego=not isolate_ego)
        torch.testing.assert_close(twin(observation, action, latent), next_obs)

    @pytest.mark.parametrize("partition", [True, False])
    def test_accelerations_bounded_for_huge_inputs(self, partition):
        model = _model(VehiclePatterns(partition=partition))
        observation, action, latent = _inputs((256,))
        acceleration = model.accelerations(1e6 * observation, action, 1e6 * latent)
        assert torch.isfinite(acceleration).all()
        assert acceleration.abs().max() <= MAX_ACCELERATION
        # Without pattern (c) the same inputs leave the range.
        unbounded = _model(VehiclePatterns(partition=partition, bounded=False))
        assert unbounded.accelerations(1e6 * observation, action, 1e6 * latent).abs().max() > 10

    @staticmethod
    def _input_gradient(model, vehicle: str) -> torch.Tensor:
        """|d acceleration(vehicle) / d observation| summed over the batch, per slot ``[5, 4]``."""
        observation, action, latent = _inputs((32,))
        observation.requires_grad_(True)
        model.accelerations(observation, action, latent)[..., SLOT[vehicle], :].sum().backward()
        return observation.grad.abs().sum(0).unflatten(-1, (5, 4))

    # Slots each vehicle's network reads with pattern (a): its own, its leader's and the ego's.
    READS: ClassVar[dict[str, set[str]]] = {
        "ego": {"ego"},
        "front1": {"front1", "front2", "ego"},
        "front2": {"front2", "ego"},
        "rear1": {"rear1", "front1", "ego"},
        "rear2": {"rear2", "rear1", "ego"},
    }

    @pytest.mark.parametrize("vehicle", list(READS))
    def test_partition_reads_only_the_claimed_slots(self, vehicle):
        gradient = self._input_gradient(_model(), vehicle)
        for slot, i in SLOT.items():
            if slot in self.READS[vehicle]:
                assert (gradient[i] > 0).all(), slot
            else:
                assert torch.equal(gradient[i], torch.zeros(4)), slot

    def test_ego_acceleration_reads_action_and_latent(self):
        model = _model()
        observation, action, latent = _inputs((32,))
        action = action.float().requires_grad_(True)
        latent.requires_grad_(True)
        model.accelerations(observation, action, latent)[..., 0, :].sum().backward()
        assert action.grad.abs().sum() > 0
        assert latent.grad.abs().sum() > 0

    def test_partition_off_reads_the_whole_state(self):
        gradient = self._input_gradient(_model(VehiclePatterns(partition=False)), "ego")
        assert (gradient > 0).all()

    def test_partition_switch_structure(self):
        on, off = _model(), _model(VehiclePatterns(partition=False))
        assert {"ego_net", "vehicle_net"} <= {n for n, _ in on.named_children()}
        assert not hasattr(on, "net")
        assert hasattr(off, "net")
        assert not hasattr(off, "ego_net")
        assert not hasattr(off, "vehicle_net")

    def test_bounded_switch_is_the_tanh(self):
        observation, action, latent = _inputs((16,))
        bounded = _model(VehiclePatterns(partition=False))
        raw = _model(VehiclePatterns(partition=False, bounded=False))  # same seed, same weights
        head = raw.net(observation, action.float(), latent).unflatten(-1, (5, 2))
        torch.testing.assert_close(raw.accelerations(observation, action, latent), head)
        torch.testing.assert_close(
            bounded.accelerations(observation, action, latent), MAX_ACCELERATION * torch.tanh(head)
        )

    def test_kinematics_off_is_a_learned_map_of_state_and_accelerations(self):
        model = _model(VehiclePatterns(kinematics=False))
        observation, action, latent = _inputs((16,))
        acceleration = model.accelerations(observation, action, latent)
        features = torch.cat([observation, acceleration.flatten(-2)], -1)
        torch.testing.assert_close(
            model(observation, action, latent), observation + model.integrator(features)
        )
        assert not torch.allclose(
            model(observation, action, latent), model.integrate(observation, acceleration)
        )
        assert not hasattr(_model(), "integrator")

    def test_all_off_predicts_the_state_change_like_mlp_transition(self):
        model = _model(ALL_OFF)
        observation, action, latent = _inputs((16,))
        residual = model.net(observation, action.float(), latent)
        torch.testing.assert_close(model(observation, action, latent), observation + residual)
        assert sum(p.numel() for p in model.parameters()) == sum(
            p.numel() for p in MLPTransition(20, 5, 3, hidden_dim=16).parameters()
        )

    def test_partition_without_accelerations_predicts_slot_changes(self):
        model = _model(VehiclePatterns(acceleration_outputs=False, bounded=False, kinematics=False))
        observation, action, latent = _inputs((16,))
        change = model(observation, action, latent) - observation
        ego_change = model.ego_net(observation[..., :4], action.float(), latent)
        torch.testing.assert_close(change[..., :4], ego_change)
        # The ego's change still reads only the ego slot.
        moved = observation.clone()
        moved[..., 4:] = -moved[..., 4:]
        torch.testing.assert_close((model(moved, action, latent) - moved)[..., :4], ego_change)

    @pytest.mark.parametrize(
        ("which", "shape", "match"),
        [
            ("observation", (8, 19), r"observation must be \[\.\.\., 20\], got \(8, 19\)"),
            ("action", (8, 4), r"action must be \[\.\.\., 5\], got \(8, 4\)"),
            ("latent", (8, 2), r"latent must be \[\.\.\., 3\], got \(8, 2\)"),
            ("latent", (4, 3), r"latent batch dims \(4,\) differ from the observation's \(8,\)"),
            ("action", (), r"action must be a tensor \[\.\.\., 5\], got \(\)"),
        ],
    )
    def test_bad_widths_raise(self, which, shape, match):
        model = _model()
        inputs = dict(zip(("observation", "action", "latent"), _inputs((8,)), strict=True))
        inputs[which] = torch.zeros(shape)
        with pytest.raises(ValueError, match=match):
            model(**inputs)
        with pytest.raises(ValueError, match=match):
            model.accelerations(**inputs)

    @pytest.mark.parametrize("which", ["observation", "action", "latent"])
    @pytest.mark.parametrize("bad", [float("nan"), float("inf")])
    def test_non_finite_input_raises(self, which, bad):
        inputs = dict(zip(("observation", "action", "latent"), _inputs((8,)), strict=True))
        inputs[which] = inputs[which].float().clone()
        inputs[which][3, 1] = bad
        with pytest.raises(ValueError, match=f"{which} contains non-finite values"):
            _model()(**inputs)

    def test_integer_observation_raises(self):
        observation, action, latent = _inputs((8,))
        with pytest.raises(ValueError, match="observation must be floating point"):
            _model()(observation.long(), action, latent)

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"latent_dim": 0}, "latent_dim must be a positive int, got 0"),
            ({"latent_dim": 2.5}, "latent_dim must be a positive int, got 2.5"),
            ({"latent_dim": 2, "hidden_dim": -1}, "hidden_dim must be a positive int, got -1"),
        ],
    )
    def test_bad_constructor_arguments_raise(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            VehicleKinematicsTransition(**kwargs)


@pytest.mark.parametrize("physics", [True, False])
def test_make_decoder_builds_the_vehicle_decoder_for_highway_merge(physics):
    env = HighwayMergeV0Env(HIGHWAY_MERGE_V0.sample_uniform(3, seed=0), seed=0)
    torch.manual_seed(0)
    rollout = env.rollout(4, break_when_any_done=False)  # one-hot int64 actions
    observation, action = rollout[keys.OBSERVATION], rollout[keys.ACTION]
    latent = torch.randn(3, 4, 4)
    torch.manual_seed(0)
    decoder = make_decoder(HighwayMergeV0Env, latent_dim=4, physics=physics, hidden_dim=16)
    assert isinstance(decoder.reward, RewardModel)
    next_obs, reward = decoder(observation, action, latent)
    assert next_obs.shape == (3, 4, 20)
    assert reward.shape == (3, 4, 1)
    assert torch.isfinite(next_obs).all()
    if physics:
        transition = decoder.transition
        assert isinstance(transition, VehicleKinematicsTransition)
        assert transition.patterns == VehiclePatterns()
        assert transition.position_update == "constant_acceleration"  # see transition_model
        assert transition.isolate_ego
        # The prediction is the kinematic step of the predicted accelerations.
        acceleration = transition.accelerations(observation, action, latent)
        _assert_physically_close(
            layout.denormalise(next_obs), _hand_kinematics(observation, acceleration, half=0.5)
        )
    else:
        assert type(decoder.transition) is MLPTransition


class TestFitsAKnownAccelerationLaw:
    """Highway-Merging-v0's interaction, ``a_rear = p * a_ego`` with ``p`` in the latent, fits."""

    STEPS = 500

    # Physical states drawn like random-action rollouts of the env (their 1-99 % quantiles):
    # ego lateral position, distance to the merge end, lateral and longitudinal speed; then each
    # other vehicle's dx, dy, dvx, dvy. Drawn in physical units, not uniformly over the
    # normalised range: that would give lane changes at 8 m/s, relative speeds of 16 m/s (the
    # follow law below saturated) and tie the data to the layout's ranges.
    LOW = torch.tensor([4.0, 0.0, -2.2, 15.0] + [-4.0, -100.0, -2.2, -8.0] * 4)
    HIGH = torch.tensor([8.0, 140.0, 2.2, 35.0] + [0.0, 100.0, 2.2, 8.0] * 4)

    @classmethod
    def _data(cls, n: int, seed: int):
        """Transitions of a known law; the latent is ``(p, noise)``."""
        g = torch.Generator().manual_seed(seed)
        raw = cls.LOW + (cls.HIGH - cls.LOW) * torch.rand(n, 20, generator=g)
        observation = layout.normalise(raw)
        choice = torch.randint(5, (n,), generator=g)
        action = torch.nn.functional.one_hot(choice, 5)
        p = 2 * torch.rand(n, generator=g) - 1
        latent = torch.stack([p, torch.randn(n, generator=g)], -1)
        speed = raw[..., 3::4]  # vy of every slot [n, 5]
        acceleration = torch.zeros(n, 5, 2)
        acceleration[:, 0, 0] = (choice == 2).float() - (choice == 1).float()
        acceleration[:, 0, 1] = layout.ACTION_ACCELERATION * (
            (choice == 3).float() - (choice == 4).float()
        )
        acceleration[:, SLOT["rear1"], 1] = p * acceleration[:, 0, 1]
        # front1 and rear2 close half their speed gap to their leader each second, within
        # the physical range of accelerations.
        follow = 0.5 * (speed[:, [2, 3]] - speed[:, [1, 4]])
        acceleration[:, [SLOT["front1"], SLOT["rear2"]], 1] = follow.clamp(-3.0, 3.0)
        next_observation = layout.normalise(_hand_kinematics(observation, acceleration))
        return observation, action, latent, next_observation, acceleration

    def _fit(self, patterns: VehiclePatterns) -> tuple[float, float, VehicleKinematicsTransition]:
        """Held-out error before and after ``STEPS`` Adam steps, and the model."""
        torch.manual_seed(0)
        model = VehicleKinematicsTransition(2, hidden_dim=32, patterns=patterns)
        optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
        observation, action, latent, target, _ = self._data(512, seed=0)
        test = self._data(2048, seed=1)

        def error(data) -> torch.Tensor:
            return (model(*data[:3]) - data[3]).square().sum(-1).mean()

        with torch.no_grad():
            before = error(test).item()
        for _ in range(self.STEPS):
            loss = error((observation, action, latent, target))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        with torch.no_grad():
            return before, error(test).item(), model

    def test_physics_informed_fits_and_beats_the_plain_network(self):
        before, after, model = self._fit(VehiclePatterns())
        _, plain_after, _ = self._fit(ALL_OFF)
        # Measured over torch seeds 0-5: reduction 228-471x, plain network 11.6-13.3x worse.
        assert after < before / 50
        assert after < plain_after / 10
        # The rear vehicle's learned acceleration follows p * a_ego (the paper's figure).
        observation, action, latent, _, truth = self._data(2048, seed=2)
        with torch.no_grad():
            rear = model.accelerations(observation, action, latent)[:, SLOT["rear1"], 1]
        correlation = torch.corrcoef(torch.stack([rear, truth[:, SLOT["rear1"], 1]]))[0, 1]
        # The rear slot shows only a_rear - a_ego; the absolute value also rests on the ego's own
        # speed, whose 50 m/s range makes its change small in normalised units.
        assert correlation > 0.95  # measured 0.958-0.979 over seeds 0-5


def _hand_kinematics(
    observation: torch.Tensor, acceleration: torch.Tensor, *, half: float = 0.0
) -> torch.Tensor:
    """The kinematic step written out per field: the physical next state ``[..., 20]``.

    ``half`` = 0 is the Euler law ``p + v dt``; 0.5 adds ``a dt^2 / 2`` (constant acceleration).
    """
    now = layout.denormalise(observation)
    new = now.clone()
    dt = layout.DT
    ego = acceleration[..., 0, :]
    new[..., 0] = now[..., 0] + now[..., 2] * dt + half * ego[..., 0] * dt**2
    # distance left to the merge end
    new[..., 1] = now[..., 1] - now[..., 3] * dt - half * ego[..., 1] * dt**2
    new[..., 2:4] = now[..., 2:4] + ego * dt
    for slot in range(1, 5):
        c = 4 * slot
        relative = acceleration[..., slot, :] - ego
        new[..., c : c + 2] = now[..., c : c + 2] + now[..., c + 2 : c + 4] * dt
        new[..., c : c + 2] += half * relative * dt**2
        new[..., c + 2 : c + 4] = now[..., c + 2 : c + 4] + relative * dt
    return new
