"""Highway-Merging's observation layout, normalisation and action table (paper, appendix A).

Shared by the simulators (which write observations in this layout) and the physics-informed
vehicle decoder (which partitions the state by vehicle and integrates each vehicle's kinematics).
The names here are the contract; a value may be revised with a documented reason.

The observation has five vehicle slots of four fields each, 20 dimensions in all:

- slot 0, the ego vehicle: ``x`` lateral position, ``y`` distance to the end of the merging
  area, ``vx`` lateral and ``vy`` longitudinal speed (the appendix's position axes: x lateral,
  y along the road);
- slots 1-4, the first and second front and the first and second rear vehicles (on the main
  lane): position and velocity relative to the ego, ``dx, dy, dvx, dvy``.

Every dimension is mapped from its range to [-1, 1] by `normalise`. Reading of the appendix's
velocity ranges: its ego ``v_x`` in [0, 50] and ``Delta v_x`` in [-20, 20] only fit the
longitudinal speed (~20-30 m/s; relative speeds of +-12 m/s under random actions), its ``v_y``
in [0, 10] and ``Delta v_y`` in [-10, 10] the lateral one (lane changes at +-2.2 m/s): the
appendix takes its velocity axes from highway-env (vx along the road) while calling its position
x lateral. So the ranges are those of the appendix with the velocity axes swapped to our field
names, plus one change: the ego's lateral speed is negative while it moves left into the main
lane, so its range is the symmetric [-10, 10] rather than [0, 10]. Positions keep the appendix's
ranges; a vehicle beyond the ``dy`` range (or an ego past the merge end) reads beyond +-1.
"""

from __future__ import annotations

import torch

__all__ = [
    "ACTION_ACCELERATION",
    "ACTION_NAMES",
    "DT",
    "EGO_RANGES",
    "FIELDS",
    "LANE_CHANGE_ACTIONS",
    "LONGITUDINAL_ACTIONS",
    "NUM_ACTIONS",
    "OBSERVATION_DIM",
    "OBSERVATION_HIGH",
    "OBSERVATION_LOW",
    "RELATIVE_RANGES",
    "VEHICLE_SLOTS",
    "denormalise",
    "normalise",
    "slot_slice",
]

VEHICLE_SLOTS = ("ego", "front1", "front2", "rear1", "rear2")
FIELDS = ("x", "y", "vx", "vy")  # for slots 1-4 read as dx, dy, dvx, dvy
FIELDS_PER_SLOT = len(FIELDS)
OBSERVATION_DIM = len(VEHICLE_SLOTS) * FIELDS_PER_SLOT

# Observation ranges per field (x, y, vx, vy): the appendix's, velocity axes swapped (see above).
EGO_RANGES = ((0.0, 12.0), (0.0, 150.0), (-10.0, 10.0), (0.0, 50.0))
RELATIVE_RANGES = ((-10.0, 10.0), (-150.0, 150.0), (-10.0, 10.0), (-20.0, 20.0))

OBSERVATION_LOW = torch.tensor(
    [r[0] for r in EGO_RANGES] + [r[0] for r in RELATIVE_RANGES] * 4, dtype=torch.float32
)
OBSERVATION_HIGH = torch.tensor(
    [r[1] for r in EGO_RANGES] + [r[1] for r in RELATIVE_RANGES] * 4, dtype=torch.float32
)

# The appendix's discrete actions.
ACTION_NAMES = ("idle", "lane_left", "lane_right", "accelerate", "decelerate")
NUM_ACTIONS = len(ACTION_NAMES)
LANE_CHANGE_ACTIONS = (1, 2)
LONGITUDINAL_ACTIONS = (3, 4)
ACTION_ACCELERATION = 1.5  # m/s^2 of "accelerate" (and minus it for "decelerate")

# Seconds between two decisions: highway-env's default policy frequency of 1 Hz. The decoder's
# kinematic law (pattern d) integrates over this period.
DT = 1.0


def slot_slice(slot: str) -> slice:
    """The observation columns of one vehicle slot."""
    if slot not in VEHICLE_SLOTS:
        raise KeyError(f"unknown vehicle slot {slot!r}; known: {VEHICLE_SLOTS}")
    start = VEHICLE_SLOTS.index(slot) * FIELDS_PER_SLOT
    return slice(start, start + FIELDS_PER_SLOT)


def normalise(raw: torch.Tensor) -> torch.Tensor:
    """Physical observation ``[..., 20]`` to [-1, 1] per dimension (the appendix's ranges)."""
    low, high = OBSERVATION_LOW.to(raw), OBSERVATION_HIGH.to(raw)
    return 2.0 * (raw - low) / (high - low) - 1.0


def denormalise(normalised: torch.Tensor) -> torch.Tensor:
    """Inverse of `normalise`."""
    low, high = OBSERVATION_LOW.to(normalised), OBSERVATION_HIGH.to(normalised)
    return low + (normalised + 1.0) * (high - low) / 2.0
