"""The simulated Spot's onboard side: physics thread, power, arm and gripper control, frames, onboard IK.

A thread runs :class:`~camteleop.robots.sim.SimRobot` in real time; command records keep what feedback reports.

One thread owns the simulation. Other threads (gRPC handlers, the grasp routine) read the latest
:class:`SpotSnapshot`, post commands (validated and converted to joint paths in the caller's thread) or run a
function in the physics thread with :meth:`SimulatedSpot.call` (renders, object queries).

Motor power off, whether commanded or by the e-stop, holds the joints where they are (the simulation's stand-in
for the arm's brakes); commands are refused until the motors are powered on again.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import itertools
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from camteleop.config import SimConfig
from camteleop.errors import CamTeleopError, InvalidInputError
from camteleop.geometry import Pose, rotation_angle_rad, rotation_from_rotvec, rotvec_from_rotation
from camteleop.robots.base import (
    ARM_JOINT_NAMES,
    ARM_LOWER_RAD,
    ARM_UPPER_RAD,
    HAND_OFFSET_FROM_WR1_M,
    JAW_CLOSED_RAD,
    JAW_OPEN_RAD,
    STOW_Q_RAD,
    SafeCommand,
    fraction_from_jaw_angle,
)
from camteleop.robots.sim import READY_Q_RAD, SimRobot
from camteleop.robots.spot_model import BODY_HEIGHT_M
from camteleop.robots.spot_server.estop import LEVEL_NONE, EstopAuthority

log = logging.getLogger(__name__)

T = TypeVar("T")

#: Joint names as the Spot API reports them.
API_ARM_JOINTS: tuple[str, ...] = tuple(f"arm0.{n}" for n in ARM_JOINT_NAMES)
API_JAW_JOINT = "arm0.f1x"
#: Frames a command may be expressed in, and the frames the robot state's snapshot holds.
COMMAND_FRAMES = ("body", "flat_body", "gpe", "odom", "vision")
HAND_CAMERA_FRAME = "hand_color_image_sensor"

POWER_OFF, POWER_POWERING_ON, POWER_ON, POWER_POWERING_OFF = "off", "powering_on", "on", "powering_off"
#: Command part statuses (mapped to the API's per-command feedback enums by the services).
IN_PROGRESS, COMPLETE, STALLED, CANCELLED, OVERRIDDEN, HOLDING_ITEM = (
    "in_progress", "complete", "stalled", "cancelled", "overridden", "holding_item")
AT_GOAL, APPLYING_FORCE = "at_goal", "applying_force"


@dataclass(frozen=True)
class SimSpotOptions:
    """How the simulated Spot behaves.

    Attributes:
        sim: The simulation settings (scene, timestep, camera size); the arm starts stowed.
        odom_T_body: Where the (fixed) body stands in the odometry frame, so ``odom`` differs from ``body``.
        clock_offset_s: Robot clock minus the host clock, seconds (clients must time-sync).
        control_rate_hz: Physics/controller ticks per second (the physics keeps pace with the wall clock).
        power_delay_s: Time motors take to power on or off.
        stand_delay_s: Time a stand command takes.
        joint_speed_rad_s: Speed of untimed joint moves (named positions, joint moves without a time).
        require_estop_endpoint: CUT while no e-stop endpoint is registered (a real robot's default).
        lease_stale_after_s: A lease not retained for this long can be acquired by another client.
        arm_position_tolerance_m: Hand closer than this to a pose goal (after its duration) is done.
        arm_joint_tolerance_rad: Joints closer than this to a joint goal are done.
        stall_after_s: A goal not reached this long after its trajectory ended has stalled.
        reset_objects_on_acquire: Each client that acquires the free body lease finds the objects back where the
            scene puts them (a new session gets a fresh table, so a demo can run one mode after the other on
            one server). A simulator's convenience; a real robot's world stays as it is.
    """

    sim: SimConfig = field(default_factory=SimConfig)
    odom_T_body: Pose = field(default_factory=lambda: Pose(rotation_from_rotvec([0.0, 0.0, 0.6]),
                                                           np.array([1.3, -0.6, BODY_HEIGHT_M])))
    clock_offset_s: float = 0.0
    control_rate_hz: float = 100.0
    power_delay_s: float = 0.3
    stand_delay_s: float = 0.3
    joint_speed_rad_s: float = 1.5
    require_estop_endpoint: bool = False
    lease_stale_after_s: float = 5.0
    arm_position_tolerance_m: float = 0.015
    arm_joint_tolerance_rad: float = 0.03
    stall_after_s: float = 2.0
    reset_objects_on_acquire: bool = False

    def __post_init__(self) -> None:
        for name in ("control_rate_hz", "joint_speed_rad_s", "lease_stale_after_s", "stall_after_s",
                     "arm_position_tolerance_m", "arm_joint_tolerance_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InvalidInputError(f"SimSpotOptions.{name} must be a positive number, got {value!r}")
        for name in ("power_delay_s", "stand_delay_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise InvalidInputError(f"SimSpotOptions.{name} must be >= 0, got {value!r}")
        if not math.isfinite(self.clock_offset_s):
            raise InvalidInputError(f"SimSpotOptions.clock_offset_s must be finite, got {self.clock_offset_s!r}")


@dataclass(frozen=True, eq=False)
class SpotSnapshot:
    """The robot as the physics thread last saw it.

    Attributes:
        t_robot_s: Robot clock, seconds.
        q_rad: Measured arm joints (6,).
        qd_rad_s: Arm joint velocities (6,).
        q_ref_rad: Joint reference the servos track (6,).
        jaw_rad: Measured jaw angle (-1.5708 open .. 0 closed).
        jaw_target_rad: Jaw servo target.
        holding: Whether the jaws hold an object.
        body_T_hand: Measured hand pose in the body frame.
        power: "off", "powering_on", "on" or "powering_off".
        estop_level: ``ESTOP_LEVEL_*`` value.
        estop_reason: Why the e-stop is engaged ("" when it is not).
        standing: Whether the robot stands.
        stowed: Whether the arm is at the stow position.
    """

    t_robot_s: float
    q_rad: NDArray[np.float64]
    qd_rad_s: NDArray[np.float64]
    q_ref_rad: NDArray[np.float64]
    jaw_rad: float
    jaw_target_rad: float
    holding: bool
    body_T_hand: Pose
    power: str
    estop_level: int
    estop_reason: str
    standing: bool
    stowed: bool

    @property
    def gripper_open_fraction(self) -> float:
        """Jaw opening in [0, 1]."""
        return fraction_from_jaw_angle(self.jaw_rad)


@dataclass
class CommandRecord:
    """What one accepted robot command asked for and how each of its parts is doing (guarded by the robot lock).

    Attributes:
        id: The robot command id.
        t_robot_s: When it was accepted (robot clock).
        arm: Arm part: "cartesian", "joint", "stow", "ready", "stop" or None.
        arm_status: ``IN_PROGRESS``, ``COMPLETE``, ``STALLED``, ``CANCELLED``, ``OVERRIDDEN``, ``HOLDING_ITEM``.
        arm_end_s: When the arm trajectory ends (robot clock).
        arm_goal_q: Joint goal.
        arm_goal_pose: Hand goal in the body frame (cartesian commands).
        arm_planner_modified: A joint goal was clipped to the limits.
        pos_distance_m: Hand distance to the pose goal at the last tick.
        rot_distance_rad: Hand rotation to the pose goal at the last tick.
        gripper_target_rad: Gripper part: jaw target angle, or None.
        gripper_status: ``IN_PROGRESS``, ``AT_GOAL``, ``APPLYING_FORCE``, ``OVERRIDDEN``, ``CANCELLED``.
        mobility: Mobility part: "stand", "sit" or None.
        mobility_status: ``IN_PROGRESS``, ``COMPLETE``, ``OVERRIDDEN``, ``CANCELLED``.
        mobility_done_s: When the stand/sit finishes.
        full_body: Full-body part: "safe_power_off", "stop" or None.
        full_body_status: ``IN_PROGRESS``, ``COMPLETE``, ``CANCELLED``.
        message: Why a part stalled or was cancelled.
    """

    id: int
    t_robot_s: float
    arm: str | None = None
    arm_status: str = IN_PROGRESS
    arm_end_s: float = 0.0
    arm_goal_q: NDArray[np.float64] | None = None
    arm_goal_pose: Pose | None = None
    arm_planner_modified: bool = False
    pos_distance_m: float = 0.0
    rot_distance_rad: float = 0.0
    gripper_target_rad: float | None = None
    gripper_status: str = IN_PROGRESS
    mobility: str | None = None
    mobility_status: str = IN_PROGRESS
    mobility_done_s: float = 0.0
    full_body: str | None = None
    full_body_status: str = IN_PROGRESS
    message: str = ""


@dataclass(frozen=True)
class ArmRequest:
    """A decoded arm command.

    Attributes:
        kind: "cartesian", "joint", "stow", "ready" or "stop".
        frame: Frame of ``frame_T_hand`` (cartesian).
        frame_T_hand: Hand goal (cartesian).
        duration_s: Trajectory duration (cartesian; joint when given).
        q_goal: Joint goal with NaN for joints to keep (joint).
    """

    kind: str
    frame: str = "body"
    frame_T_hand: Pose | None = None
    duration_s: float | None = None
    q_goal: NDArray[np.float64] | None = None


class CommandRejectedError(CamTeleopError):
    """The robot refused a command; ``status`` names the API status ("not_powered_on", "unknown_frame", ...)."""

    def __init__(self, status: str, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class _ArmMotion:
    record: CommandRecord
    t0_s: float
    duration_s: float
    q_path: NDArray[np.float64]
    smooth: bool

    def q_at(self, t_s: float) -> NDArray[np.float64]:
        u = 1.0 if self.duration_s <= 0 else min(max((t_s - self.t0_s) / self.duration_s, 0.0), 1.0)
        if self.smooth:
            u = u * u * (3.0 - 2.0 * u)
        x = u * (len(self.q_path) - 1)
        i = min(int(x), len(self.q_path) - 2)
        f = x - i
        return np.asarray(self.q_path[i] * (1.0 - f) + self.q_path[i + 1] * f)


# ---- the emulated onboard IK ------------------------------------------------------------------------------


#: The onboard IK's acceptance: hand position and orientation error of its solution.
IK_TOLERANCE_M = 0.003
IK_TOLERANCE_RAD = 0.02


def solve_onboard_ik(ik: Any, body_T_hand: Pose, q_seed: ArrayLike) -> NDArray[np.float64] | None:
    """Joint angles that put the hand at ``body_T_hand`` (near ``q_seed``), or None when unreachable.

    Emulates Spot's onboard arm IK with the project's own IK (:class:`camteleop.safety.ik.CollisionAwareIK`,
    full pose, iterated to convergence). Its collision constraints are off: Spot plans no obstacle avoidance
    for the arm, so the operator side's safety layer must remain the only collision check, in the simulation
    as on the robot.
    """
    solution = ik.solve(body_T_hand, q_seed, 0.0, mode="full", avoid_collisions=False, tol_m=IK_TOLERANCE_M,
                        tol_rad=IK_TOLERANCE_RAD)
    # The posture regularisation can stall it a hair short of the tolerances: accept what is that close.
    close = solution.position_error_m < IK_TOLERANCE_M and solution.rotation_error_rad < IK_TOLERANCE_RAD
    return np.array(solution.q_arm_rad) if close else None


class Kinematics:
    """Forward kinematics and :func:`solve_onboard_ik` on the scene's robot model (thread-safe)."""

    def __init__(self, scene: Any) -> None:
        from camteleop.safety.ik import CollisionAwareIK

        self._ik = CollisionAwareIK(scene)
        self._lock = threading.Lock()

    def fk(self, q_rad: ArrayLike) -> Pose:
        """``body_T_hand`` for arm joints ``q_rad``."""
        with self._lock:
            return self._ik.hand_pose(q_rad)

    def ik(self, body_T_hand: Pose, q_seed: ArrayLike) -> NDArray[np.float64] | None:
        """:func:`solve_onboard_ik` from ``q_seed``."""
        with self._lock:
            return solve_onboard_ik(self._ik, body_T_hand, q_seed)

    def cartesian_path(self, body_T_start: Pose, body_T_goal: Pose, q_start: ArrayLike,
                       step_m: float = 0.03, step_rad: float = 0.15) -> NDArray[np.float64] | None:
        """Joint waypoints along the straight line (and rotation slerp) from start to goal; None if unreachable."""
        d_m = float(np.linalg.norm(body_T_goal.translation - body_T_start.translation))
        rel = rotvec_from_rotation(body_T_start.rotation.T @ body_T_goal.rotation)
        n = int(min(max(math.ceil(d_m / step_m), math.ceil(float(np.linalg.norm(rel)) / step_rad), 1), 40))
        path = [np.asarray(q_start, dtype=np.float64)]
        for i in range(1, n + 1):
            s = i / n
            pose = Pose(body_T_start.rotation @ rotation_from_rotvec(rel * s),
                        body_T_start.translation + (body_T_goal.translation - body_T_start.translation) * s)
            q = self.ik(pose, path[-1])
            if q is None:
                return None
            path.append(q)
        return np.array(path)


# ---- the robot -------------------------------------------------------------------------------------------


class SimulatedSpot:
    """A Spot with arm in MuJoCo, run by its own physics thread.

    Args:
        options: Behaviour and simulation settings.
    """

    def __init__(self, options: SimSpotOptions | None = None) -> None:
        self.options = options if options is not None else SimSpotOptions()
        self.estop = EstopAuthority(require_endpoint=self.options.require_estop_endpoint)
        self._sim = SimRobot(dataclasses.replace(self.options.sim, initial_pose="stow", viewer=False))
        self._lock = threading.RLock()
        self._calls: queue.Queue[tuple[Callable[[SimRobot], Any], concurrent.futures.Future[Any]]] = queue.Queue()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ids = itertools.count(1)
        self._records: dict[int, CommandRecord] = {}
        self._motion: _ArmMotion | None = None
        self._gripper_record: CommandRecord | None = None
        self._mobility_record: CommandRecord | None = None
        self._power = POWER_OFF
        self._power_done_s = 0.0
        self._power_commands: dict[int, tuple[str, bool]] = {}
        self._standing = False
        self._jaw_target = JAW_CLOSED_RAD
        self._q_ref = np.array(STOW_Q_RAD)
        self._snapshot: SpotSnapshot | None = None
        self._failure: BaseException | None = None
        self._jaw_speed = 0.0
        self.kinematics: Kinematics | None = None

    # ---- lifecycle ---------------------------------------------------------------------------------------

    def start(self) -> None:
        """Build the simulation and start the physics thread (idempotent)."""
        if self._thread is not None:
            return
        self._sim.connect()
        self.kinematics = Kinematics(self._sim.scene)
        self._q_ref = np.array(self._sim.state().q_arm_rad)
        self._publish()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-spot-physics", daemon=True)
        self._thread.start()
        log.info("simulated Spot started: scene %r, %.0f Hz control", self._sim.scene.name,
                 self.options.control_rate_hz)

    def stop(self) -> None:
        """Stop the physics thread, which drops the simulation (idempotent)."""
        if self._thread is not None:
            self._stop.set()
            self._wake.set()
            self._thread.join(timeout=5.0)
            self._thread = None
        else:
            self._sim.disconnect()
        while not self._calls.empty():
            _, fut = self._calls.get_nowait()
            fut.set_exception(CamTeleopError("the simulated Spot stopped"))

    @property
    def scene_name(self) -> str:
        """The simulated scene's name."""
        return self._sim.scene.name

    def robot_time_s(self) -> float:
        """The robot clock: host wall clock plus ``clock_offset_s``."""
        return time.time() + self.options.clock_offset_s

    def reset_objects(self) -> None:
        """Put every graspable object back at its initial pose, at rest (the arm stays where it is)."""

        def reset(sim: SimRobot) -> None:
            import mujoco

            model, data = sim.model, sim.data
            for name in sim.object_names:
                body = model.body(f"obj_{name}")
                for j in range(int(body.jntadr[0]), int(body.jntadr[0] + body.jntnum[0])):
                    q, d = int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])
                    nq, nv = (7, 6) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE else (1, 1)
                    data.qpos[q:q + nq] = model.qpos0[q:q + nq]
                    data.qvel[d:d + nv] = 0.0
            mujoco.mj_forward(model, data)

        self.call(reset)
        log.info("simulated Spot: objects reset to the scene's initial poses")

    # ---- physics thread ----------------------------------------------------------------------------------

    def _run(self) -> None:
        period = 1.0 / self.options.control_rate_hz
        last = time.monotonic()
        next_tick = last
        try:
            while not self._stop.is_set():
                self._drain_calls()
                now = time.monotonic()
                self._tick(min(now - last, 0.05))
                last = now
                next_tick = max(next_tick + period, now)
                self._wake.wait(max(0.0, next_tick - time.monotonic()))
                self._wake.clear()
        except Exception as exc:  # keep the failure for callers instead of dying silently
            log.exception("simulated Spot physics thread failed")
            self._failure = exc
        finally:
            self._sim.disconnect()  # here: the renderer's GL context belongs to this thread

    def _drain_calls(self) -> None:
        while True:
            try:
                fn, fut = self._calls.get_nowait()
            except queue.Empty:
                return
            if fut.set_running_or_notify_cancel():
                try:
                    fut.set_result(fn(self._sim))
                except Exception as exc:  # handed to the caller
                    fut.set_exception(exc)

    def _tick(self, dt_s: float) -> None:
        level, why = self.estop.level()
        t = self.robot_time_s()
        with self._lock:
            q_meas = np.array(self._sim.state().q_arm_rad)
            if level != LEVEL_NONE and self._power in (POWER_ON, POWER_POWERING_ON):
                log.warning("e-stop: motor power cut (%s)", why)
                self._cut_power(q_meas, f"e-stop engaged: {why}")
            if self._power == POWER_POWERING_ON and t >= self._power_done_s:
                self._power = POWER_ON
                self._q_ref = q_meas
                self.estop.set_motors_on(True)
                log.info("motors on")
            elif self._power == POWER_POWERING_OFF and t >= self._power_done_s:
                self._cut_power(q_meas, "motors powered off")
            if self._power == POWER_ON and self._motion is not None:
                self._q_ref = np.clip(self._motion.q_at(t), ARM_LOWER_RAD, ARM_UPPER_RAD)
            jaw_target = self._jaw_target
            q_ref = self._q_ref.copy()
        self._sim.command(SafeCommand(q_ref, fraction_from_jaw_angle(jaw_target), t, reason="sim-spot"))
        if dt_s >= self._sim.timestep_s:
            self._sim.advance(dt_s)
        self._publish()
        self._update_statuses()

    def _cut_power(self, q_meas: NDArray[np.float64], why: str) -> None:
        self._power = POWER_OFF
        self._standing = False
        self._q_ref = q_meas
        self.estop.set_motors_on(False)
        self._jaw_target = float(self._sim.state().gripper_open_fraction) * JAW_OPEN_RAD
        for rec in (self._motion.record if self._motion else None, self._gripper_record, self._mobility_record):
            if rec is not None:
                self._cancel(rec, why)
        self._motion = None

    def _cancel(self, rec: CommandRecord, why: str) -> None:
        if rec.arm is not None and rec.arm_status == IN_PROGRESS:
            rec.arm_status = CANCELLED
        if rec.gripper_target_rad is not None and rec.gripper_status == IN_PROGRESS:
            rec.gripper_status = CANCELLED
        if rec.mobility is not None and rec.mobility_status == IN_PROGRESS:
            rec.mobility_status = CANCELLED
        if rec.full_body is not None and rec.full_body_status == IN_PROGRESS:
            rec.full_body_status = CANCELLED
        rec.message = rec.message or why

    def _publish(self) -> None:
        state = self._sim.state()
        model, data = self._sim.model, self._sim.data
        jaw_dof = int(model.jnt_dofadr[model.joint("f1x").id])
        jaw_rad = float(data.qpos[model.jnt_qposadr[model.joint("f1x").id]])
        level, why = self.estop.level()
        with self._lock:
            snap = SpotSnapshot(
                t_robot_s=self.robot_time_s(), q_rad=np.array(state.q_arm_rad),
                qd_rad_s=np.array(state.qd_arm_rad_s if state.qd_arm_rad_s is not None else np.zeros(6)),
                q_ref_rad=self._q_ref.copy(), jaw_rad=jaw_rad, jaw_target_rad=self._jaw_target,
                holding=bool(state.holding), body_T_hand=state.body_T_hand, power=self._power,
                estop_level=level, estop_reason=why, standing=self._standing,
                stowed=bool(np.max(np.abs(state.q_arm_rad - np.array(STOW_Q_RAD))) < 0.1))
            self._snapshot = snap
            self._jaw_speed = abs(float(data.qvel[jaw_dof]))

    def _update_statuses(self) -> None:
        snap = self.snapshot()
        opts = self.options
        with self._lock:
            motion = self._motion
            if motion is not None and motion.record.arm_status == IN_PROGRESS:
                rec = motion.record
                if rec.arm_goal_pose is not None:
                    rec.pos_distance_m = float(np.linalg.norm(snap.body_T_hand.translation
                                                              - rec.arm_goal_pose.translation))
                    rec.rot_distance_rad = rotation_angle_rad(snap.body_T_hand.rotation, rec.arm_goal_pose.rotation)
                    reached = rec.pos_distance_m < opts.arm_position_tolerance_m and rec.rot_distance_rad < 0.05
                else:
                    goal = rec.arm_goal_q if rec.arm_goal_q is not None else snap.q_rad
                    reached = float(np.max(np.abs(snap.q_rad - goal))) < opts.arm_joint_tolerance_rad
                if snap.t_robot_s >= rec.arm_end_s and (reached or rec.arm == "stop"):
                    rec.arm_status = COMPLETE
                elif snap.t_robot_s > rec.arm_end_s + opts.stall_after_s:
                    rec.arm_status = STALLED
                    rec.message = rec.message or "the arm did not reach its goal"
            grec = self._gripper_record
            if grec is not None and grec.gripper_status in (IN_PROGRESS, APPLYING_FORCE) and \
                    grec.gripper_target_rad is not None:
                error = abs(snap.jaw_rad - grec.gripper_target_rad)
                if error < 0.03:
                    grec.gripper_status = AT_GOAL
                elif snap.t_robot_s - grec.t_robot_s > 0.3 and self._jaw_speed < 0.05:
                    grec.gripper_status = APPLYING_FORCE  # stopped short of the goal: on an object
            mrec = self._mobility_record
            if mrec is not None and mrec.mobility_status == IN_PROGRESS and snap.t_robot_s >= mrec.mobility_done_s:
                mrec.mobility_status = COMPLETE
                self._standing = mrec.mobility == "stand"
            for rec in self._records.values():
                if rec.full_body == "safe_power_off" and rec.full_body_status == IN_PROGRESS and \
                        snap.power == POWER_OFF:
                    rec.full_body_status = COMPLETE

    # ---- thread-safe API ---------------------------------------------------------------------------------

    def snapshot(self) -> SpotSnapshot:
        """The latest published state.

        Raises:
            CamTeleopError: The physics thread failed (the message says why).
        """
        if self._failure is not None:
            raise CamTeleopError(f"the simulated Spot's physics failed: {self._failure}")
        with self._lock:
            assert self._snapshot is not None, "start() publishes the first snapshot"
            return self._snapshot

    def call(self, fn: Callable[[SimRobot], T], timeout_s: float = 10.0) -> T:
        """Run ``fn(sim)`` in the physics thread (between steps) and return its result.

        Raises:
            CamTeleopError: The robot is not running, or ``fn`` took longer than ``timeout_s``.
        """
        if self._thread is None or self._failure is not None:
            raise CamTeleopError("the simulated Spot is not running")
        fut: concurrent.futures.Future[T] = concurrent.futures.Future()
        self._calls.put((fn, fut))
        self._wake.set()
        try:
            return fut.result(timeout=timeout_s)
        except concurrent.futures.TimeoutError:
            fut.cancel()
            raise CamTeleopError(f"the simulated Spot did not run a request within {timeout_s} s") from None

    def frame_tree(self, snap: SpotSnapshot | None = None) -> dict[str, tuple[str, Pose]]:
        """The kinematic frame tree: child -> (parent, parent_T_child), rooted at ``body``."""
        snap = snap or self.snapshot()
        odom_T_body = self.options.odom_T_body
        body_T_odom = odom_T_body.inverse()
        odom_T_gpe = Pose(translation=np.array([0.0, 0.0, odom_T_body.translation[2] - BODY_HEIGHT_M]))
        wr1_T_hand = Pose(translation=np.array([HAND_OFFSET_FROM_WR1_M, 0.0, 0.0]))
        return {
            "body": ("", Pose()),
            "flat_body": ("body", Pose()),  # the simulated body is level
            "odom": ("body", body_T_odom),
            "vision": ("body", body_T_odom),
            "gpe": ("odom", odom_T_gpe),
            "hand": ("body", snap.body_T_hand),
            "arm0.link_wr1": ("body", snap.body_T_hand @ wr1_T_hand.inverse()),
        }

    def body_T_frame(self, frame: str, snap: SpotSnapshot | None = None) -> Pose:
        """A frame of the tree in the body frame.

        Raises:
            CommandRejectedError: Unknown frame (status "unknown_frame").
        """
        tree = self.frame_tree(snap)
        if frame not in tree:
            raise CommandRejectedError("unknown_frame", f"unknown frame {frame!r}; known: {sorted(tree)}")
        pose = Pose()
        while frame:
            parent, parent_T_child = tree[frame]
            pose = parent_T_child @ pose
            frame = parent
        return pose

    # ---- power and mobility ------------------------------------------------------------------------------

    def request_power(self, on: bool) -> tuple[str, int]:
        """Start powering the motors on or off; returns ("in_progress" | "success" | "estopped", command id)."""
        pid = next(self._ids)
        with self._lock:
            if on and self.estop.level()[0] != LEVEL_NONE:
                return "estopped", pid
            self._power_commands[pid] = ("on" if on else "off", True)
            if on and self._power in (POWER_OFF, POWER_POWERING_OFF):
                self._power, self._power_done_s = POWER_POWERING_ON, self.robot_time_s() + self.options.power_delay_s
            elif not on and self._power in (POWER_ON, POWER_POWERING_ON):
                self._power, self._power_done_s = POWER_POWERING_OFF, self.robot_time_s() + self.options.power_delay_s
        self._wake.set()
        return "in_progress", pid

    def power_feedback(self, pid: int) -> str:
        """Status of a power command: "in_progress", "success", "estopped" or "unknown"."""
        with self._lock:
            if pid not in self._power_commands:
                return "unknown"
            want = self._power_commands[pid][0]
            if want == "on":
                if self._power == POWER_ON:
                    return "success"
                if self.estop.level()[0] != LEVEL_NONE:
                    return "estopped"
                return "in_progress" if self._power == POWER_POWERING_ON else "overridden"
            return "success" if self._power == POWER_OFF else "in_progress"

    # ---- commands ----------------------------------------------------------------------------------------

    def command(self, *, arm: ArmRequest | None = None, gripper_rad: float | None = None,
                mobility: str | None = None, full_body: str | None = None) -> CommandRecord:
        """Accept a robot command (all parts start together).

        Args:
            arm: Arm part.
            gripper_rad: Jaw target (-1.5708 open .. 0 closed).
            mobility: "stand" or "sit".
            full_body: "safe_power_off" or "stop".

        Raises:
            CommandRejectedError: Not powered on, unknown frame, bad values, or nothing to do.
        """
        if arm is None and gripper_rad is None and mobility is None and full_body is None:
            raise CommandRejectedError("invalid_request", "the command is empty")
        snap = self.snapshot()
        if full_body == "safe_power_off":
            rec = self._new_record(snap)
            rec.full_body = full_body
            with self._lock:
                self._records[rec.id] = rec
                for other in (self._motion.record if self._motion else None, self._gripper_record,
                              self._mobility_record):
                    if other is not None:
                        self._override(other, arm=True, gripper=True, mobility=True)
                self._motion = None
            self.request_power(False)
            return rec
        if snap.power != POWER_ON:
            raise CommandRejectedError("not_powered_on", "the motors are off; power them on first"
                                  + (f" (e-stop: {snap.estop_reason})" if snap.estop_reason else ""))
        motion = self._plan_arm(arm, snap) if arm is not None else None
        if arm is not None and arm.kind == "stow" and gripper_rad is None:
            gripper_rad = JAW_CLOSED_RAD  # stowing closes the gripper, as on the robot
        if full_body == "stop" and motion is None:
            motion = self._plan_arm(ArmRequest("stop"), snap)
        rec = motion.record if motion is not None else self._new_record(snap)
        if full_body is not None:
            rec.full_body, rec.full_body_status = full_body, COMPLETE
        if gripper_rad is not None:
            if not math.isfinite(gripper_rad):
                raise CommandRejectedError("invalid_request", f"gripper target {gripper_rad!r} is not finite")
            rec.gripper_target_rad = float(np.clip(gripper_rad, JAW_OPEN_RAD, JAW_CLOSED_RAD))
        if mobility is not None:
            rec.mobility = mobility
            rec.mobility_done_s = snap.t_robot_s + self.options.stand_delay_s
        with self._lock:
            self._records[rec.id] = rec
            if len(self._records) > 2000:  # bounded history for feedback queries
                for old in sorted(self._records)[:1000]:
                    del self._records[old]
            if motion is not None:
                if self._motion is not None:
                    self._override(self._motion.record, arm=True)
                if motion.record.arm_status == IN_PROGRESS:
                    motion.q_path[0] = self._q_ref  # continue from the current reference
                    self._motion = motion
                else:
                    self._motion = None  # rejected goal (stalled / holding item): hold where it is
            if rec.gripper_target_rad is not None:
                if self._gripper_record is not None:
                    self._override(self._gripper_record, gripper=True)
                self._gripper_record = rec
                self._jaw_target = rec.gripper_target_rad
            if mobility is not None:
                if self._mobility_record is not None:
                    self._override(self._mobility_record, mobility=True)
                self._mobility_record = rec
        self._wake.set()
        return rec

    def _new_record(self, snap: SpotSnapshot) -> CommandRecord:
        return CommandRecord(next(self._ids), snap.t_robot_s)

    @staticmethod
    def _override(rec: CommandRecord, *, arm: bool = False, gripper: bool = False, mobility: bool = False) -> None:
        if arm and rec.arm is not None and rec.arm_status == IN_PROGRESS:
            rec.arm_status = OVERRIDDEN
        if gripper and rec.gripper_target_rad is not None and rec.gripper_status == IN_PROGRESS:
            rec.gripper_status = OVERRIDDEN
        if mobility and rec.mobility is not None and rec.mobility_status == IN_PROGRESS:
            rec.mobility_status = OVERRIDDEN

    def _plan_arm(self, arm: ArmRequest, snap: SpotSnapshot) -> _ArmMotion:
        assert self.kinematics is not None
        rec = self._new_record(snap)
        rec.arm = arm.kind
        q_start = snap.q_ref_rad.copy()
        t0 = snap.t_robot_s
        if arm.kind == "cartesian":
            if arm.frame_T_hand is None or arm.duration_s is None:
                raise CommandRejectedError("invalid_request", "an arm pose command needs a pose and a duration")
            if arm.frame not in COMMAND_FRAMES:
                raise CommandRejectedError("unknown_frame", f"frame {arm.frame!r} is not supported; use one of "
                                                       f"{list(COMMAND_FRAMES)}")
            goal = self.body_T_frame(arm.frame, snap) @ arm.frame_T_hand
            rec.arm_goal_pose = goal
            path = self.kinematics.cartesian_path(self.kinematics.fk(q_start), goal, q_start)
            duration = max(float(arm.duration_s), 0.0)
            if path is None:
                rec.arm_status, rec.message = STALLED, f"no IK solution for the hand pose {goal.translation.round(3)}"
                path = np.array([q_start, q_start])
            else:
                rec.arm_goal_q = path[-1]
            return self._finish_plan(rec, t0, duration, path, smooth=False)
        if arm.kind == "joint":
            assert arm.q_goal is not None
            goal_q = np.where(np.isnan(arm.q_goal), snap.q_rad if arm.duration_s is None else q_start, arm.q_goal)
            clipped = np.clip(goal_q, ARM_LOWER_RAD, ARM_UPPER_RAD)
            rec.arm_planner_modified = bool(np.any(clipped != goal_q))
            rec.arm_goal_q = clipped
            duration = arm.duration_s if arm.duration_s is not None else self._untimed(q_start, clipped)
            return self._finish_plan(rec, t0, duration, np.array([q_start, clipped]), smooth=arm.duration_s is None)
        if arm.kind in ("stow", "ready"):
            goal_q = np.array(STOW_Q_RAD if arm.kind == "stow" else READY_Q_RAD)
            rec.arm_goal_q = goal_q
            if arm.kind == "stow" and snap.holding:
                rec.arm_status, rec.message = HOLDING_ITEM, "the gripper holds an item; release it before stowing"
                return self._finish_plan(rec, t0, 0.0, np.array([q_start, q_start]), smooth=False)
            return self._finish_plan(rec, t0, self._untimed(q_start, goal_q), np.array([q_start, goal_q]),
                                     smooth=True)
        if arm.kind == "stop":
            rec.arm_goal_q = snap.q_rad
            return self._finish_plan(rec, t0, 0.0, np.array([snap.q_rad, snap.q_rad]), smooth=False)
        raise CommandRejectedError("unsupported", f"arm command {arm.kind!r} is not supported by the simulated Spot")

    def _untimed(self, q_from: NDArray[np.float64], q_to: NDArray[np.float64]) -> float:
        return max(0.3, 1.5 * float(np.max(np.abs(q_to - q_from))) / self.options.joint_speed_rad_s)

    @staticmethod
    def _finish_plan(rec: CommandRecord, t0: float, duration: float, path: NDArray[np.float64],
                     smooth: bool) -> _ArmMotion:
        rec.arm_end_s = t0 + duration
        return _ArmMotion(rec, t0, duration, np.array(path, dtype=np.float64), smooth)

    def record(self, command_id: int) -> CommandRecord | None:
        """A copy of a command's record, or None for an unknown id."""
        with self._lock:
            rec = self._records.get(command_id)
            return dataclasses.replace(rec) if rec is not None else None

    def arm_done(self, command_id: int) -> str:
        """The arm part's status of a command ("unknown" for an unknown id)."""
        rec = self.record(command_id)
        return rec.arm_status if rec is not None else "unknown"


__all__ = [
    "API_ARM_JOINTS",
    "API_JAW_JOINT",
    "APPLYING_FORCE",
    "AT_GOAL",
    "CANCELLED",
    "COMMAND_FRAMES",
    "COMPLETE",
    "HAND_CAMERA_FRAME",
    "HOLDING_ITEM",
    "IN_PROGRESS",
    "OVERRIDDEN",
    "POWER_OFF",
    "POWER_ON",
    "POWER_POWERING_OFF",
    "POWER_POWERING_ON",
    "STALLED",
    "ArmRequest",
    "CommandRecord",
    "CommandRejectedError",
    "Kinematics",
    "SimSpotOptions",
    "SimulatedSpot",
    "SpotSnapshot",
    "solve_onboard_ik",
]
