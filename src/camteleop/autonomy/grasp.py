"""The semi-autonomous grasp: plan a top-down grasp from what the hand camera sees, then run it stage by stage.

Stages, each with its own timeout (nothing can hang); any failure ends the routine and hands control back::

    APPROACH  planned move to the pre-grasp pose above the object, jaw open
    DESCEND   straight down to the grasp pose, jaw open
    CLOSE     close the jaw and wait for it to settle
    VERIFY    the jaw stopped on something (did not close fully) and the robot reports holding
    LIFT      straight up by ``lift_m``; still holding at the top -> SUCCEEDED

The routine only produces :class:`~camteleop.types.ArmCommand` targets and reads
:class:`~camteleop.robots.base.RobotState`; the safety layer turns every command into verified joints.

Grasp geometry (body frame, z up): the gripper points down (hand x = -z); the hand's z axis (towards the
moving jaw) points along the approach direction ``yaw`` (from the shoulder to the object, so the arm
reaches straight); the fixed jaw's contact surface lies on the hand's x axis, so the hand sits half the
object's width plus a clearance on the near side of the object's axis.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from camteleop.autonomy.detection import Detection
from camteleop.config import GraspConfig
from camteleop.control.shared import GraspStatus
from camteleop.errors import InvalidInputError
from camteleop.geometry import FloatArray, Pose, rotation_angle_rad
from camteleop.robots.base import SPOT_ARM_JOINTS, RobotState
from camteleop.types import ArmCommand, CommandSource, ControlMode, Intrinsics

log = logging.getLogger(__name__)

#: The arm's shoulder (sh0 axis origin) in the body frame, metres.
SHOULDER_BODY_M = np.array(SPOT_ARM_JOINTS[0].origin_m)
UP = np.array([0.0, 0.0, 1.0])


def shoulder_yaw_rad(p_body: FloatArray) -> float:
    """Heading of a body-frame point seen from the shoulder (the yaw of a top-down grasp that reaches out to it)."""
    return float(np.arctan2(p_body[1] - SHOULDER_BODY_M[1], p_body[0] - SHOULDER_BODY_M[0]))


@dataclass(frozen=True)
class ObjectModel:
    """What the grasp needs to know about a class of object.

    Attributes:
        width_m: Width the jaws close on.
        grasp_below_top_m: Depth below the object's top where the fingers close.
    """

    width_m: float
    grasp_below_top_m: float


#: Known objects, by detector class (the simulation's labels and their COCO counterparts).
OBJECT_MODELS: dict[str, ObjectModel] = {
    "chips_can": ObjectModel(0.075, 0.045),
    "bottle": ObjectModel(0.034, 0.03),
    "cup": ObjectModel(0.08, 0.04),
    "block": ObjectModel(0.05, 0.01),
}


class GraspStage(enum.StrEnum):
    """Where the routine is."""

    IDLE = "idle"
    APPROACH = "approach"
    DESCEND = "descend"
    CLOSE = "close"
    VERIFY = "verify"
    LIFT = "lift"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    ABORTED = "aborted"


@dataclass(frozen=True)
class GraspPlan:
    """The three poses of a top-down grasp, in the body frame."""

    object_name: str
    body_T_pregrasp: Pose
    body_T_grasp: Pose
    body_T_lift: Pose


@dataclass(frozen=True)
class ObjectEstimate:
    """An object located from the hand camera: the top of its axis, in the body frame."""

    label: str
    p_top_body: FloatArray
    n_points: int


def topdown_hand(p_body: FloatArray, yaw_rad: float) -> Pose:
    """The hand pose pointing down with its z axis (the moving jaw's side) along ``yaw_rad``."""
    x = np.array([0.0, 0.0, -1.0])
    z = np.array([np.cos(yaw_rad), np.sin(yaw_rad), 0.0])
    return Pose(np.column_stack([x, np.cross(z, x), z]), np.asarray(p_body, float))


def plan_topdown_grasp(name: str, p_top_body: FloatArray, model: ObjectModel, cfg: GraspConfig) -> GraspPlan:
    """Plan the grasp of an object whose axis top is at ``p_top_body``."""
    p_top = np.asarray(p_top_body, float)
    if p_top.shape != (3,) or not np.all(np.isfinite(p_top)):
        raise InvalidInputError(f"object top must be 3 finite numbers, got {p_top_body!r}")
    yaw = shoulder_yaw_rad(p_top)
    radial = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    p_grasp = p_top - model.grasp_below_top_m * UP - radial * (model.width_m / 2 + cfg.jaw_clearance_m)
    return GraspPlan(name, topdown_hand(p_grasp + cfg.approach_height_m * UP, yaw), topdown_hand(p_grasp, yaw),
                     topdown_hand(p_grasp + cfg.lift_m * UP, yaw))


def locate_object_top(detection: Detection, depth_m: NDArray[np.floating], intrinsics: Intrinsics,
                      body_T_camera: Pose, top_band_m: float = 0.015, min_points: int = 20) -> ObjectEstimate | None:
    """The object's top from its mask's depth points: highest robust z, and the centre of the points near it.

    Returns None without a mask or with too few valid depth points.
    """
    if detection.mask is None:
        return None
    rows, cols = np.nonzero(detection.mask)
    z = depth_m[rows, cols]
    ok = np.isfinite(z) & (z > 0.05)
    if int(ok.sum()) < min_points:
        return None
    rows, cols, z = rows[ok], cols[ok], z[ok].astype(np.float64)
    p_camera = np.column_stack([(cols - intrinsics.cx) / intrinsics.fx * z, (rows - intrinsics.cy) / intrinsics.fy * z,
                                z])
    p_body = body_T_camera.apply(p_camera)
    top_z = float(np.percentile(p_body[:, 2], 95))
    top = p_body[p_body[:, 2] > top_z - top_band_m]
    centre = np.median(top[:, :2], axis=0)
    return ObjectEstimate(detection.class_name, np.array([centre[0], centre[1], top_z]), len(p_body))


class GraspRoutine:
    """Runs one grasp plan at a time; call :meth:`step` every control tick.

    Args:
        cfg: Tolerances and per-stage timeouts.
    """

    def __init__(self, cfg: GraspConfig) -> None:
        self.cfg = cfg
        self.stage = GraspStage.IDLE
        self.plan: GraspPlan | None = None
        self.reason = ""
        self._stage_t0_s = 0.0
        self.history: list[tuple[float, str, str]] = []

    @property
    def status(self) -> GraspStatus:
        """The routine as the shared controller sees it."""
        return {GraspStage.IDLE: GraspStatus.IDLE, GraspStage.SUCCEEDED: GraspStatus.SUCCEEDED,
                GraspStage.FAILED: GraspStatus.FAILED, GraspStage.ABORTED: GraspStatus.ABORTED}.get(
                    self.stage, GraspStatus.RUNNING)

    @property
    def running(self) -> bool:
        """Whether a grasp is in progress."""
        return self.status is GraspStatus.RUNNING

    def start(self, plan: GraspPlan, t_s: float) -> None:
        """Begin a grasp (replacing any finished one)."""
        self.plan = plan
        self.reason = ""
        self._enter(GraspStage.APPROACH, t_s, f"grasp {plan.object_name}")

    def abort(self, t_s: float, why: str = "operator abort") -> None:
        """Stop a running grasp; the gripper keeps its state."""
        if self.running:
            self.reason = why
            self._enter(GraspStage.ABORTED, t_s, why)

    def fail(self, t_s: float, why: str) -> None:
        """End the grasp as failed (also used by the caller when planning fails)."""
        self.reason = why
        self._enter(GraspStage.FAILED, t_s, why)

    def step(self, state: RobotState, t_s: float) -> ArmCommand | None:
        """Advance the stage machine and return this tick's command (None when not running)."""
        if not self.running or self.plan is None:
            return None
        cfg, plan = self.cfg, self.plan
        elapsed = t_s - self._stage_t0_s
        timeouts = {GraspStage.APPROACH: cfg.approach_timeout_s, GraspStage.DESCEND: cfg.move_timeout_s,
                    GraspStage.LIFT: cfg.move_timeout_s}
        if self.stage in timeouts and elapsed > timeouts[self.stage]:
            self.fail(t_s, f"{self.stage.value} did not reach its pose within {timeouts[self.stage]:.1f} s")
            return None
        if self.stage is GraspStage.APPROACH:
            if self._reached(state, plan.body_T_pregrasp, cfg.approach_tolerance_m):
                self._enter(GraspStage.DESCEND, t_s, "at pre-grasp")
            return self._command(plan.body_T_pregrasp, 1.0, t_s, planned=True)
        if self.stage is GraspStage.DESCEND:
            if self._reached(state, plan.body_T_grasp, cfg.position_tolerance_m):
                self._enter(GraspStage.CLOSE, t_s, "at grasp pose")
            return self._command(plan.body_T_grasp, 1.0, t_s)
        if self.stage is GraspStage.CLOSE:
            if elapsed >= cfg.close_s:
                self._enter(GraspStage.VERIFY, t_s, "jaw closed")
            return self._command(plan.body_T_grasp, 0.0, t_s)
        if self.stage is GraspStage.VERIFY:
            if not self._holding(state):
                self.fail(t_s, f"nothing in the gripper (jaw at {state.gripper_open_fraction:.2f} open)")
                return None
            self._enter(GraspStage.LIFT, t_s, "holding")
            return self._command(plan.body_T_grasp, 0.0, t_s)
        # LIFT
        if self._reached(state, plan.body_T_lift, cfg.approach_tolerance_m):
            if self._holding(state):
                self._enter(GraspStage.SUCCEEDED, t_s, f"lifted {plan.object_name}")
            else:
                self.fail(t_s, "the object slipped out during the lift")
            return None
        return self._command(plan.body_T_lift, 0.0, t_s)

    def _holding(self, state: RobotState) -> bool:
        jaw_on_something = state.gripper_open_fraction > self.cfg.closed_fraction_max
        return jaw_on_something and state.holding is not False

    def _reached(self, state: RobotState, target: Pose, tol_m: float) -> bool:
        p_err = float(np.linalg.norm(state.body_T_hand.translation - target.translation))
        a_err = np.degrees(rotation_angle_rad(state.body_T_hand.rotation, target.rotation))
        return p_err < tol_m and a_err < self.cfg.angle_tolerance_deg

    def _command(self, target: Pose, gripper: float, t_s: float, planned: bool = False) -> ArmCommand:
        return ArmCommand(t_s, target, gripper, CommandSource.AUTO, ControlMode.AUTO, track_orientation="full",
                          planned=planned, reason=f"grasp {self.stage.value}")

    def _enter(self, stage: GraspStage, t_s: float, why: str) -> None:
        log.info("grasp: %s -> %s (%s)", self.stage.value, stage.value, why)
        self.history.append((t_s, stage.value, why))
        self.stage = stage
        self._stage_t0_s = t_s
