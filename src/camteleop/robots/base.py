"""The robot backend interface, the command and state types, and the Spot arm's joint table.

:class:`SafeCommand` is what the safety layer sends, :class:`RobotState` what a robot reports, and
:class:`RobotBackend` the device lifecycle every backend follows.

Frames: ``body`` is the Spot body frame (x forward, y left, z up, origin at the centre of the hips);
``hand`` is the Spot SDK hand frame, 0.19557 m along x from the wr1 joint. Units: metres, radians, seconds.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, field
from types import TracebackType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from camteleop.errors import CamTeleopError, InvalidInputError
from camteleop.geometry import Pose


class RobotError(CamTeleopError):
    """A robot backend failed (bad state, refused command, lost power)."""


class RobotDisconnectedError(RobotError):
    """The robot is not connected or stopped answering; reconnect before sending commands."""


@dataclass(frozen=True)
class JointSpec:
    """One revolute joint of the Spot arm (from Boston Dynamics' public URDF; DESIGN.md section 5).

    Attributes:
        name: Short joint name ("sh0" ... "wr1", "f1x").
        parent: Parent link name.
        origin_m: Joint origin in the parent link's frame, metres.
        axis: Unit rotation axis in the joint frame.
        lower_rad: Lower position limit, radians.
        upper_rad: Upper position limit, radians.
        effort_nm: Peak torque, newton metres.
        mass_kg: Mass of the child link, kilograms.
    """

    name: str
    parent: str
    origin_m: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower_rad: float
    upper_rad: float
    effort_nm: float
    mass_kg: float


_X, _Y, _Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)

#: The six arm joints, base to tip.
SPOT_ARM_JOINTS: tuple[JointSpec, ...] = (
    JointSpec("sh0", "body", (0.292, 0.0, 0.188), _Z, -2.61799, 3.14159, 90.9, 2.34),
    JointSpec("sh1", "sh0", (0.0, 0.0, 0.0), _Y, -3.14159, 0.523599, 181.8, 0.26),
    JointSpec("el0", "sh1", (0.3385, 0.0, 0.0), _Y, 0.0, 3.14159, 90.9, 0.725),
    JointSpec("el1", "el0", (0.4033, 0.0, 0.075), _X, -2.79253, 2.79253, 30.3, 0.725),
    JointSpec("wr0", "el1", (0.0, 0.0, 0.0), _Y, -1.8326, 1.8326, 30.3, 0.98),
    JointSpec("wr1", "wr0", (0.0, 0.0, 0.0), _X, -2.87979, 2.87979, 30.3, 0.785),
)
#: The gripper jaw: -1.5708 rad is fully open, 0 closed.
SPOT_JAW_JOINT = JointSpec("f1x", "wr1", (0.11745, 0.0, 0.01482), _Y, -1.5708, 0.0, 15.3, 0.2)

ARM_JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in SPOT_ARM_JOINTS)
NUM_ARM_JOINTS = len(SPOT_ARM_JOINTS)
ARM_LOWER_RAD: NDArray[np.float64] = np.array([j.lower_rad for j in SPOT_ARM_JOINTS])
ARM_UPPER_RAD: NDArray[np.float64] = np.array([j.upper_rad for j in SPOT_ARM_JOINTS])
ARM_EFFORT_NM: NDArray[np.float64] = np.array([j.effort_nm for j in SPOT_ARM_JOINTS])
for _arr in (ARM_LOWER_RAD, ARM_UPPER_RAD, ARM_EFFORT_NM):
    _arr.setflags(write=False)

#: The SDK ``hand`` frame: this far along wr1's x axis from the wr1 joint, metres.
HAND_OFFSET_FROM_WR1_M = 0.19557
JAW_OPEN_RAD = SPOT_JAW_JOINT.lower_rad
JAW_CLOSED_RAD = SPOT_JAW_JOINT.upper_rad
#: Stowed arm (folded on top of the body): sh1 = -3.14, el0 = 3.06, others 0.
STOW_Q_RAD: tuple[float, ...] = (0.0, -3.14, 3.06, 0.0, 0.0, 0.0)


def jaw_angle_from_fraction(open_fraction: float) -> float:
    """Jaw angle (rad) for an open fraction in [0, 1] (0 closed, 1 fully open at -1.5708 rad)."""
    return min(max(float(open_fraction), 0.0), 1.0) * JAW_OPEN_RAD  # np.clip's dispatch costs more on a scalar


def fraction_from_jaw_angle(jaw_rad: float) -> float:
    """Open fraction in [0, 1] for a jaw angle (rad), clipped to the jaw's range."""
    return min(max(float(jaw_rad) / JAW_OPEN_RAD, 0.0), 1.0)  # NaN stays NaN, as with np.clip


def _joint_vector(value: ArrayLike, name: str) -> NDArray[np.float64]:
    try:
        q = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be {NUM_ARM_JOINTS} numbers (radians), got {value!r}") from None
    if q.shape != (NUM_ARM_JOINTS,):
        raise InvalidInputError(f"{name} must hold {NUM_ARM_JOINTS} joint values {ARM_JOINT_NAMES}, "
                                f"got {q.size}")
    if not np.isfinite(q).all():  # the method: np.all's dispatch costs more than the test (3 calls per tick)
        raise InvalidInputError(f"{name} must be finite, got {q.tolist()}")
    q.setflags(write=False)
    return q


def _fraction(value: float, name: str) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a number in [0, 1], got {value!r}") from None
    if not math.isfinite(f) or not 0.0 <= f <= 1.0:
        raise InvalidInputError(f"{name} must be in [0, 1] (0 closed, 1 open), got {value!r}")
    return f


def _finite_time(value: float, name: str) -> float:
    try:
        t = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a number of seconds, got {value!r}") from None
    if not math.isfinite(t):
        raise InvalidInputError(f"{name} must be finite, got {value!r}")
    return t


@dataclass(frozen=True, eq=False)
class RobotState:
    """What a robot reports about its arm.

    Attributes:
        q_arm_rad: Joint angles (sh0, sh1, el0, el1, wr0, wr1), radians, read-only (6,).
        gripper_open_fraction: Jaw opening in [0, 1]: 0 closed, 1 fully open (jaw at -1.5708 rad).
        body_T_hand: The SDK ``hand`` frame in the ``body`` frame.
        t_s: Time of the reading, seconds (the backend's clock).
        holding: Whether the gripper holds something, or None if the backend cannot tell.
        qd_arm_rad_s: Joint velocities, rad/s (6,), or None if unknown.
    """

    q_arm_rad: NDArray[np.float64]
    gripper_open_fraction: float
    body_T_hand: Pose
    t_s: float
    holding: bool | None = None
    qd_arm_rad_s: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "q_arm_rad", _joint_vector(self.q_arm_rad, "RobotState.q_arm_rad"))
        object.__setattr__(self, "gripper_open_fraction",
                           _fraction(self.gripper_open_fraction, "RobotState.gripper_open_fraction"))
        object.__setattr__(self, "t_s", _finite_time(self.t_s, "RobotState.t_s"))
        if not isinstance(self.body_T_hand, Pose):
            raise InvalidInputError(f"RobotState.body_T_hand must be a Pose, got {type(self.body_T_hand).__name__}")
        if self.qd_arm_rad_s is not None:
            object.__setattr__(self, "qd_arm_rad_s", _joint_vector(self.qd_arm_rad_s, "RobotState.qd_arm_rad_s"))


@dataclass(frozen=True, eq=False)
class SafeCommand:
    """A command the safety layer has verified; the only input of :meth:`RobotBackend.command`.

    Attributes:
        q_arm_rad: Target joint angles (sh0 ... wr1), radians, read-only (6,).
        gripper_open_fraction: Target jaw opening in [0, 1] (0 closed, 1 open).
        t_s: When the safety layer issued it, seconds.
        body_T_hand_target: The verified hand pose these joints reach, for backends that take poses.
        clamped: What was limited on the way, e.g. ``("speed", "workspace")``; backends append their own.
        reason: Free text for logs (e.g. "hold: stale observation").
    """

    q_arm_rad: NDArray[np.float64]
    gripper_open_fraction: float
    t_s: float
    body_T_hand_target: Pose | None = None
    clamped: tuple[str, ...] = field(default=())
    reason: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "q_arm_rad", _joint_vector(self.q_arm_rad, "SafeCommand.q_arm_rad"))
        object.__setattr__(self, "gripper_open_fraction",
                           _fraction(self.gripper_open_fraction, "SafeCommand.gripper_open_fraction"))
        object.__setattr__(self, "t_s", _finite_time(self.t_s, "SafeCommand.t_s"))
        if self.body_T_hand_target is not None and not isinstance(self.body_T_hand_target, Pose):
            raise InvalidInputError("SafeCommand.body_T_hand_target must be a Pose or None")
        object.__setattr__(self, "clamped", tuple(str(c) for c in self.clamped))


class RobotBackend(abc.ABC):
    """A robot arm with a gripper (LeRobot-style lifecycle).

    Use as a context manager, which connects and always disconnects::

        with SimRobot(cfg.sim) as robot:
            robot.command(cmd)
            state = robot.state()
    """

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the connection (or build the simulation). Idempotent."""

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Stop the arm, release resources. Idempotent; never raises for an already closed backend."""

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool:
        """Whether :meth:`connect` succeeded and :meth:`disconnect` has not been called since."""

    @abc.abstractmethod
    def state(self) -> RobotState:
        """Read the current arm state.

        Raises:
            RobotDisconnectedError: Not connected, or the robot stopped answering.
        """

    @abc.abstractmethod
    def command(self, cmd: SafeCommand) -> SafeCommand:
        """Send a verified command; return what was actually sent (after the backend's own clipping).

        Raises:
            RobotDisconnectedError: Not connected, or the robot stopped answering.
        """

    @abc.abstractmethod
    def stop(self) -> None:
        """Hold the arm where it is now (targets = current joints, gripper unchanged)."""

    def __enter__(self) -> RobotBackend:
        self.connect()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.disconnect()


def clip_to_limits(q_arm_rad: ArrayLike) -> tuple[NDArray[np.float64], tuple[str, ...]]:
    """Clip arm joints to the Spot limits; return the clipped angles and the names of the joints clipped."""
    q = _joint_vector(q_arm_rad, "q_arm_rad")
    clipped = np.clip(q, ARM_LOWER_RAD, ARM_UPPER_RAD)
    names = tuple(n for n, a, b in zip(ARM_JOINT_NAMES, q, clipped, strict=True) if a != b)
    return clipped, names


__all__ = [
    "ARM_EFFORT_NM",
    "ARM_JOINT_NAMES",
    "ARM_LOWER_RAD",
    "ARM_UPPER_RAD",
    "HAND_OFFSET_FROM_WR1_M",
    "JAW_CLOSED_RAD",
    "JAW_OPEN_RAD",
    "NUM_ARM_JOINTS",
    "SPOT_ARM_JOINTS",
    "SPOT_JAW_JOINT",
    "STOW_Q_RAD",
    "JointSpec",
    "RobotBackend",
    "RobotDisconnectedError",
    "RobotError",
    "RobotState",
    "SafeCommand",
    "clip_to_limits",
    "fraction_from_jaw_angle",
    "jaw_angle_from_fraction",
]
