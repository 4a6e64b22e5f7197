"""oyster's point robot: PEARL's own validation task, a point moving to a hidden goal."""

from metadreamer_rl.families.point_robot.env import PointRobotEnv, PointRobotPhysics
from metadreamer_rl.families.point_robot.task import POINT_ROBOT

__all__ = ["POINT_ROBOT", "PointRobotEnv", "PointRobotPhysics"]
