"""The shared-control state machine: operator observations -> arm commands.

Pure logic: no robot I/O and no clock. Time is ``OperatorObservation.t_s``; what the controller needs from
the rest of the system each tick comes in a :class:`ControlContext`. Gestures arrive debounced by perception
(:class:`~camteleop.perception.gestures.GestureDebouncer`). "Held for T" means the debounced gesture has been
the same for T seconds of observation time, counted from its first frame or from the last mode change,
whichever is later (so a gesture held through a mode change does not trigger the next one at once).

Transitions (every one is logged with its reason and appended to :attr:`SharedController.events`):

| from         | when                                               | to     | event(s)                    |
|--------------|----------------------------------------------------|--------|-----------------------------|
| SELECT       | ONE held >= ``select_hold_s`` (even if holding)    | MANUAL | enter_manual                |
| SELECT       | TWO held >= ``select_hold_s`` (even if holding)    | SEMI   | enter_semi                  |
| MANUAL       | TWO held >= ``select_hold_s``, not holding         | SEMI   | enter_semi                  |
| SEMI         | ONE held >= ``select_hold_s``, not holding         | MANUAL | enter_manual                |
| MANUAL, SEMI | ONE / TWO held while holding an object             | (same) | switch_refused              |
| SEMI         | fresh FIST over ``object_under_hand``, not holding | AUTO   | grasp_requested, enter_auto |
| AUTO         | ``grasp_status`` SUCCEEDED                         | SEMI   | grasp_succeeded             |
| AUTO         | ``grasp_status`` FAILED / ABORTED                  | SEMI   | grasp_failed, grasp_aborted |
| AUTO         | OPEN_PALM held >= ``abort_hold_s``                 | (AUTO) | abort_requested             |
| AUTO         | abort requested, no result ``abort_wait_s`` later  | SEMI   | abort_unacknowledged        |
| AUTO         | no result ``auto_timeout_s`` after entry (failed)  | SEMI   | grasp_timeout (+ abort)     |
| any          | :meth:`SharedController.reset`                     | SELECT | enter_select                |

Other events: ``engage`` (the hand follows again), ``track_lost`` (hand or wrist gone while following),
``gripper_close`` / ``gripper_open`` (the commanded jaw changes), ``time_reset`` (observation time went back).

Why the SELECT exception: SELECT neither moves the arm nor opens the gripper, so refusing to leave it while
holding would trap the operator; both target modes keep the gripper until a fresh open palm. Switching
between MANUAL and SEMI works at any time the operator has control (ONE and TWO only keep the gripper in
those modes, so they double as switch gestures); during AUTO the routine must first end or be aborted.

Commands per mode (``follow`` = target from the mapping, ``hold`` = :meth:`ArmCommand.hold`: arm and gripper
kept):

| mode   | no hand / no wrist | FIST                                      | OPEN_PALM        | ONE, TWO, UNKNOWN     |
|--------|--------------------|-------------------------------------------|------------------|-----------------------|
| SELECT | hold               | hold                                      | hold             | hold (ONE/TWO select) |
| MANUAL | hold               | follow, close (0.0)                       | follow, open (1) | follow, gripper kept  |
| SEMI   | hold               | over an object: grasp; else follow, close | follow, open (1) | follow, gripper kept  |
| AUTO   | hold: the routine drives the arm elsewhere; OPEN_PALM held requests an abort                      |||

Losing the hand or the wrist never opens the gripper. In SEMI a fist over nothing closes the gripper as in
manual (so the operator can still grasp what the detector misses); that fist is then used up: moving the
closed fist over an object does not start a grasp, only a new fist does. Fresh gestures: the gesture showing
at a mode change is latched and commands nothing until the operator shows a different one (NONE does not
count), so the open palm that aborted a grasp cannot drop an object the routine has just picked up.

Re-engagement: whenever the hand follows again after a tick that did not (start, SELECT, lost hand or
wrist, AUTO) the mapping is engaged (the clutch re-anchors to the hand where it is) and, while the target
is further than ``replan_distance_m`` or rotated more than ``replan_angle_deg`` from the current hand,
commands carry ``planned=True`` so the safety layer plans the move instead of lunging.

Grasp protocol with the run loop: after :meth:`SharedController.update` returns, the caller takes
:meth:`SharedController.take_grasp_request` and starts the routine on that object, and takes
:meth:`SharedController.take_abort_request` and stops a running routine; from the next update on,
``ControlContext.grasp_status`` reports that routine.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from camteleop.config import ControlConfig
from camteleop.control.assist import PotentialFieldAssist
from camteleop.control.mapping import OperatorMapping, mapping_from_config, roll_from_quat_xyzw
from camteleop.errors import CamTeleopError, InvalidInputError
from camteleop.geometry import FloatArray, Pose, rotation_angle_rad
from camteleop.types import ArmCommand, CommandSource, ControlMode, Gesture, OperatorObservation

log = logging.getLogger(__name__)

_SELECTS = {Gesture.ONE: ControlMode.MANUAL, Gesture.TWO: ControlMode.SEMI}


class GraspStatus(enum.StrEnum):
    """The autonomous grasp routine as the controller sees it."""

    IDLE = "idle"  # not started (yet)
    RUNNING = "running"
    SUCCEEDED = "succeeded"  # the object is in the gripper
    FAILED = "failed"
    ABORTED = "aborted"  # stopped on request


@dataclass(frozen=True, eq=False)
class ControlContext:
    """What the controller needs from the rest of the system each tick.

    Attributes:
        body_T_hand: The robot's hand now, body frame.
        holding: Whether the gripper holds an object.
        grasp_status: The grasp routine started for the latest request.
        object_under_hand: Name of the graspable object the hand is over (computed by the caller), or None.
        nearest_object_body: The nearest graspable object, body frame, metres (3,), or None (for the assist);
            stored as a read-only float array.
    """

    body_T_hand: Pose
    holding: bool = False
    grasp_status: GraspStatus = GraspStatus.IDLE
    object_under_hand: str | None = None
    nearest_object_body: FloatArray | tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.body_T_hand, Pose):
            raise InvalidInputError(f"ControlContext.body_T_hand must be a Pose, got {type(self.body_T_hand)}")
        if not isinstance(self.holding, bool | np.bool_):
            raise InvalidInputError(f"ControlContext.holding must be True or False, got {self.holding!r}")
        object.__setattr__(self, "holding", bool(self.holding))
        try:
            object.__setattr__(self, "grasp_status", GraspStatus(self.grasp_status))
        except ValueError:
            allowed = ", ".join(s.value for s in GraspStatus)
            raise InvalidInputError(f"ControlContext.grasp_status must be one of {allowed}, "
                                    f"got {self.grasp_status!r}") from None
        if self.object_under_hand is not None and (not isinstance(self.object_under_hand, str)
                                                   or not self.object_under_hand):
            raise InvalidInputError(f"ControlContext.object_under_hand must be a non-empty name or None, "
                                    f"got {self.object_under_hand!r}")
        if self.nearest_object_body is not None:
            p = _finite3(self.nearest_object_body)
            if p is None:
                raise InvalidInputError(f"ControlContext.nearest_object_body must be 3 finite numbers (body frame, "
                                        f"metres) or None, got {self.nearest_object_body!r}")
            p.setflags(write=False)
            object.__setattr__(self, "nearest_object_body", p)


@dataclass(frozen=True)
class GraspRequest:
    """The controller asks the run loop to grasp an object.

    Attributes:
        object_name: The object under the hand when the fist closed.
        t_s: Observation time of the request, seconds.
    """

    object_name: str
    t_s: float


class ControlEvent(NamedTuple):
    """One entry of :attr:`SharedController.events`: (time s, event name, mode after the event)."""

    t_s: float
    name: str
    mode: ControlMode


def _finite3(value: ArrayLike | None) -> FloatArray | None:
    """The value as a (3,) float array, or None when absent, wrongly shaped or not finite."""
    if value is None:
        return None
    try:
        p = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    return p if p.shape == (3,) and bool(np.all(np.isfinite(p))) else None


class SharedController:
    """The mode state machine (module docstring): one :meth:`update` per observation.

    Args:
        config: The ``control`` config section (defaults if None).
        mapping: Marker -> body mapping (default: built from ``config``).
        assist: Manual-mode potential field (default: built from ``config``; off unless ``assist_enabled``).
    """

    def __init__(self, config: ControlConfig | None = None, mapping: OperatorMapping | None = None,
                 assist: PotentialFieldAssist | None = None) -> None:
        self.config = config if config is not None else ControlConfig()
        self.mapping = mapping if mapping is not None else mapping_from_config(self.config)
        self.assist = assist if assist is not None else PotentialFieldAssist.from_config(self.config)
        self.events: list[ControlEvent] = []
        self._t_last: float | None = None
        self._clear_state()

    def _clear_state(self) -> None:
        self._mode = ControlMode.SELECT
        self._run_gesture: Gesture | None = None  # the debounced gesture of the current run
        self._run_start_t = -math.inf  # its start (or the last mode change), observation time
        self._refused_run = False  # a switch refusal was reported for this run
        self._latched: Gesture | None = None  # gesture showing at the last mode change: commands nothing
        self._fist_used = False  # SEMI: this fist already closed the gripper; no grasp until a new fist
        self._following = False  # the last command followed the wrist
        self._catching_up = False  # after an engage the target is still far: planned moves
        self._auto_start_t: float | None = None
        self._abort_t: float | None = None
        self._grasp_request: GraspRequest | None = None
        self._abort_requested = False
        self._last_gripper: float | None = None
        self._bad_input_warned = False
        self.mapping.reset()

    # -- what the run loop reads ---------------------------------------------------------------------------
    @property
    def mode(self) -> ControlMode:
        """The current mode."""
        return self._mode

    @property
    def grasp_request(self) -> GraspRequest | None:
        """The pending grasp request (set on entering AUTO), without consuming it."""
        return self._grasp_request

    @property
    def wants_grasp(self) -> bool:
        """Whether a grasp request is pending."""
        return self._grasp_request is not None

    @property
    def abort_requested(self) -> bool:
        """Whether the running grasp routine must be stopped (operator abort or timeout)."""
        return self._abort_requested

    def take_grasp_request(self) -> GraspRequest | None:
        """Return the pending grasp request and clear it (start the routine once per request)."""
        request, self._grasp_request = self._grasp_request, None
        return request

    def take_abort_request(self) -> bool:
        """Return whether an abort is pending and clear it."""
        pending, self._abort_requested = self._abort_requested, False
        return pending

    def reset(self, t_s: float | None = None) -> None:
        """Back to SELECT: forget every timer, latch, request and the mapping's anchor (events are kept).

        Args:
            t_s: Time stamp for the event, seconds (default: the last observation's time, or 0).
        """
        self._clear_state()
        self._event(t_s if t_s is not None else (self._t_last or 0.0), "enter_select", "reset")

    # -- the tick ------------------------------------------------------------------------------------------
    def update(self, obs: OperatorObservation, context: ControlContext) -> ArmCommand:
        """Advance the state machine by one observation and return the arm command.

        Args:
            obs: The latest operator observation (its ``t_s`` is the controller's clock).
            context: The robot and the world as the run loop sees them now.

        Raises:
            InvalidInputError: ``obs.t_s`` is not finite.
        """
        t = self._check_time(obs.t_s)
        gesture = obs.gesture
        self._track_gesture(gesture, t)
        wrist, roll = self._inputs(obs)

        if self._mode is ControlMode.AUTO:
            held = self._auto_step(t, gesture, context)
            if held is not None:
                return held
        self._maybe_switch(t, gesture, context)

        if self._mode is ControlMode.SELECT:
            return self._hold(t, "select: hold up one finger (manual) or two (semi-autonomous)")
        if wrist is None or gesture is Gesture.NONE:
            why = "no hand" if gesture is Gesture.NONE else "no wrist position (track lost or no depth)"
            if self._following:
                self._event(t, "track_lost", f"{why}: holding arm and gripper")
            return self._hold(t, f"{why}: hold")
        if (self._mode is ControlMode.SEMI and gesture is Gesture.FIST and self._latched is not Gesture.FIST
                and not self._fist_used and context.object_under_hand is not None and not context.holding):
            return self._start_grasp(t, context.object_under_hand)
        return self._follow(t, gesture, wrist, roll, context)

    # -- helpers -------------------------------------------------------------------------------------------
    def _event(self, t_s: float, name: str, why: str) -> None:
        self.events.append(ControlEvent(float(t_s), name, self._mode))
        log.info("%s at t=%.3f s (mode %s): %s", name, t_s, self._mode.value, why)

    def _check_time(self, t_s: float) -> float:
        try:
            t = float(t_s)
        except (TypeError, ValueError):
            raise InvalidInputError(f"OperatorObservation.t_s must be a number of seconds, got {t_s!r}") from None
        if not math.isfinite(t):
            raise InvalidInputError(f"OperatorObservation.t_s must be finite, got {t_s!r}")
        if self._t_last is not None and t < self._t_last:
            # A restarted source (looping recording) rewinds its clock: restart every timer from here.
            self._run_start_t = t
            self._auto_start_t = t if self._auto_start_t is not None else None
            self._abort_t = t if self._abort_t is not None else None
            self._event(t, "time_reset", f"observation time went back from {self._t_last:.3f} s; timers restarted")
        self._t_last = t
        return t

    def _track_gesture(self, gesture: Gesture, t: float) -> None:
        if gesture is self._run_gesture:
            return
        self._run_gesture = gesture
        self._run_start_t = t
        self._refused_run = False
        if gesture is not Gesture.NONE:
            if gesture is not self._latched:
                self._latched = None
            if gesture is not Gesture.FIST:
                self._fist_used = False

    def _held_s(self, t: float) -> float:
        return t - self._run_start_t

    def _inputs(self, obs: OperatorObservation) -> tuple[FloatArray | None, tuple[float, ...] | None]:
        """The usable wrist and roll; non-finite values count as missing (with one warning per episode)."""
        wrist = None if obs.p_wrist_marker is None or obs.flags.track_lost else _finite3(obs.p_wrist_marker)
        bad = obs.p_wrist_marker is not None and not obs.flags.track_lost and wrist is None
        roll: tuple[float, ...] | None = None
        if obs.roll_quat_xyzw is not None:
            try:
                roll_from_quat_xyzw(obs.roll_quat_xyzw)
                roll = tuple(float(v) for v in obs.roll_quat_xyzw)
            except (CamTeleopError, TypeError, ValueError):
                bad = True
        if bad and not self._bad_input_warned:
            log.warning("observation seq %d has a non-finite or malformed wrist %r / roll %r: treated as missing",
                        obs.seq, obs.p_wrist_marker, obs.roll_quat_xyzw)
        self._bad_input_warned = bad
        return wrist, roll

    def _set_mode(self, mode: ControlMode, t: float, gesture: Gesture, name: str, why: str) -> None:
        old = self._mode
        self._mode = mode
        self._run_start_t = t
        self._latched = None if gesture is Gesture.NONE else gesture
        self._event(t, name, f"{old.value} -> {mode.value}: {why}")

    def _maybe_switch(self, t: float, gesture: Gesture, context: ControlContext) -> None:
        wanted = _SELECTS.get(gesture)
        if wanted is None or wanted is self._mode or self._held_s(t) < self.config.select_hold_s:
            return
        if context.holding and self._mode is not ControlMode.SELECT:
            if not self._refused_run:
                self._refused_run = True
                self._event(t, "switch_refused", f"not switching to {wanted.value} while holding an object: "
                                                 "release it (open palm) first")
            return
        self._set_mode(wanted, t, gesture, f"enter_{wanted.value}",
                       f"{gesture.value} held for {self._held_s(t):.2f} s")

    def _hold(self, t: float, reason: str) -> ArmCommand:
        self._following = False
        self._catching_up = False
        return ArmCommand.hold(t, self._mode, reason)

    def _start_grasp(self, t: float, name: str) -> ArmCommand:
        self._grasp_request = GraspRequest(name, t)
        self._abort_requested = False
        self._abort_t = None
        self._auto_start_t = t
        self._event(t, "grasp_requested", f"fist over {name!r}")
        self._set_mode(ControlMode.AUTO, t, Gesture.FIST, "enter_auto", f"grasp routine on {name!r}")
        return self._hold(t, f"auto: grasping {name!r}")

    def _auto_step(self, t: float, gesture: Gesture, context: ControlContext) -> ArmCommand | None:
        """One AUTO tick: a hold command while the routine runs, or None after handing control back."""
        if self._auto_start_t is None:  # only after a time reset bug; never hang on it
            self._auto_start_t = t
        status = context.grasp_status
        elapsed = t - self._auto_start_t
        if status is GraspStatus.SUCCEEDED:
            self._abort_requested = False
            self._leave_auto(t, gesture, "grasp_succeeded", f"grasp done after {elapsed:.2f} s")
        elif status in (GraspStatus.FAILED, GraspStatus.ABORTED):
            self._abort_requested = False
            name = "grasp_failed" if status is GraspStatus.FAILED else "grasp_aborted"
            self._leave_auto(t, gesture, name, f"routine reported {status.value} after {elapsed:.2f} s; "
                                               "operator has control, gripper unchanged")
        elif elapsed > self.config.auto_timeout_s:
            self._abort_requested = True
            log.warning("grasp routine gave no result within auto_timeout_s = %.1f s: treating it as failed and "
                        "requesting an abort", self.config.auto_timeout_s)
            self._leave_auto(t, gesture, "grasp_timeout", f"no result after {elapsed:.2f} s (status "
                                                          f"{status.value}); failed, abort requested")
        elif self._abort_t is not None and t - self._abort_t > self.config.abort_wait_s:
            self._abort_requested = True
            log.warning("grasp routine still %s %.2f s after the abort request: taking control back",
                        status.value, t - self._abort_t)
            self._leave_auto(t, gesture, "abort_unacknowledged", "routine did not stop; operator has control")
        else:
            if (gesture is Gesture.OPEN_PALM and self._abort_t is None
                    and self._held_s(t) >= self.config.abort_hold_s):
                self._abort_t = t
                self._abort_requested = True
                self._event(t, "abort_requested", f"open palm held for {self._held_s(t):.2f} s")
            return self._hold(t, f"auto: routine {status.value}")
        return None

    def _leave_auto(self, t: float, gesture: Gesture, name: str, why: str) -> None:
        self._grasp_request = None
        self._auto_start_t = None
        self._abort_t = None
        self._last_gripper = None  # the routine moved the jaw: report the next gripper command afresh
        self._set_mode(ControlMode.SEMI, t, gesture, name, why)

    def _far(self, target: Pose, body_T_hand: Pose) -> bool:
        distance_m = float(np.linalg.norm(target.translation - body_T_hand.translation))
        angle_rad = rotation_angle_rad(target.rotation, body_T_hand.rotation)
        return distance_m > self.config.replan_distance_m or angle_rad > math.radians(self.config.replan_angle_deg)

    def _follow(self, t: float, gesture: Gesture, wrist: FloatArray, roll: tuple[float, ...] | None,
                context: ControlContext) -> ArmCommand:
        engage = not self._following
        if engage:
            self.mapping.engage(wrist, context.body_T_hand)
        target = self.mapping.target(wrist, roll, t)
        source = CommandSource.MANUAL
        if self._mode is ControlMode.MANUAL and self.assist.enabled:
            target, pull = self.assist.apply(target, context.nearest_object_body)
            if np.any(pull):
                source = CommandSource.ASSIST
        far = self._far(target, context.body_T_hand)
        if engage:
            self._catching_up = far
            self._event(t, "engage", "target far from the hand: planned move" if far else "target near the hand")
        elif self._catching_up and not far:
            self._catching_up = False
            log.debug("hand reached the operator's target at t=%.3f s: differential moves again", t)
        self._following = True

        gripper: float | None = None
        if gesture is not self._latched:
            if gesture is Gesture.FIST:
                gripper = 0.0
                self._fist_used = self._mode is ControlMode.SEMI
            elif gesture is Gesture.OPEN_PALM:
                gripper = 1.0
        if gripper is not None and gripper != self._last_gripper:
            self._event(t, "gripper_close" if gripper == 0.0 else "gripper_open", f"{gesture.value}")
        if gripper is not None:
            self._last_gripper = gripper
        reason = f"{self._mode.value}: follow wrist" + (" (assist)" if source is CommandSource.ASSIST else "")
        return ArmCommand(t, target, gripper, source, self._mode, track_orientation=self.config.track_orientation,
                          planned=self._catching_up, reason=reason)


__all__ = ["ControlContext", "ControlEvent", "GraspRequest", "GraspStatus", "SharedController"]
