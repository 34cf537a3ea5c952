"""The simulated Spot's ``PickObjectInImage``: a scripted top-down grasp reporting the Manipulation API's states.

Steps and the states they report:

1. ``MANIP_STATE_ATTEMPTING_RAYCASTING``: the pixel is deprojected with the hand camera's depth (median of a
   small window) and the request's camera model, then mapped to the body frame with the request's transforms
   snapshot. No depth there: ``MANIP_STATE_GRASP_FAILED_TO_RAYCAST_INTO_MAP``.
2. ``MANIP_STATE_SEARCHING_FOR_GRASP``: the object under that point is found (the simulation knows the objects,
   as the robot's perception would segment it) and a top-down grasp is planned: pre-grasp 15 cm above, grasp,
   lift 20 cm, each checked with the onboard IK. Nothing graspable or unreachable:
   ``MANIP_STATE_GRASP_PLANNING_NO_SOLUTION``; plan-only requests end in ``MANIP_STATE_GRASP_PLANNING_SUCCEEDED``.
3. ``MANIP_STATE_MOVING_TO_GRASP``: open, move above the object, descend.
4. ``MANIP_STATE_GRASPING_OBJECT``: close, lift.
5. ``MANIP_STATE_GRASP_SUCCEEDED`` when the jaws hold the object after the lift, else
   ``MANIP_STATE_GRASP_FAILED`` (also on a timeout, a power cut or a command that overrides the routine).
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from camteleop.autonomy.grasp import UP, shoulder_yaw_rad, topdown_hand
from camteleop.errors import CamTeleopError
from camteleop.geometry import Pose
from camteleop.robots.base import JAW_CLOSED_RAD, JAW_OPEN_RAD
from camteleop.robots.spot_server.robot import (
    APPLYING_FORCE,
    AT_GOAL,
    COMPLETE,
    IN_PROGRESS,
    POWER_ON,
    ArmRequest,
    CommandRejectedError,
    SimulatedSpot,
)
from camteleop.types import Intrinsics

log = logging.getLogger(__name__)

PRE_GRASP_M = 0.15
LIFT_M = 0.20
#: Non-terminal and terminal states (the Manipulation API's enum names).
RUNNING_STATES = ("MANIP_STATE_ATTEMPTING_RAYCASTING", "MANIP_STATE_SEARCHING_FOR_GRASP",
                  "MANIP_STATE_MOVING_TO_GRASP", "MANIP_STATE_GRASPING_OBJECT")


@dataclass
class PickRecord:
    """One pick request: its current ``MANIP_STATE_*`` name and a message for logs."""

    id: int
    state: str = "MANIP_STATE_ATTEMPTING_RAYCASTING"
    message: str = ""


@dataclass(frozen=True)
class PickRequest:
    """A decoded ``PickObjectInImage``.

    Attributes:
        pixel_xy: Pixel (u, v) in the image.
        intrinsics: The image's pinhole model.
        body_T_sensor: The image sensor (optical frame) in the body frame, from the request's snapshot.
        plan_only: ``PICK_PLAN_ONLY``: plan, do not move.
        timeout_s: The whole routine's time budget.
    """

    pixel_xy: tuple[float, float]
    intrinsics: Intrinsics
    body_T_sensor: Pose
    plan_only: bool = False
    timeout_s: float = 30.0


class _AbortError(Exception):
    """Ends the routine with ``state`` (a terminal ``MANIP_STATE_*`` name)."""

    def __init__(self, state: str, message: str) -> None:
        super().__init__(message)
        self.state = state


class PickRoutine:
    """Runs one pick at a time on its own thread (a new pick ends the previous one as failed)."""

    def __init__(self, spot: SimulatedSpot) -> None:
        self._spot = spot
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._records: dict[int, PickRecord] = {}
        self._active: PickRecord | None = None
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, request: PickRequest) -> int:
        """Start a pick; returns its manipulation command id."""
        self.cancel("superseded by a new manipulation request")
        rec = PickRecord(next(self._ids))
        with self._lock:
            self._records[rec.id] = rec
            self._active = rec
        self._cancel = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(rec, request, self._cancel),
                                        name=f"sim-spot-pick-{rec.id}", daemon=True)
        self._thread.start()
        return rec.id

    def state(self, pick_id: int) -> PickRecord | None:
        """A copy of a pick's record, or None for an unknown id."""
        with self._lock:
            rec = self._records.get(pick_id)
            return PickRecord(rec.id, rec.state, rec.message) if rec is not None else None

    def cancel(self, why: str) -> None:
        """End the running pick (it reports ``MANIP_STATE_GRASP_FAILED``) and wait for its thread."""
        self._cancel.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        with self._lock:
            if self._active is not None and self._active.state in RUNNING_STATES:
                self._active.state, self._active.message = "MANIP_STATE_GRASP_FAILED", why
        self._thread = None

    def _set(self, rec: PickRecord, state: str, message: str = "") -> None:
        with self._lock:
            rec.state, rec.message = state, message
        log.info("pick %d: %s%s", rec.id, state, f" ({message})" if message else "")

    def _run(self, rec: PickRecord, req: PickRequest, cancel: threading.Event) -> None:
        deadline = time.monotonic() + req.timeout_s
        try:
            self._set(rec, "MANIP_STATE_ATTEMPTING_RAYCASTING")
            p_body = self._deproject(req)
            self._set(rec, "MANIP_STATE_SEARCHING_FOR_GRASP", f"target at {np.round(p_body, 3).tolist()} m (body)")
            plan = self._plan(p_body)
            if req.plan_only:
                self._set(rec, "MANIP_STATE_GRASP_PLANNING_SUCCEEDED", f"would grasp {plan[0]!r}")
                return
            name, q_pre, grasp, lift = plan
            self._set(rec, "MANIP_STATE_MOVING_TO_GRASP", f"grasping {name!r}")
            self._move(ArmRequest("joint", q_goal=q_pre, duration_s=self._joint_time(q_pre)), JAW_OPEN_RAD,
                       deadline, cancel)
            self._move(ArmRequest("cartesian", frame_T_hand=grasp, duration_s=1.0), JAW_OPEN_RAD, deadline, cancel)
            self._set(rec, "MANIP_STATE_GRASPING_OBJECT", f"closing on {name!r}")
            self._close(deadline, cancel)
            self._move(ArmRequest("cartesian", frame_T_hand=lift, duration_s=1.2), JAW_CLOSED_RAD, deadline, cancel)
            if self._spot.snapshot().holding:
                self._set(rec, "MANIP_STATE_GRASP_SUCCEEDED", f"holding {name!r}")
            else:
                self._set(rec, "MANIP_STATE_GRASP_FAILED", f"the jaws closed but do not hold {name!r}")
        except _AbortError as stop:
            self._set(rec, stop.state, str(stop))
        except CommandRejectedError as exc:
            self._set(rec, "MANIP_STATE_GRASP_FAILED", f"the robot refused a step: {exc}")
        except CamTeleopError as exc:
            self._set(rec, "MANIP_STATE_GRASP_FAILED", str(exc))

    # ---- steps -------------------------------------------------------------------------------------------

    def _deproject(self, req: PickRequest) -> NDArray[np.float64]:
        k = req.intrinsics
        u, v = req.pixel_xy
        if not (0 <= u < k.width and 0 <= v < k.height):
            raise _AbortError("MANIP_STATE_GRASP_FAILED_TO_RAYCAST_INTO_MAP",
                         f"pixel ({u:.1f}, {v:.1f}) is outside the {k.width}x{k.height} image")
        _, depth_m = self._spot.call(lambda sim: sim.render("hand", depth=True))
        assert depth_m is not None
        if depth_m.shape != (k.height, k.width):
            raise _AbortError("MANIP_STATE_GRASP_FAILED_TO_RAYCAST_INTO_MAP",
                         f"the camera model is {k.width}x{k.height} but the depth image is "
                         f"{depth_m.shape[1]}x{depth_m.shape[0]}")
        iu, iv = round(u), round(v)
        window = depth_m[max(iv - 2, 0):iv + 3, max(iu - 2, 0):iu + 3]
        valid = window[np.isfinite(window) & (window > 0.05) & (window < 3.0)]
        if valid.size == 0:
            raise _AbortError("MANIP_STATE_GRASP_FAILED_TO_RAYCAST_INTO_MAP",
                         f"no depth at pixel ({u:.1f}, {v:.1f})")
        d = float(np.median(valid))
        p_sensor = np.array([(u - k.cx) / k.fx * d, (v - k.cy) / k.fy * d, d])
        return np.asarray(req.body_T_sensor.apply(p_sensor))

    def _plan(self, p_body: NDArray[np.float64]) -> tuple[str, NDArray[np.float64], Pose, Pose]:
        objects = self._spot.call(lambda sim: [(n, sim.object_pose(n).translation, sim.scene.object(n))
                                               for n in sim.object_names])
        best: tuple[float, str] | None = None
        for name, base, spec in objects:
            d_xy = float(np.linalg.norm(p_body[:2] - base[:2]))
            near = d_xy < max(0.06, spec.grasp_width_m) and base[2] - 0.02 < p_body[2] < base[2] + spec.height_m + 0.03
            if near and (best is None or d_xy < best[0]):
                best = (d_xy, name)
        if best is None:
            raise _AbortError("MANIP_STATE_GRASP_PLANNING_NO_SOLUTION",
                         f"nothing graspable at {np.round(p_body, 3).tolist()} m (body)")
        name = best[1]
        base, spec = next((b, s) for n, b, s in objects if n == name)
        yaw = shoulder_yaw_rad(base)
        radial = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        # The fixed jaw's surface is the hand frame's x axis: put it just beside the object.
        p_grasp = base + spec.grasp_height_m * UP - radial * (spec.grasp_width_m / 2 + 0.008)
        pre, grasp, lift = (topdown_hand(p_grasp + h * UP, yaw) for h in (PRE_GRASP_M, 0.0, LIFT_M))
        kin = self._spot.kinematics
        assert kin is not None
        q_pre = kin.ik(pre, [yaw, -0.5, 1.8, 0.0, 0.3, 0.0])
        down = kin.cartesian_path(pre, grasp, q_pre) if q_pre is not None else None
        up = kin.cartesian_path(grasp, lift, down[-1]) if down is not None else None
        if q_pre is None or up is None:
            raise _AbortError("MANIP_STATE_GRASP_PLANNING_NO_SOLUTION", f"{name!r} is out of the arm's reach")
        return name, q_pre, grasp, lift

    def _joint_time(self, q_goal: NDArray[np.float64]) -> float:
        q_now = self._spot.snapshot().q_ref_rad
        return max(1.0, float(np.max(np.abs(q_goal - q_now))) / 1.2)

    def _wait(self, command_id: int, done: tuple[str, ...], part: str, timeout_s: float, deadline: float,
              cancel: threading.Event) -> None:
        end = min(time.monotonic() + timeout_s, deadline)
        while True:
            if cancel.is_set():
                raise _AbortError("MANIP_STATE_GRASP_FAILED", "cancelled")
            snap = self._spot.snapshot()
            if snap.power != POWER_ON:
                raise _AbortError("MANIP_STATE_GRASP_FAILED", "motor power was cut" +
                             (f" ({snap.estop_reason})" if snap.estop_reason else ""))
            rec = self._spot.record(command_id)
            status = "unknown" if rec is None else rec.arm_status if part == "arm" else rec.gripper_status
            if status in done:
                return
            if status != IN_PROGRESS:
                why = rec.message if rec is not None and rec.message else status
                raise _AbortError("MANIP_STATE_GRASP_FAILED", f"{part} motion ended: {why}")
            if time.monotonic() > end:
                raise _AbortError("MANIP_STATE_GRASP_FAILED", f"timed out waiting for the {part}")
            time.sleep(0.02)

    def _move(self, arm: ArmRequest, jaw_rad: float, deadline: float, cancel: threading.Event) -> None:
        rec = self._spot.command(arm=arm, gripper_rad=jaw_rad)
        self._wait(rec.id, (COMPLETE,), "arm", (arm.duration_s or 0.0) + 3.0, deadline, cancel)

    def _close(self, deadline: float, cancel: threading.Event) -> None:
        rec = self._spot.command(gripper_rad=JAW_CLOSED_RAD)
        try:
            self._wait(rec.id, (AT_GOAL, APPLYING_FORCE), "gripper", 1.5, deadline, cancel)
        except _AbortError as exc:
            if "timed out" not in str(exc):
                raise
        time.sleep(0.3)  # let the grip settle before lifting


__all__ = ["LIFT_M", "PRE_GRASP_M", "RUNNING_STATES", "PickRecord", "PickRequest", "PickRoutine"]
