"""The Highway-Merging task families v0 and v1: merge from an on-ramp into interactive traffic.

Paper, section 5.1 and appendix A. v0's rear vehicle answers the ego's acceleration in
proportion (factor ``p``) and its main-lane traffic speed varies; v1's rear vehicle follows our
reading of Hidas' (2005) courtesy-yielding model with two varying parameters.
"""

from __future__ import annotations

from metadreamer_rl.tasks import GenerativeFactor, TaskFamily

__all__ = ["HIGHWAY_MERGE_V0", "HIGHWAY_MERGE_V1", "MPH", "SCENARIO"]

MPH = 0.44704  # m/s per mile per hour: v1's factor stays in the paper's unit, converted inside

# Task-invariant constants shared by both versions and both backends. Lengths in m, speeds in
# m/s, accelerations in m/s^2, times in s. Lateral positions are measured from the centre of
# highway-env's leftmost lane (lane 0), so the appendix's x range [0, 12] spans its three lanes.
SCENARIO: dict[str, float] = {
    "horizon": 20,  # decisions per episode; at 1 Hz the ego reaches the merge end in ~4-8 s
    "policy_frequency": 1.0,  # highway-env's default: one decision per second (layout.DT)
    "simulation_frequency": 15.0,  # highway-env's default integration frequency
    "lane_width": 4.0,  # highway-env's StraightLane.DEFAULT_WIDTH
    "main_lane_lateral": 4.0,  # the target lane (highway-env's lane 1 of the merge road)
    "merge_lane_lateral": 8.0,  # the acceleration lane the ego starts on
    "merge_end": 300.0,  # longitudinal position where the merging lane ends
    # Lateral speed of a lane change (1.8 s from lane to lane). Not 2 m/s: at 2 m/s the 15 Hz
    # substeps land exactly on the lateral positions where the rectangles touch (6 m) and where
    # the ego enters the main lane (7 m), so float rounding would decide a crash or a merge.
    "lane_change_speed": 2.2,
    "num_vehicles": 8,  # main-lane vehicles per scenario (static tensor shapes)
    "vehicle_length": 5.0,  # highway-env's Vehicle.LENGTH
    "vehicle_width": 2.0,  # highway-env's Vehicle.WIDTH
    "max_speed": 40.0,  # highway-env's Vehicle.MAX_SPEED
    "min_speed": -40.0,  # highway-env's Vehicle.MIN_SPEED (main-lane vehicles)
    "ego_min_speed": 0.0,  # the ego does not reverse
    # Speed limits bind once a speed is beyond them by more than this. highway-env's strict
    # comparison decides on float rounding when a held, clipped acceleration lands a speed
    # exactly on its limit (an ego braking to a stop does at every decision); the slack makes
    # float32 and float64 take the same branch.
    "speed_limit_slack": 1e-4,
    # highway-env's IDMVehicle parameters. Its gaps are centre-to-centre distances, hence the
    # jam distance 5 m + one vehicle length.
    "idm_acc_max": 6.0,
    "idm_comfort_acc_max": 3.0,
    "idm_comfort_acc_min": -5.0,
    "idm_distance_wanted": 10.0,
    "idm_time_wanted": 1.5,
    "idm_delta": 4.0,
    # highway-env's Road.neighbour_vehicles counts a vehicle on a lane within half a lane width
    # plus this margin of the lane's centre.
    "on_lane_margin": 1.0,
    # Start states (uniform draws from the env's generator).
    "ego_distance_low": 100.0,  # initial distance to the merge end
    "ego_distance_high": 140.0,
    # The ego starts this much slower than the traffic, so that the rear vehicle closes in on it
    # and must brake by 0-4 m/s^2 to let it in (what v1's b_f and Dv decide).
    "ego_speed_deficit_low": 3.0,
    "ego_speed_deficit_high": 9.0,
    # The vehicle right behind the ego (the one the rear models move) starts this far behind it,
    # centre to centre: close enough that how it responds decides the merge (IDM at 25 m/s wants
    # 47.5 m); `vehicles_behind_rear` more follow it.
    "rear_gap_low": 12.0,
    "rear_gap_high": 30.0,
    "vehicles_behind_rear": 2,
    "vehicle_spacing_low": 35.0,  # centre-to-centre spacing of consecutive main-lane vehicles
    "vehicle_spacing_high": 55.0,
    "vehicle_speed_spread": 1.0,  # main-lane speeds are the traffic speed +/- this
    # v1 keeps the traffic speed fixed (the middle of v0's range).
    "v1_traffic_speed": 25.0,
    # v1's rear vehicle considers a signalling ego this far ahead of it (centre to centre; a
    # little beyond IDM's desired gap at the fastest traffic speed).
    "v1_interaction_range": 60.0,
    # Reward (appendix A): the crash penalty, lane-change and acceleration costs, the bonus of
    # the rear vehicle's decreasing acceleration, and the jerk threshold that defines
    # "decreasing" (above float rounding, so both backends agree).
    "crash_reward": -50.0,
    "lane_change_cost": 1.0,
    "acceleration_cost": 0.2,
    "rear_yield_bonus": 20.0,
    "rear_jerk_threshold": 1e-3,
    "speed_scale": 10.0,  # R_v = clip(|v - v_env| / 10, 0, 1)
}

_TRAFFIC_SPEED = GenerativeFactor(
    "traffic_speed",
    20.0,
    30.0,
    "m/s",
    "desired (IDM) speed of the main-lane traffic; highway-env's reward_speed_range",
    physical_low=5.0,
    physical_high=38.0,
    default=25.0,
)

HIGHWAY_MERGE_V0 = TaskFamily(
    name="highway_merge_v0",
    factors=(
        GenerativeFactor(
            "p",
            -1.0,
            1.0,
            "",
            "proportional rear model a_rear = p * a_ego (p > 0 opposing, p < 0 yielding)",
            physical_low=-3.0,
            physical_high=3.0,
            default=0.0,
        ),
        _TRAFFIC_SPEED,
    ),
    constants=SCENARIO,
)

HIGHWAY_MERGE_V1 = TaskFamily(
    name="highway_merge_v1",
    factors=(
        GenerativeFactor(
            "max_speed_decrease",
            5.0,
            15.0,
            "mph",
            "Hidas' Dv: most speed a yielding rear vehicle gives up for the ego",
            physical_low=0.5,
            physical_high=40.0,
            default=10.0,
        ),
        GenerativeFactor(
            "acceptable_deceleration",
            1.0,
            3.5,
            "m/s^2",
            "Hidas' b_f: hardest braking the rear vehicle accepts to yield",
            physical_low=0.1,
            physical_high=6.0,
            default=2.25,
        ),
    ),
    constants=SCENARIO,
)
