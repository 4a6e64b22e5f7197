"""Highway-Merging's physics-informed transition model (paper section 4.2, patterns a-d).

Each vehicle's acceleration is predicted by a network over that vehicle's part of the state,
bounded to the physical range and integrated by the kinematic law; every pattern has a switch
for the ablation.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

import torch
from torch import nn

# torchrl's MLP directly, not `metadreamer_rl.modules.decoders._mlp`: that module imports the
# family registry, which will import this family, so importing it from here would be a cycle.
from torchrl.modules import MLP

from metadreamer_rl.families.highway_merge.layout import (
    DT,
    FIELDS,
    FIELDS_PER_SLOT,
    NUM_ACTIONS,
    OBSERVATION_DIM,
    VEHICLE_SLOTS,
    denormalise,
    normalise,
)

__all__ = [
    "MAX_ACCELERATION",
    "POSITION_RATE_SIGN",
    "VehicleKinematicsTransition",
    "VehiclePatterns",
]

# The integration below reads a slot as (position x, y; velocity x, y).
if FIELDS != ("x", "y", "vx", "vy"):
    raise RuntimeError(f"the vehicle decoder expects slot fields (x, y, vx, vy), got {FIELDS}")

NUM_VEHICLES = len(VEHICLE_SLOTS)
NUM_OTHERS = NUM_VEHICLES - 1

MAX_ACCELERATION = 3.0
"""Pattern (c): a vehicle's acceleration lies in (-3, 3) m/s^2 on each axis."""

POSITION_RATE_SIGN = torch.tensor([[1.0, -1.0]] + [[1.0, 1.0]] * NUM_OTHERS)
"""``d position / dt = sign * velocity`` per slot and axis ``[5, 2]``.

The ego's ``y`` is its distance to the end of the merging area (``merge_end - s`` in
observation.py), which shrinks as the ego drives on at its longitudinal speed ``vy``; every other
position grows with its velocity (``dy = s_vehicle - s_ego``, ``dvy = v_vehicle - v_ego``).
"""

# The main-lane vehicle each surrounding vehicle follows (index into slots 1-4: front1, front2,
# rear1, rear2): front2 leads front1, front1 leads rear1, rear1 leads rear2. front2's own leader
# is not observed; its "gap" input is zero, and its slot code tells the network so.
_LEADER = torch.tensor([1, 0, 0, 2])
_HAS_LEADER = torch.tensor([1.0, 0.0, 1.0, 1.0])


@dataclass(frozen=True)
class VehiclePatterns:
    """Which of the paper's four patterns the vehicle decoder uses; all by default.

    Attributes:
        partition: (a) one network per vehicle, reading that vehicle's slot and what its
            acceleration depends on; off: one MLP over the whole state.
        acceleration_outputs: (b) the output nodes are each vehicle's (ax, ay) acceleration in
            m/s^2; off: the heads predict the normalised state change, as `MLPTransition` does.
        bounded: (c) accelerations are ``3 * tanh(.)``; off: the raw network output.
        kinematics: (d) next state by ``p' = p + v dt, v' = v + a dt`` in physical units; off: a
            learned linear map of (state, accelerations) to the state change (it can represent
            the law exactly, so it isolates the value of knowing it).

    ``bounded`` and ``kinematics`` act on the acceleration nodes, so they need
    ``acceleration_outputs``; other combinations raise ``ValueError``.
    """

    partition: bool = True
    acceleration_outputs: bool = True
    bounded: bool = True
    kinematics: bool = True

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if not isinstance(value, bool):
                raise TypeError(f"VehiclePatterns.{field.name} must be a bool, got {value!r}")
        if not self.acceleration_outputs:
            needing = [name for name in ("bounded", "kinematics") if getattr(self, name)]
            if needing:
                raise ValueError(
                    f"VehiclePatterns: {needing} act on the acceleration outputs, which are off "
                    "(acceleration_outputs=False); turn them off too"
                )


def _mlp(in_features: int, out_features: int, hidden_dim: int) -> MLP:
    return MLP(in_features, out_features, num_cells=[hidden_dim] * 2, activation_class=nn.ELU)


class VehicleKinematicsTransition(nn.Module):
    """``s' = f_phy(s, a_vehicles(s, a, z))``: per-vehicle accelerations, integrated.

    Pattern (a), with all patterns on: the ego's network reads the ego slot, the action and the
    latent only (the ego follows its commanded acceleration and target lane and reacts to
    nobody; only a crash, which ends the episode, stops it).
    One network shared by the four surrounding vehicles (the same car-following behaviour for
    all, told apart by a one-hot slot code) reads the vehicle's own slot; the gap and speed
    difference to the main-lane vehicle it follows (IDM's inputs); the ego slot (its absolute
    speed is ego speed plus the relative one, and the ego may be the new leader of the rear
    vehicle); the ego's predicted acceleration (the rear vehicle of Highway-Merging-v0 responds
    with ``p * a_ego``); the action and the latent. Relative slots are integrated with the
    relative acceleration ``a_vehicle - a_ego``.

    Args:
        latent_dim: size ``Z`` of the task latent.
        hidden_dim: width of the two hidden layers of every network.
        patterns: the switches of the ablation (`VehiclePatterns`); default all on.
        position_update: pattern (d)'s position law. ``"euler"``, the paper's
            ``p' = p + v dt``; ``"constant_acceleration"``, ``p' = p + v dt + a dt^2 / 2``, exact
            when the acceleration holds over the period (with ``DT`` = 1 s the paper's law
            misses up to 1.5 m a step at 3 m/s^2).
        isolate_ego: the ego's predicted acceleration enters the other vehicles' relative
            kinematics and inputs without gradient, so that the ego's network learns from the
            ego's own slot only, and each other network from its vehicle's. Without it, the
            four relative slots, each moving with ``a_vehicle - a_ego``, pull the ego's
            acceleration towards whatever hides their own errors.

    Example:
        >>> model = VehicleKinematicsTransition(latent_dim=3, hidden_dim=16)
        >>> observation, action = torch.zeros(8, 20), torch.eye(5)[torch.zeros(8, dtype=int)]
        >>> model(observation, action, torch.zeros(8, 3)).shape
        torch.Size([8, 20])
        >>> model.accelerations(observation, action, torch.zeros(8, 3)).shape
        torch.Size([8, 5, 2])
    """

    def __init__(
        self,
        latent_dim: int,
        *,
        hidden_dim: int = 64,
        patterns: VehiclePatterns | None = None,
        position_update: Literal["euler", "constant_acceleration"] = "euler",
        isolate_ego: bool = False,
    ) -> None:
        super().__init__()
        for name, value in (("latent_dim", latent_dim), ("hidden_dim", hidden_dim)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if position_update not in ("euler", "constant_acceleration"):
            raise ValueError(
                "position_update must be 'euler' or 'constant_acceleration', "
                f"got {position_update!r}"
            )
        self.latent_dim = latent_dim
        self.position_update = position_update
        self.isolate_ego = bool(isolate_ego)
        self.patterns = patterns = patterns if patterns is not None else VehiclePatterns()
        # Per vehicle: (ax, ay) with pattern (b), else the change of its four fields.
        per_vehicle = 2 if patterns.acceleration_outputs else FIELDS_PER_SLOT
        context = NUM_ACTIONS + latent_dim
        if patterns.partition:
            self.ego_net = _mlp(FIELDS_PER_SLOT + context, per_vehicle, hidden_dim)
            ego_acceleration = 2 if patterns.acceleration_outputs else 0
            # own slot, gap to leader, ego slot, ego acceleration, action, latent, slot code
            other_in = 3 * FIELDS_PER_SLOT + ego_acceleration + context + NUM_OTHERS
            self.vehicle_net = _mlp(other_in, per_vehicle, hidden_dim)
        else:
            self.net = _mlp(OBSERVATION_DIM + context, NUM_VEHICLES * per_vehicle, hidden_dim)
        if patterns.acceleration_outputs and not patterns.kinematics:
            self.integrator = nn.Linear(OBSERVATION_DIM + 2 * NUM_VEHICLES, OBSERVATION_DIM)
        # Constants of the layout, not state: buffers only to follow the module's device.
        constants = {
            "position_rate_sign": POSITION_RATE_SIGN.clone(),
            "leader": _LEADER.clone(),
            "has_leader": _HAS_LEADER.clone().unsqueeze(-1),
            "slot_code": torch.eye(NUM_OTHERS),
        }
        for name, value in constants.items():
            self.register_buffer(name, value, persistent=False)

    def forward(
        self, observation: torch.Tensor, action: torch.Tensor, latent: torch.Tensor
    ) -> torch.Tensor:
        """Next normalised observation ``[..., 20]``.

        Args:
            observation: normalised observation ``[..., 20]`` (layout.py).
            action: one-hot or float action ``[..., 5]``.
            latent: task latent ``[..., Z]``.
        """
        observation, action, latent = self._checked(observation, action, latent)
        outputs = self._outputs(observation, action, latent)
        if not self.patterns.acceleration_outputs:
            return observation + outputs.flatten(-2)
        if self.patterns.kinematics:
            return self.integrate(observation, outputs)
        return observation + self.integrator(torch.cat([observation, outputs.flatten(-2)], -1))

    def accelerations(
        self, observation: torch.Tensor, action: torch.Tensor, latent: torch.Tensor
    ) -> torch.Tensor:
        """Each vehicle's predicted acceleration ``[..., 5, 2]`` (slots x (ax, ay)), in m/s^2.

        Raises:
            ValueError: when pattern (b) is off, since no output node is an acceleration then.
        """
        if not self.patterns.acceleration_outputs:
            raise ValueError(
                "this transition has no acceleration outputs (acceleration_outputs=False)"
            )
        return self._outputs(*self._checked(observation, action, latent))

    def integrate(self, observation: torch.Tensor, accelerations: torch.Tensor) -> torch.Tensor:
        """Pattern (d): one step of every vehicle's kinematics over ``layout.DT``.

        Args:
            observation: normalised observation ``[..., 20]``.
            accelerations: absolute accelerations ``[..., 5, 2]`` in m/s^2; the relative slots
                move with ``a_vehicle - a_ego``.
        """
        state = denormalise(observation).unflatten(-1, (NUM_VEHICLES, 2, 2))
        position, velocity = state[..., 0, :], state[..., 1, :]  # [..., 5, 2] each
        ego = accelerations[..., :1, :]
        ego_reference = ego.detach() if self.isolate_ego else ego
        relative = torch.cat([ego, accelerations[..., 1:, :] - ego_reference], dim=-2)
        displacement = velocity * DT
        if self.position_update == "constant_acceleration":
            displacement = displacement + relative * (DT**2 / 2)
        next_position = position + self.position_rate_sign * displacement
        next_velocity = velocity + relative * DT
        return normalise(torch.stack([next_position, next_velocity], dim=-2).flatten(-3))

    # ---- internals ----------------------------------------------------------------------------
    def _outputs(
        self, observation: torch.Tensor, action: torch.Tensor, latent: torch.Tensor
    ) -> torch.Tensor:
        """Per-vehicle head outputs ``[..., 5, 2]`` (accelerations) or ``[..., 5, 4]``."""
        if not self.patterns.partition:
            raw = self.net(observation, action, latent).unflatten(-1, (NUM_VEHICLES, -1))
            return self._activation(raw)
        slots = observation.unflatten(-1, (NUM_VEHICLES, FIELDS_PER_SLOT))
        ego_slot, others = slots[..., 0, :], slots[..., 1:, :]  # [..., 4], [..., 4, 4]
        ego = self._activation(self.ego_net(ego_slot, action, latent))  # [..., 2 or 4]
        # Relative slots share their ranges, so a difference of normalised values is the
        # physical gap (and speed difference) to the leader up to a fixed scale.
        gap = (others[..., self.leader, :] - others) * self.has_leader
        ego_input = ego.detach() if self.isolate_ego else ego
        shared = [ego_slot, ego_input] if self.patterns.acceleration_outputs else [ego_slot]
        shared = torch.cat([*shared, action, latent], dim=-1).unsqueeze(-2)
        shared = shared.expand(*others.shape[:-1], shared.shape[-1])
        code = self.slot_code.expand(*others.shape[:-1], NUM_OTHERS)
        rest = self._activation(self.vehicle_net(others, gap, shared, code))  # [..., 4, 2 or 4]
        return torch.cat([ego.unsqueeze(-2), rest], dim=-2)

    def _activation(self, raw: torch.Tensor) -> torch.Tensor:
        return MAX_ACCELERATION * torch.tanh(raw) if self.patterns.bounded else raw

    def _checked(
        self, observation: torch.Tensor, action: torch.Tensor, latent: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        widths = {"observation": OBSERVATION_DIM, "action": NUM_ACTIONS, "latent": self.latent_dim}
        inputs = {"observation": observation, "action": action, "latent": latent}
        for name, value in inputs.items():
            if not isinstance(value, torch.Tensor) or value.ndim < 1:
                got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value)
                raise ValueError(f"{name} must be a tensor [..., {widths[name]}], got {got}")
            if value.shape[-1] != widths[name]:
                raise ValueError(f"{name} must be [..., {widths[name]}], got {tuple(value.shape)}")
        batch = observation.shape[:-1]
        for name in ("action", "latent"):
            if inputs[name].shape[:-1] != batch:
                raise ValueError(
                    f"{name} batch dims {tuple(inputs[name].shape[:-1])} differ from the "
                    f"observation's {tuple(batch)}"
                )
        if not observation.is_floating_point():
            raise ValueError(f"observation must be floating point, got {observation.dtype}")
        action, latent = action.to(observation.dtype), latent.to(observation.dtype)
        for name, value in (("observation", observation), ("action", action), ("latent", latent)):
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{name} contains non-finite values")
        return observation, action, latent
