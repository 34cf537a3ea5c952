"""Robot backends: the :class:`RobotBackend` interface and the MuJoCo-simulated Spot (:class:`SimRobot`).

MuJoCo is imported only when a simulation is built, so importing this package needs no simulator.
"""

from camteleop.robots.base import (
    ARM_JOINT_NAMES,
    STOW_Q_RAD,
    RobotBackend,
    RobotDisconnectedError,
    RobotError,
    RobotState,
    SafeCommand,
)
from camteleop.robots.scenes import build_model, build_xml, get_scene, register_scene, scene_names
from camteleop.robots.sim import SimRobot, solve_ik

__all__ = [
    "ARM_JOINT_NAMES",
    "STOW_Q_RAD",
    "RobotBackend",
    "RobotDisconnectedError",
    "RobotError",
    "RobotState",
    "SafeCommand",
    "SimRobot",
    "build_model",
    "build_xml",
    "get_scene",
    "register_scene",
    "scene_names",
    "solve_ik",
]
