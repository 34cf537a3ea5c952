"""The semi-autonomous side on Spot: hand-camera detection, target selection, our grasp check, Spot's own grasp.

:class:`SpotAutonomy` is what :class:`~camteleop.teleop.loop.TeleopLoop` drives in semi-autonomous mode when the
robot is a :class:`~camteleop.robots.spot.SpotRobot` (a real Spot or ``camteleop sim-spot``):

* detection (5 Hz, in a worker thread so the 100 Hz tick never waits on the image service): the hand image
  from the image service, objects found with our detector (``detection.detector``: ``segmentation`` reads the
  simulated Spot's ``hand_segmentation_image``, the simulation's stand-in for YOLO; ``yolo`` runs the ONNX model
  on the colour image), ranked by :class:`~camteleop.autonomy.selection.TargetSelector` and located with
  :func:`~camteleop.autonomy.grasp.locate_object_top`;
* the grasp: the top-down grasp we would plan (:func:`~camteleop.autonomy.grasp.plan_topdown_grasp`) is checked
  in our collision model first (pre-grasp and grasp poses reachable and collision-free, the target allowed);
  only then Spot's Manipulation API grasps at the object's pixel (``PickObjectInImage``), in a background thread
  (:class:`SpotGraspRun`). Spot plans and moves the arm itself meanwhile; :meth:`SpotRobot.command` drops the
  loop's commands until it is done. Whatever the outcome, control returns to the operator.
* obstacles: the objects start where the scene spec puts them (the same scene the robot stands in), are
  moved to where the hand camera locates them, and the held object follows the hand.
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
import threading
from dataclasses import dataclass

import numpy as np

from camteleop.autonomy.detection import Detection, Detector, SegmentationDetector
from camteleop.autonomy.grasp import OBJECT_MODELS, ObjectEstimate, locate_object_top, plan_topdown_grasp
from camteleop.config import Config
from camteleop.control.shared import GraspStatus
from camteleop.geometry import Pose, rotation_from_rotvec
from camteleop.robots.base import RobotState
from camteleop.robots.scenes import SceneSpec
from camteleop.robots.spot import GraspOutcome, SpotError, SpotImage, SpotRobot
from camteleop.robots.spot_model import BODY_HEIGHT_M
from camteleop.safety.filter import SafetyLayer
from camteleop.teleop.loop import Autonomy
from camteleop.types import ArmCommand

log = logging.getLogger(__name__)

#: An object closer than this to the hand when the gripper starts holding is the one held, metres.
HELD_RADIUS_M = 0.15
#: A located object is matched to the scene object of its class nearest to it, within this, metres.
MATCH_RADIUS_M = 0.25


class SpotGraspRun:
    """One Manipulation API grasp at a time, run in a background thread (it blocks and polls feedback).

    The loop's :class:`~camteleop.teleop.loop.GraspRun`: ``step`` returns None (the loop holds; Spot drops the
    hold while it grasps), ``status`` turns SUCCEEDED or FAILED when the thread ends, ``abort`` tells the arm to
    hold (which ends Spot's grasp) and hands control back at once.

    Args:
        robot: The connected Spot.
    """

    def __init__(self, robot: SpotRobot) -> None:
        self.robot = robot
        self.history: list[tuple[float, str, str]] = []
        self.outcome: GraspOutcome | None = None
        self._status = GraspStatus.IDLE
        self._future: concurrent.futures.Future[GraspOutcome] | None = None
        self._now_s = 0.0
        self._lock = threading.Lock()  # the loop and the virtual operator's view (camera thread) both ask

    @property
    def status(self) -> GraspStatus:
        """The grasp as the shared controller sees it (finishes when the background grasp has ended)."""
        with self._lock:
            future = self._future
            if self._status is GraspStatus.RUNNING and future is not None and future.done():
                self._future = None
                try:
                    self.outcome = future.result()
                except SpotError as exc:  # a fault during the grasp: the robot's state says what
                    self.outcome = GraspOutcome(False, "error", str(exc), 0.0)
                ok = self.outcome.succeeded
                self._finish(GraspStatus.SUCCEEDED if ok else GraspStatus.FAILED, self._now_s,
                             f"{self.outcome.state}: {self.outcome.message}")
            return self._status

    @property
    def running(self) -> bool:
        """Whether a grasp is in progress."""
        return self.status is GraspStatus.RUNNING

    def start(self, image: SpotImage, pixel_xy: tuple[float, float], label: str, now_s: float) -> None:
        """Ask Spot to grasp at a pixel of a hand image (returns at once)."""
        self._now_s = now_s
        self.outcome = None
        future: concurrent.futures.Future[GraspOutcome] = concurrent.futures.Future()

        def run() -> None:
            try:
                future.set_result(self.robot.grasp_at_pixel(image, pixel_xy))
            except BaseException as exc:  # handed to the loop through ``status``
                future.set_exception(exc)

        self._future = future
        self._finish(GraspStatus.RUNNING, now_s, f"Spot grasps the {label} at pixel "
                                                 f"({pixel_xy[0]:.0f}, {pixel_xy[1]:.0f})")
        threading.Thread(target=run, name="spot-grasp", daemon=True).start()

    def fail(self, t_s: float, why: str) -> None:
        """End as failed before anything was sent (the plan did not pass our checks)."""
        self._finish(GraspStatus.FAILED, t_s, why)

    def abort(self, t_s: float, why: str = "operator abort") -> None:
        """Stop a running grasp: the arm holds where it is (a robot command ends Spot's manipulation)."""
        if not self.running:
            return
        try:
            self.robot.stop()
        except SpotError as exc:
            log.warning("could not stop Spot's grasp: %s", exc)
        self._future = None
        self._finish(GraspStatus.ABORTED, t_s, why)

    def step(self, state: RobotState, t_s: float) -> ArmCommand | None:
        """Keep the loop's clock for the history; the loop holds meanwhile (Spot moves the arm)."""
        self._now_s = t_s
        return None

    def _finish(self, status: GraspStatus, t_s: float, why: str) -> None:
        stage = {GraspStatus.RUNNING: "spot_grasp"}.get(status, status.value)
        log.info("Spot grasp: %s (%s)", stage, why)
        self.history.append((t_s, stage, why))
        self._status = status


@dataclass(frozen=True, eq=False)
class _Seen:
    """A located object with the detection and image it came from (to grasp at its pixel)."""

    estimate: ObjectEstimate
    detection: Detection
    image: SpotImage


class SpotAutonomy(Autonomy):
    """Semi-autonomous grasping on Spot through the loop's :class:`~camteleop.teleop.loop.Autonomy` interface.

    Args:
        robot: The connected Spot (hand images, the Manipulation API grasp).
        safety: The safety layer wrapping it (its robot state, and our grasp check on its collision model).
        cfg: The configuration (detection and grasp sections).
        scene: The scene the robot stands in (the objects' classes and initial poses); default the safety layer's.
        detector: For ``detection.detector=yolo``: the detector to run on the colour image (default: built from
            the config on first use).
    """

    def __init__(self, robot: SpotRobot, safety: SafetyLayer, cfg: Config, scene: SceneSpec | None = None,
                 detector: Detector | None = None) -> None:
        super().__init__(cfg)
        self.robot = robot
        self.safety = safety
        self.scene = scene if scene is not None else safety.scene
        self.routine: SpotGraspRun = SpotGraspRun(robot)
        self.detect_period_s = 0.2  # 5 Hz, as the paper's YOLO
        self._labels = [o.label for o in self.scene.objects]
        self._segmentation = cfg.detection.detector == "segmentation"
        if self._segmentation:
            # sim-spot's ids are 1 + the index in the scene's objects (0: nothing).
            self._detector: Detector | None = SegmentationDetector.from_config(
                {i + 1: label for i, label in enumerate(self._labels)}, cfg.detection)
        else:
            self._detector = detector
        self.poses: dict[str, Pose] = {
            o.name: Pose(rotation_from_rotvec([0.0, 0.0, o.yaw_rad]),
                         np.array([o.pos_m[0], o.pos_m[1], o.pos_m[2] - BODY_HEIGHT_M]))
            for o in self.scene.objects}
        self.held: str | None = None
        self._hand_T_held = Pose()
        self._seen: list[_Seen] = []
        self._next_detect_s = 0.0
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="spot-detect")
        self._pending: concurrent.futures.Future[list[_Seen]] | None = None

    def close(self) -> None:
        """Stop the detection worker (a grasp in flight finishes on its own)."""
        self._pool.shutdown(wait=True, cancel_futures=True)
        if self._detector is not None:
            self._detector.close()

    # ---- detection ---------------------------------------------------------------------------------------

    def observe(self, now_s: float, body_T_hand: Pose) -> None:
        """Take the newest detections and start the next (5 Hz), while the hand looks down at the table."""
        pending = self._pending
        if pending is not None and pending.done():
            self._pending = None
            try:
                self._seen = pending.result()
            except SpotError as exc:
                log.warning("hand-camera detection failed: %s", exc)
                self._seen = []
            self.estimates = [s.estimate for s in self._seen]
            for seen in self._seen:
                self._place(seen.estimate)
        if self._pending is not None or now_s < self._next_detect_s or self.routine.running:
            return
        self._next_detect_s = now_s + self.detect_period_s
        if body_T_hand.rotation[2, 0] > -0.7:  # the hand camera looks along the hand's x: only when pointing down
            self._seen, self.estimates = [], []
            return
        self._pending = self._pool.submit(self._detect)

    def _detect(self) -> list[_Seen]:
        """Runs in the worker: capture, detect, rank, locate."""
        image = self.robot.hand_image(segmentation=self._segmentation)
        frame = image.frame
        assert frame.depth_m is not None
        if self._segmentation:
            assert image.object_ids is not None and isinstance(self._detector, SegmentationDetector)
            detections = self._detector.detect_labels(frame.color, image.object_ids)
        else:
            if self._detector is None:
                from camteleop.autonomy.yolo_onnx import YoloOnnxDetector

                self._detector = YoloOnnxDetector.from_config(self.cfg.detection)
            # YOLO gives boxes; the box's depth points stand in for a mask (its top band is the object's top).
            detections = [_box_masked(d, frame.color.shape[:2]) for d in self._detector.detect(frame.color)]
        allowed = [d for d in detections if d.class_name in self.cfg.detection.allowed_classes
                   and d.class_name in OBJECT_MODELS]
        ranked = self.selector.rank(allowed, frame.depth_m, frame.intrinsics, image.body_T_camera)
        seen = []
        for target in ranked:
            estimate = locate_object_top(target.detection, frame.depth_m, frame.intrinsics, image.body_T_camera)
            if estimate is not None:
                seen.append(_Seen(estimate, target.detection, image))
        return seen

    def _place(self, estimate: ObjectEstimate) -> None:
        """Move the scene object a located one is (same class, nearest) to where the camera saw it."""
        candidates = [o for o in self.scene.objects if o.label == estimate.label and o.name != self.held]
        if not candidates:
            return
        p = estimate.p_top_body
        obj = min(candidates, key=lambda o: float(np.linalg.norm(self.poses[o.name].translation[:2] - p[:2])))
        pose = self.poses[obj.name]
        if float(np.linalg.norm(pose.translation[:2] - p[:2])) < MATCH_RADIUS_M:
            self.poses[obj.name] = Pose(pose.rotation, np.array([p[0], p[1], pose.translation[2]]))

    # ---- safety ------------------------------------------------------------------------------------------

    def sync_safety(self, safety: SafetyLayer, grasp_target: ObjectEstimate | None,
                    body_T_hand: Pose | None = None) -> None:
        """Object poses (scene spec, corrected by detections, the held one following the hand) and allowed contacts."""
        state = safety.robot_state
        if state is not None:
            hand = state.body_T_hand
            if state.holding and self.held is None:
                near = {n: float(np.linalg.norm(p.translation - hand.translation)) for n, p in self.poses.items()}
                name = min(near, key=near.__getitem__) if near else None
                if name is not None and near[name] < HELD_RADIUS_M:
                    self.held, self._hand_T_held = name, hand.inverse() @ self.poses[name]
            elif not state.holding and self.held is not None:
                self.held = None  # released where the hand let go of it
            if self.held is not None:
                self.poses[self.held] = hand @ self._hand_T_held
        self._sync_objects(safety, self.poses, self.held, grasp_target, body_T_hand)

    # ---- the grasp ---------------------------------------------------------------------------------------

    def hand_back(self, safety: SafetyLayer, now_s: float) -> float | None:
        """Spot's grasp has ended: the safety layer re-reads the joints Spot moved; a held object stays squeezed.

        Spot moved the arm itself, so the safety layer's last command is wherever it last re-seeded (up to
        its re-seed threshold away from the arm): holding there would move the arm back. After a successful
        grasp Spot left the jaws closed on the object; the gripper target stays closed (0.0). The measured
        opening (the jaws stopped on the object) as the target would relax the grip and drop the object.
        """
        safety.resync()
        return 0.0 if self.routine.status is GraspStatus.SUCCEEDED else None

    def start(self, estimate: ObjectEstimate, now_s: float) -> None:
        """Check the grasp we would plan against our collision model, then let Spot grasp at the object's pixel."""
        self.target = estimate
        seen = next((s for s in self._seen if s.estimate is estimate), None)
        state = self.safety.robot_state
        if seen is None or state is None:
            self.routine.fail(now_s, "the object is no longer in the latest hand image")
            return
        self.sync_safety(self.safety, estimate, state.body_T_hand)  # the target may be touched from here on
        why = self._check_plan(estimate, state)
        if why:
            log.warning("Spot grasp refused by our safety check: %s", why)
            self.routine.fail(now_s, why)
            return
        self.routine.start(seen.image, _grasp_pixel(seen), estimate.label, now_s)

    def _check_plan(self, estimate: ObjectEstimate, state: RobotState) -> str:
        """Why the planned top-down grasp is not safe ("" when the pre-grasp and grasp poses pass)."""
        plan = plan_topdown_grasp(estimate.label, estimate.p_top_body, OBJECT_MODELS[estimate.label], self.cfg.grasp)
        ik, checker = self.safety.ik, self.safety.checker
        q = np.asarray(state.q_arm_rad)
        for what, pose in (("pre-grasp", plan.body_T_pregrasp), ("grasp", plan.body_T_grasp)):
            sol = ik.solve(pose, q, 1.0, "full", tol_m=0.005, tol_rad=math.radians(2.0))
            if not sol.converged:
                return (f"the {what} pose of the {estimate.label} is out of reach (IK error "
                        f"{sol.position_error_m * 1000:.0f} mm)")
            report = checker.check(sol.q_arm_rad, 1.0)
            if not report.ok:
                return f"the {what} pose of the {estimate.label} collides: {report.reason}"
            q = np.asarray(sol.q_arm_rad)
        return ""


def _grasp_pixel(seen: _Seen) -> tuple[float, float]:
    """The pixel of the object's located top in its image (on the mask; else the mask's centre)."""
    k = seen.image.frame.intrinsics
    p = seen.image.body_T_camera.inverse().apply(seen.estimate.p_top_body[None, :])[0]
    mask = seen.detection.mask
    if p[2] > 0:
        u, v = k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy
        iu, iv = round(u), round(v)
        if 0 <= iu < k.width and 0 <= iv < k.height and (mask is None or mask[iv, iu]):
            return float(u), float(v)
    if mask is None:
        return seen.detection.center_px
    rows, cols = np.nonzero(mask)
    return float(np.median(cols)), float(np.median(rows))


def _box_masked(detection: Detection, shape: tuple[int, ...]) -> Detection:
    """A box-only detection with its box as the mask."""
    if detection.mask is not None:
        return detection
    mask = np.zeros(shape[:2], dtype=bool)
    x0, y0, x1, y1 = (round(v) for v in detection.box_xyxy_px)
    mask[max(y0, 0):y1, max(x0, 0):x1] = True
    return Detection(detection.class_name, detection.class_id, detection.box_xyxy_px, detection.confidence, mask)


__all__ = ["SpotAutonomy", "SpotGraspRun"]
