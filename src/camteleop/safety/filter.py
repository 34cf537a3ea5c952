"""The safety layer: the only thing that sends commands to a robot.

:class:`SafetyLayer` wraps a :class:`~camteleop.robots.base.RobotBackend` and turns each controller
:class:`~camteleop.types.ArmCommand` (or its absence) into one verified
:class:`~camteleop.robots.base.SafeCommand` per tick, in this order:

1. read the robot (a robot that does not answer: report, send nothing, retry next tick);
2. staleness / deadman: no command, or one older than ``stale_after_s`` -> hold;
3. re-engagement: after no target for longer than ``lost_after_s`` (and at start) the arm holds until
   ``reengage_stable_ticks`` fresh, steady targets arrived, then converges at ``reengage_speed_m_s`` (ramping up
   to the full speed over ``reengage_ramp_s``, so a hand that keeps moving is caught up with), or with a planned
   move when the target is further than ``reengage_plan_distance_m``;
4. workspace clamp (reach sphere, floor and table heights, body keep-out box);
5. speed limits: the IK reference moves at most ``max_linear_speed_m_s`` / ``max_angular_speed_rad_s`` per tick;
6. collision-aware IK step (joint position, speed and acceleration limits, collision avoidance);
7. collision check of the joints about to be sent (and the jaw it will have); NaN or colliding -> rejected;
   a gripper change whose swing has no room is refused on its own: the jaw goes as far as is clear (a jaw beside
   a wall still opens enough to let go) or stays, the arm moves with it, the rest waits for room; an arm that
   something else brought inside a margin (an object dropped against the jaws) may move where no pair gets
   closer (``backing_away``), so it is not frozen there;
8. send.

A hold re-sends the last verified command: the arm settles there and the gripper keeps its target, so a
rejected, stale or missing command never moves the gripper. ``ArmCommand.planned`` asks for an OMPL move
(:mod:`camteleop.safety.planner`) whose samples are checked again as they are sent.

The layer keeps the robot private (``command`` is reachable only through :meth:`SafetyLayer.tick`), counts
every kind of decision (:class:`SafetyCounters`) and logs why, at most once per ``log_interval_s`` per kind.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from camteleop.config import SafetyConfig
from camteleop.errors import InvalidInputError
from camteleop.geometry import Pose, trusted_pose
from camteleop.mjrender import import_mujoco
from camteleop.robots.base import (
    ARM_LOWER_RAD,
    ARM_UPPER_RAD,
    NUM_ARM_JOINTS,
    RobotBackend,
    RobotDisconnectedError,
    RobotError,
    RobotState,
    SafeCommand,
)
from camteleop.robots.scenes import SceneSpec
from camteleop.robots.sim import READY_Q_RAD
from camteleop.safety.collision import CollisionChecker, CollisionReport
from camteleop.safety.ik import RT, CollisionAwareIK
from camteleop.safety.planner import JointPlanner, JointTrajectory
from camteleop.safety.workspace import Workspace
from camteleop.types import ArmCommand

log = logging.getLogger(__name__)

#: Re-seed the IK from the measured joints when they differ from the last command by more than this, radians.
RESYNC_RAD = 0.3
#: A re-engaging arm is "on target" (back to full speed) within this distance, metres.
ON_TARGET_M = 0.02
#: A planned command is "the same target" as a failed plan within these.
SAME_TARGET_M, SAME_TARGET_RAD = 0.02, math.radians(5.0)
#: A planned command replans (or plans at all) only when its goal is further than these from the running plan's
#: goal (from the hand); closer, the collision-aware IK follows (a moving operator would otherwise replan at
#: the camera's rate, and every plan starts and ends at rest).
REPLAN_M, REPLAN_RAD = 0.10, math.radians(20.0)
#: Planned moves slow down near obstacles as IK steps do, but to no less than this share of their timed speed.
PLAN_MIN_SCALE = 0.5
#: Speed checks allow this relative slack for the IK's linearisation.
SPEED_SLACK = 1.02
#: Planned paths keep the IK's collision margins less this, metres.
PLAN_SLACK_M = 0.001


#: A moving jaw's swing is checked at least this often, as a share of its range.
JAW_SWING_STEP = 0.25


def _swing(gripper_from: float, gripper_to: float) -> list[float]:
    """The openings a swing from ``gripper_from`` to ``gripper_to`` is checked at, both ends included."""
    steps = max(1, math.ceil(abs(gripper_to - gripper_from) / JAW_SWING_STEP))
    return [gripper_from + (gripper_to - gripper_from) * k / steps for k in range(steps + 1)]


@dataclass(frozen=True, eq=False)
class SafetyDecision:
    """What the safety layer did in one tick, and why.

    Attributes:
        t_s: The loop time of the tick, seconds.
        action: "follow" (an IK step was sent), "plan" (a planned-move sample was sent), "hold" (the last
            verified command was re-sent or the arm stopped), "none" (the robot did not answer).
        sent: The command the robot accepted (after its own clipping), or None.
        reason: Why, in words.
        target: The target after the workspace clamp (body frame), or None.
        min_clearance_m: Clearance of the configuration sent, or of the one refused when ``rejected`` (capped at
            the checker's report distance; NaN when nothing new was checked).
        clamped_workspace, clamped_speed, clamped_joint_limits: A limit changed the target or the step.
        rejected_collision, rejected_nan: The command was refused and the arm held.
        held_stale, held_no_command, held_reengaging: Why the arm held without refusing anything.
        planning: A planned move is being executed (or was just planned).
        planning_failed: A planned move was asked for and none was found.
        converging: Re-engaging: the arm is still closing in on the target at the limited re-engagement speed
            (after a tracking loss or a planned move), not yet following it.
        ik_failed: The IK found no step that satisfies the constraints.
        gripper_refused: The whole gripper change would collide (the jaw's swing has no room there): the jaw
            moved only as far as is clear, or not at all, and the arm with it; the rest is tried again on the next
            command.
        backing_away: The configuration sent is inside a margin, but the one before was too and no pair got
            closer (something came close to a still arm: it may move out).
        robot_unavailable: The robot did not answer (state or command).
    """

    t_s: float
    action: str
    sent: SafeCommand | None
    reason: str
    target: Pose | None = None
    min_clearance_m: float = math.nan
    clamped_workspace: bool = False
    clamped_speed: bool = False
    clamped_joint_limits: bool = False
    rejected_collision: bool = False
    rejected_nan: bool = False
    held_stale: bool = False
    held_no_command: bool = False
    held_reengaging: bool = False
    planning: bool = False
    planning_failed: bool = False
    converging: bool = False
    ik_failed: bool = False
    gripper_refused: bool = False
    backing_away: bool = False
    robot_unavailable: bool = False

    @property
    def held(self) -> bool:
        """The arm did not move on purpose this tick."""
        return self.action in ("hold", "none")

    @property
    def rejected(self) -> bool:
        """A command was refused."""
        return self.rejected_collision or self.rejected_nan


_COUNTED = ("clamped_workspace", "clamped_speed", "clamped_joint_limits", "rejected_collision", "rejected_nan",
            "held_stale", "held_no_command", "held_reengaging", "planning_failed", "ik_failed", "gripper_refused",
            "backing_away", "robot_unavailable")


@dataclass(frozen=True)
class SafetyCounters:
    """How often each decision was taken (for the demo report).

    Attributes:
        ticks: Ticks run.
        commands_sent: Commands the robot accepted (holds included).
        followed: Ticks that sent an IK step.
        held: Ticks that held the arm (or could not reach the robot).
        planned_moves: Planned moves started.
        min_clearance_m: Smallest clearance among the configurations sent (capped at the report distance).
        Others: one count per :class:`SafetyDecision` flag.
    """

    ticks: int = 0
    commands_sent: int = 0
    followed: int = 0
    held: int = 0
    planned_moves: int = 0
    clamped_workspace: int = 0
    clamped_speed: int = 0
    clamped_joint_limits: int = 0
    rejected_collision: int = 0
    rejected_nan: int = 0
    held_stale: int = 0
    held_no_command: int = 0
    held_reengaging: int = 0
    planning_failed: int = 0
    ik_failed: int = 0
    gripper_refused: int = 0
    backing_away: int = 0
    robot_unavailable: int = 0
    min_clearance_m: float = math.inf

    @property
    def commands_rejected(self) -> int:
        """Commands refused, wholly (collision or non-finite) or their gripper change."""
        return self.rejected_collision + self.rejected_nan + self.gripper_refused

    @property
    def commands_clamped(self) -> int:
        """Ticks where a workspace, speed or joint limit changed the command."""
        return self.clamped_workspace + self.clamped_speed + self.clamped_joint_limits

    def to_dict(self) -> dict[str, float | int]:
        """Plain JSON-ready numbers (the derived totals included)."""
        out: dict[str, float | int] = dataclasses.asdict(self)
        out["commands_rejected"] = self.commands_rejected
        out["commands_clamped"] = self.commands_clamped
        return out


class _RateLimitedLog:
    """Log a message per key at most once per interval, saying how many were suppressed."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(self, key: str, level: int, msg: str, *args: Any) -> None:
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self.interval_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        skipped = self._suppressed.pop(key, 0)
        self._last[key] = now
        if skipped:
            msg += " (%d similar in the last %.1f s)"
            args = (*args, skipped, now - last if last is not None else 0.0)
        log.log(level, msg, *args)


@dataclass
class _Plan:
    trajectory: JointTrajectory
    goal: Pose
    reengage: bool
    gripper: float
    t_s: float = 0.0  # trajectory time reached (it runs slower than the clock where the hand would be too fast)
    clearance_m: float = math.inf  # clearance of the last sample sent (time runs slower near obstacles)


@dataclass
class _State:
    q_cmd: NDArray[np.float64] | None = None
    hand_cmd: RT | None = None  # the hand pose of q_cmd (rotation, position)
    hand_pose: Pose | None = None  # the same as a Pose, once one was built for a command
    dq_prev: NDArray[np.float64] = field(default_factory=lambda: np.zeros(NUM_ARM_JOINTS))
    gripper: float = 0.0
    resync: bool = True
    reread_jaw: bool = True  # the re-seed also takes the measured jaw opening as the gripper's target
    engaged: bool = False
    slow_since_s: float | None = None  # re-engaging since (speed ramps up from reengage_speed_m_s)
    last_target_s: float = -math.inf
    stable: int = 0
    last_target: Pose | None = None
    plan: _Plan | None = None
    failed_goal: Pose | None = None
    failed_s: float = -math.inf


def _finite_pose(pose: Any) -> bool:
    try:
        return bool(np.isfinite(np.asarray(pose.rotation, dtype=np.float64)).all()
                    and np.isfinite(np.asarray(pose.translation, dtype=np.float64)).all())
    except (TypeError, ValueError, AttributeError):
        return False


def _rt(pose: Pose) -> RT:
    return pose.rotation, pose.translation


def _quat_wxyz(rotation: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """Unit quaternion (w >= 0) of a rotation matrix.

    MuJoCo's mju_mat2Quat (C): numpy's small-array calls cost more per tick than the arithmetic.
    """
    quat = np.empty(4)
    import_mujoco().mju_mat2Quat(quat, np.ascontiguousarray(rotation, dtype=np.float64).reshape(9))
    w, x, y, z = quat.tolist()
    return (w, x, y, z) if w >= 0.0 else (-w, -x, -y, -z)


def _quat_angle_rad(w: float, x: float, y: float, z: float) -> float:
    """Rotation angle in [0, pi] of a unit quaternion with w >= 0 (the norm of its rotation vector)."""
    return 2.0 * math.atan2(math.hypot(x, y, z), w)


def _turn_towards(r_from: NDArray[np.float64], r_to: NDArray[np.float64],
                  max_angle_rad: float) -> tuple[NDArray[np.float64], bool]:
    """``r_to``, or ``r_from`` turned towards it about the same axis by ``max_angle_rad`` if it is further.

    Returns:
        The rotation, and whether it was limited.
    """
    w, x, y, z = _quat_wxyz(r_to @ r_from.T)  # the rotation from r_from to r_to, world frame
    if _quat_angle_rad(w, x, y, z) <= max_angle_rad:
        return r_to, False
    k = math.sin(0.5 * max_angle_rad) / math.hypot(x, y, z)
    mat = np.empty(9)
    import_mujoco().mju_quat2Mat(mat, np.array([math.cos(0.5 * max_angle_rad), x * k, y * k, z * k]))
    return mat.reshape(3, 3) @ r_from, True


def _distance(a: RT, b: RT) -> tuple[float, float]:
    """Translation (m) and rotation angle (rad) between two poses."""
    dp = a[1] - b[1]
    return math.sqrt(float(dp @ dp)), _quat_angle_rad(*_quat_wxyz(a[0].T @ b[0]))


def _same_target(a: RT, b: RT, tol_m: float = SAME_TARGET_M, tol_rad: float = SAME_TARGET_RAD) -> bool:
    d, r = _distance(a, b)
    return d <= tol_m and r <= tol_rad


class SafetyLayer:
    """Wraps a robot so that every command it receives is limited, collision-checked and logged.

    Args:
        robot: The backend (connected). The layer is its only caller of ``command``; keep no other reference
            to it in the control loop.
        scene: The scene (a name or :class:`SceneSpec`) the collision model is built from; for a
            :class:`~camteleop.robots.sim.SimRobot` pass ``robot.scene``.
        config: Safety settings.
        planner_seed: OMPL random seed (reproducible plans), or None.
    """

    def __init__(self, robot: RobotBackend, scene: str | SceneSpec, config: SafetyConfig | None = None, *,
                 planner_seed: int | None = None) -> None:
        if not isinstance(robot, RobotBackend):
            raise InvalidInputError(f"robot must be a RobotBackend, got {type(robot).__name__}")
        self.config = config if config is not None else SafetyConfig()
        cfg = self.config
        self.__robot = robot
        self.ik = CollisionAwareIK(scene, cfg)
        self.checker = CollisionChecker(self.ik.collision.scene, margin_m=cfg.check_margin_m,
                                        report_distance_m=max(cfg.detection_distance_m, 2 * cfg.check_margin_m))
        # Planned paths keep the IK's clearances (less a hair, so a start the IK left at its margin is valid);
        # the looser check margin only guards against what the IK's linearisation lets through.
        self.plan_checker = CollisionChecker(
            self.ik.collision.scene, margin_m=cfg.collision_margin_m - PLAN_SLACK_M,
            self_margin_m=cfg.self_collision_margin_m - PLAN_SLACK_M,
            report_distance_m=max(cfg.detection_distance_m, 2 * cfg.check_margin_m))
        #: Every model that must know the objects' poses and the allowed contacts.
        self._scene_models = (self.ik, self.checker, self.plan_checker)
        self.planner = JointPlanner(self.plan_checker, cfg, seed=planner_seed)
        # The joints about to be sent are checked on the IK's model when the checker can judge its contacts:
        # the same check at the same margins, and the next IK step from those joints reuses the contacts.
        self._evaluate = self.ik.evaluate if self.checker.can_judge(self.ik.collision) else None
        self.workspace = Workspace(cfg, self.ik.collision.scene)
        self.dt_s = 1.0 / cfg.rate_hz
        self._s = _State()
        self._counts: dict[str, int] = {f.name: 0 for f in dataclasses.fields(SafetyCounters)
                                        if f.name != "min_clearance_m"}
        self._min_clearance = math.inf
        self._log = _RateLimitedLog(cfg.log_interval_s)
        self._state: RobotState | None = None
        self._last_decision: SafetyDecision | None = None

    # ---- scene ------------------------------------------------------------------------------------------

    @property
    def scene(self) -> SceneSpec:
        """The scene the collision model was built from."""
        return self.ik.collision.scene

    def set_object_pose(self, name: str, body_T_object: Pose) -> None:
        """Tell the collision models where an object is now (body frame)."""
        for model in self._scene_models:
            model.set_object_pose(name, body_T_object)

    def set_allowed_contacts(self, object_names: Iterable[str]) -> None:
        """Objects the arm may touch: the grasp target while grasping, the held object (others stay obstacles)."""
        names = tuple(object_names)
        for model in self._scene_models:
            model.set_excluded_objects(names)
        log.debug("safety: contacts allowed with %s", list(names) or "nothing")

    def resync(self) -> None:
        """Re-read the robot's joints and jaw on the next tick (after the robot was moved by something else).

        The re-seeds the layer makes by itself (an arm lagging its commands, a robot that did not answer) keep
        the gripper's target.
        """
        self._s.resync = self._s.reread_jaw = True

    # ---- reporting --------------------------------------------------------------------------------------

    @property
    def counters(self) -> SafetyCounters:
        """A snapshot of the decision counts."""
        return SafetyCounters(**self._counts, min_clearance_m=self._min_clearance)

    @property
    def robot_state(self) -> RobotState | None:
        """The last state read from the robot."""
        return self._state

    @property
    def last_decision(self) -> SafetyDecision | None:
        """The previous tick's decision."""
        return self._last_decision

    def _finish(self, decision: SafetyDecision) -> SafetyDecision:
        c = self._counts
        c["ticks"] += 1
        for name in _COUNTED:
            if getattr(decision, name):
                c[name] += 1
        if decision.held:
            c["held"] += 1
        if decision.action == "follow":
            c["followed"] += 1
        if decision.sent is not None:
            c["commands_sent"] += 1
        if math.isfinite(decision.min_clearance_m) and not decision.rejected:  # a refused one was not sent
            self._min_clearance = min(self._min_clearance, decision.min_clearance_m)
        self._last_decision = decision
        return decision

    # ---- sending ----------------------------------------------------------------------------------------

    def _send(self, cmd: SafeCommand) -> tuple[SafeCommand | None, str]:
        try:
            return self.__robot.command(cmd), ""
        except RobotDisconnectedError as exc:
            self._s.resync = True
            return None, f"robot not answering: {exc}"
        except RobotError as exc:
            self._s.resync = True
            return None, f"robot refused the command: {exc}"

    def _hold(self, now_s: float, reason: str, **flags: Any) -> SafetyDecision:
        """Re-send the last verified command (gripper unchanged), or stop the arm where it is."""
        s = self._s
        s.dq_prev = np.zeros(NUM_ARM_JOINTS)
        sent: SafeCommand | None = None
        if s.q_cmd is not None:
            sent, err = self._send(SafeCommand(s.q_cmd, s.gripper, now_s, s.hand_pose, reason=f"hold: {reason}"))
        else:
            try:
                self.__robot.stop()
                err = ""
            except RobotError as exc:
                err = f"robot not answering: {exc}"
        if err:
            flags["robot_unavailable"] = True
            reason = f"{reason}; {err}"
        return self._finish(SafetyDecision(now_s, "hold", sent, reason, **flags))

    # ---- the tick ---------------------------------------------------------------------------------------

    def tick(self, cmd: ArmCommand | None, now_s: float) -> SafetyDecision:
        """Run one safety tick: read the robot, vet ``cmd`` (None = nothing new) and send one command.

        Args:
            cmd: The controller's latest command, or None.
            now_s: The loop's clock, seconds (the same clock as ``cmd.t_s``).

        Returns:
            What was done and why. Never raises for robot faults or bad commands.
        """
        cfg = self.config
        s = self._s
        try:
            state = self.__robot.state()
        except RobotError as exc:  # RobotDisconnectedError included
            s.resync, s.engaged, s.plan = True, False, None
            self._log("robot", logging.WARNING, "safety: robot unavailable, nothing sent: %s", exc)
            return self._finish(SafetyDecision(now_s, "none", None, f"robot unavailable: {exc}",
                                               robot_unavailable=True))
        self._state = state
        if s.resync or s.q_cmd is None or float(np.abs(state.q_arm_rad - s.q_cmd).max()) > RESYNC_RAD:
            if s.q_cmd is not None and not s.resync:
                self._log("resync", logging.WARNING, "safety: the arm is %.2f rad from its command; re-seeding "
                          "from the measured joints", float(np.max(np.abs(state.q_arm_rad - s.q_cmd))))
            s.q_cmd = state.q_arm_rad.copy()
            s.hand_cmd, s.hand_pose = self.ik.hand_rt(s.q_cmd, state.gripper_open_fraction), None
            if s.reread_jaw:
                # Otherwise the gripper keeps its target: jaws stopped on a held object measure open, and that
                # opening as the target would squeeze nothing (the object slips out).
                s.gripper = state.gripper_open_fraction
            s.dq_prev = np.zeros(NUM_ARM_JOINTS)
            s.resync, s.reread_jaw, s.plan = False, False, None

        # Deadman / staleness.
        if cmd is None:
            s.plan = None
            self._log("none", logging.INFO, "safety: no command; holding")
            return self._hold(now_s, "no command", held_no_command=True)
        age = now_s - cmd.t_s
        if not math.isfinite(age) or age > cfg.stale_after_s or age < -cfg.stale_after_s:
            s.plan = None
            self._log("stale", logging.WARNING, "safety: stale command (%.3f s old, limit %.3f s); holding", age,
                      cfg.stale_after_s)
            return self._hold(now_s, f"stale command ({age:.3f} s old)", held_stale=True)
        target = cmd.body_T_hand_target
        if target is not None and not _finite_pose(target):
            self._log("nan", logging.WARNING, "safety: non-finite target rejected; holding")
            return self._hold(now_s, "rejected: non-finite target", rejected_nan=True)
        if cmd.gripper_open_fraction is not None and not (
                math.isfinite(cmd.gripper_open_fraction) and 0.0 <= cmd.gripper_open_fraction <= 1.0):
            self._log("nan", logging.WARNING, "safety: bad gripper opening %r rejected; holding",
                      cmd.gripper_open_fraction)
            return self._hold(now_s, "rejected: bad gripper opening", rejected_nan=True)

        if target is None:
            return self._hold_arm_move_gripper(cmd, now_s)

        # Re-engagement after a loss.
        if now_s - s.last_target_s > cfg.lost_after_s and s.engaged:
            s.engaged, s.plan = False, None
            self._log("lost", logging.INFO, "safety: no target for %.1f s; re-engaging carefully",
                      now_s - s.last_target_s)
        s.last_target_s = now_s
        clamp = self.workspace.clamp(target)
        goal = clamp.body_T_hand
        flags: dict[str, Any] = {"clamped_workspace": bool(clamp.clamped)}
        if clamp.clamped:
            self._log("workspace", logging.INFO, "safety: target outside the workspace (%s), moved %.3f m",
                      ",".join(clamp.clamped), clamp.shift_m)
        if not s.engaged:
            jump = (math.inf if s.last_target is None
                    else float(np.linalg.norm(goal.translation - s.last_target.translation)))
            s.stable = s.stable + 1 if jump <= cfg.reengage_jump_m else 1
            s.last_target = goal
            if s.stable < cfg.reengage_stable_ticks:
                return self._hold(now_s, f"re-engaging: target steady for {s.stable}/{cfg.reengage_stable_ticks} "
                                         "ticks", held_reengaging=True, target=goal, **flags)
            s.engaged, s.stable, s.last_target = True, 0, None
            assert s.hand_cmd is not None
            far = _distance(s.hand_cmd, _rt(goal))[0] > cfg.reengage_plan_distance_m
            self._log("engage", logging.INFO, "safety: tracking steady; re-engaging %s",
                      "with a planned move" if far else "at limited speed")
            if far:
                return self._start_plan(cmd, goal, now_s, reengage=True, flags=flags)
            s.slow_since_s = now_s

        if s.plan is not None:
            if cmd.planned and not s.plan.reengage and not _same_target(_rt(s.plan.goal), _rt(goal), REPLAN_M,
                                                                         REPLAN_RAD):
                return self._start_plan(cmd, goal, now_s, reengage=False, flags=flags)
            return self._continue_plan(now_s, goal, flags)
        if cmd.planned:
            assert s.hand_cmd is not None
            if not _same_target(s.hand_cmd, _rt(goal), REPLAN_M, REPLAN_RAD):
                return self._start_plan(cmd, goal, now_s, reengage=False, flags=flags)
        return self._follow(cmd, goal, now_s, flags)

    # ---- tick parts -------------------------------------------------------------------------------------

    def _jaw_ok(self, q: NDArray[np.float64], gripper_from: float, gripper_to: float) -> CollisionReport:
        """Check ``q`` with the jaw at its target and, if it moves, along the way (:func:`_swing`).

        A configuration inside a margin passes when it backs away from the last one sent
        (:meth:`~camteleop.safety.collision.CollisionChecker.check_move`).
        """
        q_from = self._s.q_cmd
        assert q_from is not None
        report = self.checker.check(q, gripper_to, evaluate=self._evaluate)
        if not report.ok:
            report = self.checker.check_move(q_from, gripper_from, report, q, gripper_to)
        if not report.ok or abs(gripper_to - gripper_from) < 1e-6:
            return report
        for jaw in _swing(gripper_from, gripper_to)[:-1]:  # the target was checked above
            mid = self._jaw_at(q, gripper_from, jaw)
            if not mid.ok:
                return mid
        if report.backing_away:
            self._log("backing", logging.WARNING, "safety: the arm is already too close (%s); accepting moves that "
                      "do not get closer", report.reason)
        return report

    def _jaw_reach(self, q: NDArray[np.float64], gripper_from: float, gripper_to: float) -> float:
        """The farthest opening towards ``gripper_to`` that the jaw reaches clear at ``q``.

        Walks :meth:`_jaw_ok`'s steps, then halves the step that failed three times (to 1/32 of the range).
        ``gripper_from`` when even the jaw as it is has no room. Called once :meth:`_jaw_ok` has refused the
        whole change: a jaw that cannot open fully beside a wall still opens far enough to let go of what it holds.
        """
        def clear(jaw: float) -> bool:
            return self._jaw_at(q, gripper_from, jaw).ok

        reach = gripper_from
        for k, jaw in enumerate(_swing(gripper_from, gripper_to)):  # k = 0: the jaw as it is, at q
            if not clear(jaw):
                if k == 0:
                    return gripper_from
                lo, hi = reach, jaw
                for _ in range(3):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if clear(mid) else (lo, mid)
                return lo
            reach = jaw
        return reach

    def _jaw_at(self, q: NDArray[np.float64], gripper_from: float, jaw: float) -> CollisionReport:
        """``q`` with the jaw at ``jaw``, or a way out when the last command sent was already too close."""
        q_from = self._s.q_cmd
        assert q_from is not None
        report = self.checker.check(q, jaw)
        return report if report.ok else self.checker.check_move(q_from, gripper_from, report, q, jaw)

    def _checked_hand_rt(self) -> RT:
        """``body_T_hand`` of the joints :meth:`_jaw_ok` checked last (at the jaw's target)."""
        if self._evaluate is None:
            return self.checker.hand_rt()
        return self.ik.collision.hand_rt(self.ik.configuration.data)

    def _hold_arm_move_gripper(self, cmd: ArmCommand, now_s: float) -> SafetyDecision:
        """A fresh command without a target: hold the arm; change the gripper if asked and if it is clear."""
        s = self._s
        s.plan = None
        want = cmd.gripper_open_fraction
        if want is None or s.q_cmd is None or abs(want - s.gripper) < 1e-9:
            return self._hold(now_s, cmd.reason or "the command holds")
        report = self._jaw_ok(s.q_cmd, s.gripper, want)
        if not report.ok:
            reach = self._jaw_reach(s.q_cmd, s.gripper, want)
            if reach == s.gripper:
                self._log("collision", logging.WARNING, "safety: gripper change rejected: %s", report.reason)
                return self._hold(now_s, f"rejected: gripper change collides ({report.reason})",
                                  rejected_collision=True, min_clearance_m=report.min_distance_m)
            flags: dict[str, Any] = {}
            s.gripper = self._refuse_gripper(report, flags, reach)
            return self._hold(now_s, f"gripper moved part of the way ({report.reason})", **flags)
        s.gripper = want
        return self._hold(now_s, cmd.reason or "the command holds; gripper changed",
                          min_clearance_m=report.min_distance_m, backing_away=report.backing_away)

    def _refuse_gripper(self, report: CollisionReport, flags: dict[str, Any], reach: float | None = None) -> float:
        """The jaw's swing has no room (``report``): keep it as it is, or move it to ``reach``; returns the opening.

        The arm still moves (so the operator can make room); the rest of the change is tried again with the next
        command.
        """
        kept = self._s.gripper
        if reach is None or reach == kept:
            self._log("gripper", logging.WARNING, "safety: gripper change refused (%s); the arm moves with the "
                      "gripper as it was", report.reason)
        else:
            self._log("gripper", logging.WARNING, "safety: gripper change refused (%s); the jaw goes only as far "
                      "as is clear, %.2f -> %.2f", report.reason, kept, reach)
            kept = reach
        flags["gripper_refused"] = True
        return kept

    def _rate_limit(self, goal: Pose, mode: str, speed_m_s: float) -> tuple[RT, bool]:
        """Move the reference from the commanded hand pose towards the goal by at most one tick of speed."""
        s = self._s
        assert s.hand_cmd is not None
        cur_rot, cur_p = s.hand_cmd
        limited = False
        dp = goal.translation - cur_p
        dist = math.sqrt(float(dp @ dp))
        step = speed_m_s * self.dt_s
        if dist > step:
            dp, limited = dp * (step / dist), True
        if mode == "position":
            rot = cur_rot
        else:
            rot, turned = _turn_towards(cur_rot, goal.rotation, self.config.max_angular_speed_rad_s * self.dt_s)
            limited = limited or turned
        return (rot, cur_p + dp), limited

    def _follow(self, cmd: ArmCommand, goal: Pose, now_s: float, flags: dict[str, Any]) -> SafetyDecision:
        cfg = self.config
        s = self._s
        assert s.q_cmd is not None and s.hand_cmd is not None
        mode = cmd.track_orientation
        speed = cfg.max_linear_speed_m_s
        if s.slow_since_s is not None:
            ramp = (now_s - s.slow_since_s) / cfg.reengage_ramp_s if cfg.reengage_ramp_s > 0 else 1.0
            if ramp >= 1.0 or float(np.linalg.norm(goal.translation - s.hand_cmd[1])) < ON_TARGET_M:
                s.slow_since_s = None
            else:
                speed = cfg.reengage_speed_m_s + (cfg.max_linear_speed_m_s - cfg.reengage_speed_m_s) * max(0.0, ramp)
        flags["converging"] = s.slow_since_s is not None
        speed *= self.ik.last_speed_scale
        ref, limited = self._rate_limit(goal, mode, speed)
        flags["clamped_speed"] = limited
        gripper = s.gripper if cmd.gripper_open_fraction is None else cmd.gripper_open_fraction
        if gripper != s.gripper:
            swing = self._jaw_ok(s.q_cmd, s.gripper, gripper)
            if not swing.ok:
                gripper = self._refuse_gripper(swing, flags, self._jaw_reach(s.q_cmd, s.gripper, gripper))
        measured = self._state
        step = self.ik.step(s.q_cmd, gripper, ref, mode, s.dq_prev,
                            q_measured_rad=None if measured is None else measured.q_arm_rad,
                            jaw_measured_fraction=None if measured is None else measured.gripper_open_fraction)
        if not step.solved:
            self._log("ik", logging.WARNING, "safety: IK found no safe step (closest %s at %.1f mm); holding",
                      step.closest, step.min_distance_m * 1000)
            return self._hold(now_s, "IK found no safe step", ik_failed=True, target=goal, **flags)
        q_new = step.q_arm_rad
        if not np.isfinite(q_new).all():
            self._log("nan", logging.ERROR, "safety: IK returned non-finite joints; holding")
            return self._hold(now_s, "rejected: non-finite joints from the IK", rejected_nan=True, target=goal,
                              **flags)
        clipped = q_new.clip(ARM_LOWER_RAD, ARM_UPPER_RAD)
        if not (clipped == q_new).all():
            flags["clamped_joint_limits"] = True
            q_new = clipped
        report = self._jaw_ok(q_new, s.gripper, gripper)
        if not report.ok and gripper != s.gripper:
            kept = self._jaw_ok(q_new, s.gripper, s.gripper)
            if kept.ok:
                gripper, report = self._refuse_gripper(report, flags), kept
        if not report.ok:
            self._log("collision", logging.WARNING, "safety: command rejected: %s", report.reason)
            return self._hold(now_s, f"rejected: {report.reason}", rejected_collision=True, target=goal,
                              min_clearance_m=report.min_distance_m, **flags)
        hand = self._checked_hand_rt()
        # The IK is linearised: verify the hand's actual displacement and shrink the step if it is too fast.
        dp, dr = _distance(s.hand_cmd, hand)
        ratio = max(dp / (speed * self.dt_s), dr / (cfg.max_angular_speed_rad_s * self.dt_s))
        if ratio > SPEED_SLACK:
            q_new = s.q_cmd + (q_new - s.q_cmd) / ratio
            report = self._jaw_ok(q_new, s.gripper, gripper)
            if not report.ok:
                return self._hold(now_s, f"rejected: {report.reason}", rejected_collision=True, target=goal,
                                  min_clearance_m=report.min_distance_m, **flags)
            hand = self._checked_hand_rt()
            flags["clamped_speed"] = True
        flags["backing_away"] = report.backing_away
        clamped = tuple(name for name, key in (("workspace", "clamped_workspace"), ("speed", "clamped_speed"),
                                               ("joint_limits", "clamped_joint_limits")) if flags.get(key))
        hand_pose = trusted_pose(*hand)  # MuJoCo's forward kinematics of the checked joints
        sent, err = self._send(SafeCommand(q_new, gripper, now_s, hand_pose, clamped, cmd.reason or "follow"))
        if sent is None:
            self._log("robot", logging.WARNING, "safety: %s", err)
            return self._finish(SafetyDecision(now_s, "none", None, err, goal, report.min_distance_m,
                                               robot_unavailable=True, **flags))
        s.dq_prev = np.asarray(sent.q_arm_rad, dtype=np.float64) - s.q_cmd
        s.q_cmd = np.asarray(sent.q_arm_rad, dtype=np.float64).copy()
        s.hand_cmd, s.hand_pose, s.gripper = hand, hand_pose, gripper
        return self._finish(SafetyDecision(now_s, "follow", sent, "follow", goal, report.min_distance_m, **flags))

    def _goal_joints(self, goal: Pose, mode: str, gripper: float) -> tuple[NDArray[np.float64] | None, str]:
        """A collision-free joint configuration reaching ``goal``: collision-aware IK first, then other seeds."""
        s = self._s
        assert s.q_cmd is not None
        sol = self.ik.solve(goal, s.q_cmd, gripper, mode, tol_m=0.005, tol_rad=math.radians(2.0))
        if sol.converged and self.checker.check(sol.q_arm_rad, gripper).ok:
            return np.asarray(sol.q_arm_rad), ""
        # The way there may be blocked (that is what the planner is for): solve without obstacles from a few
        # seeds and keep the valid solution nearest to the current joints.
        best: NDArray[np.float64] | None = None
        for seed in (s.q_cmd, np.asarray(READY_Q_RAD)):
            cand = self.ik.solve(goal, seed, gripper, mode, tol_m=0.005, tol_rad=math.radians(2.0),
                                 avoid_collisions=False)
            if cand.converged and self.checker.check(cand.q_arm_rad, gripper).ok and (
                    best is None or np.linalg.norm(cand.q_arm_rad - s.q_cmd) < np.linalg.norm(best - s.q_cmd)):
                best = np.asarray(cand.q_arm_rad)
        if best is not None:
            return best, ""
        return None, (f"no collision-free joints reach the target (best IK error {sol.position_error_m * 1000:.0f} mm, "
                      f"closest {sol.min_distance_m * 1000:.0f} mm)")

    def _start_plan(self, cmd: ArmCommand, goal: Pose, now_s: float, *, reengage: bool,
                    flags: dict[str, Any]) -> SafetyDecision:
        cfg = self.config
        s = self._s
        assert s.q_cmd is not None
        s.plan = None
        if (s.failed_goal is not None and now_s - s.failed_s < cfg.plan_retry_s
                and _same_target(_rt(s.failed_goal), _rt(goal))):
            if reengage:
                s.slow_since_s = now_s
                return self._follow(cmd, goal, now_s, flags)
            return self._hold(now_s, "planned move failed recently; waiting before replanning", planning_failed=True,
                              target=goal, **flags)
        gripper = s.gripper if cmd.gripper_open_fraction is None else cmd.gripper_open_fraction
        q_goal, why = self._goal_joints(goal, cmd.track_orientation, gripper)
        result = None
        if q_goal is not None:
            result = self.planner.plan(s.q_cmd, q_goal, gripper)
            if result.ok and abs(gripper - s.gripper) > 1e-6:
                assert result.trajectory is not None
                for wp_a, wp_b in zip(result.trajectory.waypoints_rad[:-1], result.trajectory.waypoints_rad[1:],
                                      strict=True):  # the jaw moves during the move: check the old opening too
                    if not self.checker.check_segment(wp_a, wp_b, s.gripper, self.planner.check_step_rad).ok:
                        why = "the path collides with the jaw at its current opening"
                        result = None
                        break
            elif not result.ok:
                why = result.reason
        if result is None or result.trajectory is None:
            s.failed_goal, s.failed_s = goal, now_s
            if reengage:
                # Re-engaging: the collision-aware IK at the re-engagement speed is no lunge either.
                self._log("plan", logging.WARNING, "safety: planned re-engagement failed (%s); converging at "
                          "limited speed instead", why)
                s.slow_since_s = now_s
                flags["planning_failed"] = True
                return self._follow(cmd, goal, now_s, flags)
            self._log("plan", logging.WARNING, "safety: planned move failed: %s; holding", why)
            return self._hold(now_s, f"planned move failed: {why}", planning_failed=True, target=goal, **flags)
        self._counts["planned_moves"] += 1
        self._log("plan", logging.INFO, "safety: planned move: %d waypoints, %.2f s, planned in %.0f ms",
                  len(result.trajectory.waypoints_rad), result.trajectory.duration_s, result.planning_time_s * 1e3)
        s.plan = _Plan(result.trajectory, goal, reengage, gripper)
        return self._continue_plan(now_s, goal, flags)

    def _plan_step(self, plan: _Plan) -> tuple[float, NDArray[np.float64]]:
        """The next trajectory sample, one tick on, or less where the hand would exceed its speed limits.

        The trajectory is timed in joint space; near full extension a joint speed moves the hand fast, so time
        runs slower there (the path, and so its collision check, is unchanged). Near obstacles it runs slower
        as the IK's steps do (servos lag less behind a slow command, so the arm itself keeps to the checked path).
        """
        cfg, s = self.config, self._s
        assert s.hand_cmd is not None
        step_m, step_rad = cfg.max_linear_speed_m_s * self.dt_s, cfg.max_angular_speed_rad_s * self.dt_s
        dt = self.dt_s * max(PLAN_MIN_SCALE, self.ik.speed_scale(plan.clearance_m - cfg.collision_margin_m))
        for _ in range(3):  # the hand's displacement is nearly linear in dt: this converges at once
            t = min(plan.t_s + dt, plan.trajectory.duration_s)
            q = np.asarray(plan.trajectory.sample(t))
            dp, dr = _distance(s.hand_cmd, self.ik.hand_rt(q, plan.gripper))
            ratio = max(dp / step_m, dr / step_rad)
            if ratio <= 1.0:
                break
            dt *= 0.98 / ratio
        return t, q

    def _continue_plan(self, now_s: float, goal: Pose, flags: dict[str, Any]) -> SafetyDecision:
        s = self._s
        plan = s.plan
        assert plan is not None and s.q_cmd is not None
        t, q = self._plan_step(plan)
        report = self._jaw_ok(q, s.gripper, plan.gripper)
        if not report.ok:
            s.plan = None
            self._log("collision", logging.WARNING, "safety: planned sample rejected: %s", report.reason)
            return self._hold(now_s, f"rejected planned sample: {report.reason}", rejected_collision=True,
                              target=goal, min_clearance_m=report.min_distance_m, **flags)
        hand = self._checked_hand_rt()
        hand_pose = trusted_pose(*hand)  # MuJoCo's forward kinematics of the checked joints
        sent, err = self._send(SafeCommand(q, plan.gripper, now_s, hand_pose, reason="planned move"))
        if sent is None:
            s.plan = None
            return self._finish(SafetyDecision(now_s, "none", None, err, goal, report.min_distance_m,
                                               robot_unavailable=True, **flags))
        s.q_cmd, s.gripper = np.asarray(sent.q_arm_rad, dtype=np.float64).copy(), plan.gripper
        s.hand_cmd, s.hand_pose = hand, hand_pose
        s.dq_prev = np.zeros(NUM_ARM_JOINTS)  # the trajectory rests at its waypoints and at its end
        plan.t_s = t
        plan.clearance_m = report.min_distance_m
        done = t >= plan.trajectory.duration_s
        if done:
            s.plan = None
            s.slow_since_s = now_s if plan.reengage else None  # catch up with a moving operator gently
        return self._finish(SafetyDecision(now_s, "plan", sent, "planned move" + (" (done)" if done else ""), goal,
                                           report.min_distance_m, planning=True, backing_away=report.backing_away,
                                           **flags))


__all__ = ["SafetyCounters", "SafetyDecision", "SafetyLayer"]
