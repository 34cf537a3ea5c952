"""One teleoperation loop for live runs and the demo: observation -> shared control -> (grasp routine) -> safety.

Perception delivers observations at the camera's rate; :meth:`TeleopLoop.tick` runs at the safety layer's
fixed rate (100 Hz by default) on the latest one. Observations are stamped with the loop's clock when they
arrive, so a camera that stops delivering makes the command stale and the safety layer holds the arm. The
robot is reachable only through the :class:`~camteleop.safety.filter.SafetyLayer`.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from camteleop.autonomy.grasp import (
    OBJECT_MODELS,
    GraspRoutine,
    ObjectEstimate,
    locate_object_top,
    plan_topdown_grasp,
)
from camteleop.autonomy.selection import TargetSelector
from camteleop.autonomy.sim_detector import SimDetector
from camteleop.config import Config
from camteleop.control.shared import ControlContext, GraspStatus, SharedController
from camteleop.geometry import Pose
from camteleop.perception.pipeline import PerceptionPipeline
from camteleop.robots.base import RobotState
from camteleop.robots.sim import SimRobot
from camteleop.safety.filter import SafetyDecision, SafetyLayer
from camteleop.types import ArmCommand, CommandSource, ControlMode, OperatorObservation, RGBDFrame

log = logging.getLogger(__name__)

#: An allowed object stays allowed until the hand has moved this far relative to it (in the object's own frame)
#: since it last qualified, metres.
RELEASE_CLEAR_M = 0.15


class GraspRun(Protocol):
    """A grasp in progress as the loop drives it (:class:`~camteleop.autonomy.grasp.GraspRoutine` is one)."""

    history: list[tuple[float, str, str]]

    @property
    def running(self) -> bool:
        """Whether a grasp is in progress."""

    @property
    def status(self) -> GraspStatus:
        """The grasp as the shared controller sees it."""

    def abort(self, t_s: float, why: str = "operator abort") -> None:
        """Stop a running grasp."""

    def step(self, state: RobotState, t_s: float) -> ArmCommand | None:
        """This tick's command while running (None: hold)."""


class Autonomy:
    """What :class:`TeleopLoop` uses of the semi-autonomous side.

    :class:`SimAutonomy` and :class:`~camteleop.autonomy.spot_autonomy.SpotAutonomy` implement it.

    A subclass refreshes :attr:`estimates` in :meth:`observe`, tells the safety layer where the objects are in
    :meth:`sync_safety` (through :meth:`_sync_objects`, which owns the allowed-contacts policy), and runs grasps
    with :attr:`routine` (``running``, ``status``, ``abort``, ``step``, ``history``).

    Args:
        cfg: The configuration (detection and grasp sections).
    """

    routine: GraspRun

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.selector = TargetSelector(cfg.detection)
        self.estimates: list[ObjectEstimate] = []
        self._allowed: set[str] = set()
        self._sticky: dict[str, np.ndarray] = {}  # allowed object -> the hand in its frame when it last qualified
        self.target: ObjectEstimate | None = None

    def observe(self, now_s: float, body_T_hand: Pose) -> None:
        """Refresh the detected objects (rate-limited)."""
        raise NotImplementedError

    def start(self, estimate: ObjectEstimate, now_s: float) -> None:
        """Start grasping a located object."""
        raise NotImplementedError

    def sync_safety(self, safety: SafetyLayer, grasp_target: ObjectEstimate | None,
                    body_T_hand: Pose | None = None) -> None:
        """Tell the safety layer where the objects are, and which ones the gripper may touch."""
        raise NotImplementedError

    def hand_back(self, safety: SafetyLayer, now_s: float) -> float | None:
        """The routine has just ended: prepare the safety layer for the operator; returns a gripper opening to keep.

        A routine that moved the arm through the safety layer (:class:`SimAutonomy`) leaves nothing to do (None:
        the gripper keeps the target the routine sent). One that moved the robot by itself overrides this.
        """
        return None

    def object_under_hand(self, body_T_hand: Pose) -> ObjectEstimate | None:
        """The best-ranked object within ``grasp.over_object_radius_m`` (horizontally) below the hand."""
        p = body_T_hand.translation
        radius = self.cfg.grasp.over_object_radius_m
        for e in self.estimates:
            if np.linalg.norm(e.p_top_body[:2] - p[:2]) < radius and e.p_top_body[2] < p[2]:
                return e
        return None

    def _sync_objects(self, safety: SafetyLayer, poses: dict[str, Pose], held: str | None,
                      grasp_target: ObjectEstimate | None, body_T_hand: Pose | None) -> None:
        """Send the object poses and the allowed contacts to the safety layer.

        The gripper may touch the object it holds, the grasp target while grasping, and (the operator grasping by
        hand) an object right below or between the jaws: within ``grasp.over_object_radius_m`` horizontally.
        Every other object stays an obstacle.
        """
        for name, pose in poses.items():
            safety.set_object_pose(name, pose)
        allowed = {held} if held else set()
        if grasp_target is not None and poses:
            allowed.add(min(poses, key=lambda n: float(np.linalg.norm(
                poses[n].translation[:2] - grasp_target.p_top_body[:2]))))
        if body_T_hand is not None:
            p = body_T_hand.translation
            radius = self.cfg.grasp.over_object_radius_m
            allowed.update(n for n, pose in poses.items()
                           if np.linalg.norm(pose.translation[:2] - p[:2]) < radius)
            # An object stays allowed until the hand has moved RELEASE_CLEAR_M relative to it since it last
            # qualified: a released (or toppled) object is still between the jaws until the hand has backed off,
            # and one that hangs on the open jaws moves with the hand (as an obstacle the collision avoidance
            # would push the arm away from it for ever, dragging it along). Measured in the object's frame: a
            # bottle hanging by its neck swings about the jaw, its base moves, the jaw stays at its neck.
            for name in allowed:
                if name in poses:
                    self._sticky[name] = poses[name].inverse().apply(p)
            for name, p_object in list(self._sticky.items()):
                if name in allowed:
                    continue  # it qualified this tick: its offset was just taken
                if name in poses and float(np.linalg.norm(poses[name].inverse().apply(p) - p_object)) < RELEASE_CLEAR_M:
                    allowed.add(name)
                else:
                    del self._sticky[name]
        if allowed != self._allowed:
            self._allowed = allowed
            safety.set_allowed_contacts(sorted(allowed))


class SimAutonomy(Autonomy):
    """The semi-autonomous side in simulation: hand-camera detection, target selection, the grasp routine.

    Args:
        robot: The simulated robot (read for its hand camera only).
        cfg: The configuration (detection and grasp sections).
    """

    def __init__(self, robot: SimRobot, cfg: Config) -> None:
        super().__init__(cfg)
        self.robot = robot
        self.detector = SimDetector(robot, cfg.detection)
        self.routine: GraspRoutine = GraspRoutine(cfg.grasp)
        self._next_detect_s = 0.0
        self.detect_period_s = 0.2  # the detector runs at 5 Hz, as the paper's YOLO did

    def observe(self, now_s: float, body_T_hand: Pose) -> None:
        """Refresh the detected objects (rate-limited), while the hand looks down at the table."""
        if now_s < self._next_detect_s or self.routine.running:
            return
        self._next_detect_s = now_s + self.detect_period_s
        if body_T_hand.rotation[2, 0] > -0.7:  # the hand camera looks along the hand's x: only when pointing down
            self.estimates = []
            return
        frame, detections = self.detector.detect("hand")
        assert frame.depth_m is not None
        body_T_camera = self.robot.body_T_camera("hand")
        allowed = [d for d in detections if d.class_name in self.cfg.detection.allowed_classes
                   and d.class_name in OBJECT_MODELS]
        ranked = self.selector.rank(allowed, frame.depth_m, frame.intrinsics, body_T_camera)
        estimates = []
        for target in ranked:
            estimate = locate_object_top(target.detection, frame.depth_m, frame.intrinsics, body_T_camera)
            if estimate is not None:
                estimates.append(estimate)
        self.estimates = estimates

    def sync_safety(self, safety: SafetyLayer, grasp_target: ObjectEstimate | None,
                    body_T_hand: Pose | None = None) -> None:
        """Tell the safety layer where the objects are, and which ones the gripper may touch.

        The simulation knows the objects' poses; on a real robot they would come from perception.
        """
        poses = {name: self.robot.object_pose(name) for name in self.robot.object_names}
        self._sync_objects(safety, poses, self.robot.held_object(), grasp_target, body_T_hand)

    def start(self, estimate: ObjectEstimate, now_s: float) -> None:
        """Plan the grasp of a located object and start the routine."""
        plan = plan_topdown_grasp(estimate.label, estimate.p_top_body, OBJECT_MODELS[estimate.label], self.cfg.grasp)
        self.target = estimate
        self.routine.start(plan, now_s)


@dataclass
class TickRecord:
    """What one tick did (for telemetry)."""

    t_s: float
    command: ArmCommand | None
    decision: SafetyDecision
    tick_ms: float


class TeleopLoop:
    """The loop body; the caller supplies frames and the clock (live: wall time; demo: simulated time).

    Args:
        cfg: The configuration.
        pipeline: Camera-side perception.
        controller: The shared-control state machine.
        safety: The safety layer wrapping the robot.
        autonomy: The semi-autonomous grasping, or None (SEMI then behaves like MANUAL).
    """

    def __init__(self, cfg: Config, pipeline: PerceptionPipeline, controller: SharedController,
                 safety: SafetyLayer, autonomy: Autonomy | None = None) -> None:
        self.cfg = cfg
        self.pipeline = pipeline
        self.controller = controller
        self.safety = safety
        self.autonomy = autonomy
        self.latest: OperatorObservation | None = None
        self._new_observation = False
        self._command: ArmCommand | None = None
        self._grasping: str | None = None
        self._routine_ran = False
        self._sync_countdown = 0

    def observe(self, frame: RGBDFrame | None, now_s: float) -> OperatorObservation:
        """Run perception on a frame (None: the camera timed out) and keep the observation for the next tick."""
        obs = self.pipeline.process(frame) if frame is not None else self.pipeline.no_frame(now_s, -1)
        return self.accept(obs, now_s)

    def accept(self, obs: OperatorObservation, now_s: float) -> OperatorObservation:
        """Keep an observation computed outside the loop (a perception thread) for the next tick.

        :meth:`observe` is ``pipeline.process`` followed by this; a live driver runs the pipeline unlocked and
        only this (which touches what :meth:`tick` reads) under its lock.
        """
        obs = dataclasses.replace(obs, t_s=now_s)  # the loop's clock: staleness is judged on arrival time
        self.latest = obs
        self._new_observation = True
        return obs

    def tick(self, now_s: float) -> TickRecord:
        """One control tick: controller (on a new observation), grasp routine, safety, send."""
        t0 = time.perf_counter()
        state = self.safety.robot_state
        autonomy = self.autonomy
        if state is not None and autonomy is not None and self.controller.mode is ControlMode.SEMI:
            autonomy.observe(now_s, state.body_T_hand)
        if self._new_observation and self.latest is not None and state is not None:
            self._new_observation = False
            under = autonomy.object_under_hand(state.body_T_hand) if autonomy is not None else None
            context = ControlContext(
                body_T_hand=state.body_T_hand, holding=bool(state.holding),
                grasp_status=autonomy.routine.status if autonomy is not None and self._grasping else GraspStatus.IDLE,
                object_under_hand=None if under is None else under.label)
            self._command = self.controller.update(self.latest, context)
            request = self.controller.take_grasp_request()
            if request is not None and autonomy is not None and under is not None:
                self._grasping = under.label
                autonomy.start(under, now_s)
            if self.controller.take_abort_request() and autonomy is not None:
                autonomy.routine.abort(now_s)
            if self._grasping and autonomy is not None and not autonomy.routine.running \
                    and self.controller.mode is not ControlMode.AUTO:
                self._grasping = None
        if autonomy is not None and (self._sync_countdown <= 0 or self._grasping):
            autonomy.sync_safety(self.safety, autonomy.target if autonomy.routine.running else None,
                                 None if state is None else state.body_T_hand)
            self._sync_countdown = 10
        self._sync_countdown -= 1
        command = self._command
        if autonomy is not None and autonomy.routine.running and state is not None:
            self._routine_ran = True
            command = autonomy.routine.step(state, now_s) or ArmCommand.hold(now_s, ControlMode.AUTO, "grasp ended")
        elif self._routine_ran and autonomy is not None:
            self._routine_ran = False
            keep = autonomy.hand_back(self.safety, now_s)
            if keep is not None:
                # One hold that sets the gripper's target (a hold keeps it from then on, as the operator's commands
                # without a gripper opening do); the controller's commands resume on the next tick.
                command = ArmCommand(now_s, None, keep, CommandSource.HOLD, self.controller.mode,
                                     reason="grasp ended: the gripper keeps the routine's opening")
        decision = self.safety.tick(command, now_s)
        return TickRecord(now_s, command, decision, (time.perf_counter() - t0) * 1e3)
