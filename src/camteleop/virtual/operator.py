"""A reactive virtual operator: performs a pick-and-place task the way a person watching the robot would.

The task is a list of phases with goals in the robot's body frame (a person thinks "put the gripper above
the can", not in marker coordinates). The operator turns each goal into a wrist position through the inverse
of the operator->robot mapping, moves there with minimum-jerk motion at human speeds, shows the phase's
gesture, and, like a person, corrects small misses by watching where the robot's hand really is. While the
robot grasps on its own, the operator's hand follows the robot's. It implements the ``ScriptLike`` protocol
the synthetic camera renders from.
"""

from __future__ import annotations

import abc
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from camteleop.config import ControlConfig
from camteleop.control.mapping import axis_matrix
from camteleop.geometry import FloatArray, Pose
from camteleop.types import ControlMode, Gesture
from camteleop.virtual.script import OperatorTruth, minimum_jerk

log = logging.getLogger(__name__)


@dataclass
class OperatorView:
    """What the operator can see: the robot's hand pose, whether the grasp routine runs, the mode shown, ...

    ``mode`` is the control mode the operator's display shows, ``holding`` whether the gripper visibly holds
    something, ``objects_p_body`` where the objects stand (base centres, body frame); None: not seen.
    """

    body_T_hand: Pose
    auto_running: bool = False
    mode: ControlMode | None = None
    holding: bool | None = None
    objects_p_body: Mapping[str, FloatArray] | None = None


class Phase(abc.ABC):
    """One step of the task."""

    gesture: Gesture
    label: str

    @abc.abstractmethod
    def goal(self, view: OperatorView) -> tuple[FloatArray, float]:
        """Body-frame hand position and yaw (radians) the operator aims for."""

    @abc.abstractmethod
    def finished(self, elapsed_s: float, view: OperatorView) -> bool:
        """Whether the phase is over."""

    def next_step(self, view: OperatorView) -> int:
        """Where the task goes on when this phase is finished: the next phase (1), or back (negative)."""
        del view
        return 1

    correct = False  # close the loop on the robot's hand (small corrections, as a person does)
    move_s = 0.0  # the minimum-jerk move to the goal takes this long (0: hold the current wrist)


#: Largest visual correction of the wrist (marker frame, metres): about 4.5 cm of robot motion at the default scale.
MAX_CORRECTION_M = 0.03
#: A robot hand that came no STILL_M closer to the goal in STILL_S (after the hold) has stopped short.
STILL_M, STILL_S = 0.005, 0.5
#: A hand being lowered that stays LANDED_M above where the wrist has taken it for LANDED_S has come down on
#: something (the jaws on an object's top). Well above the robot's lag behind a slow descent (2-3 cm).
LANDED_M, LANDED_S = 0.04, 0.3


@dataclass
class MoveTo(Phase):
    """Move the robot's hand to a pose, then hold it there a while."""

    p_body: FloatArray
    yaw_rad: float
    gesture: Gesture
    label: str
    speed_mps: float = 0.35
    hold_s: float = 0.6
    correct: bool = True
    min_move_s: float = 0.6
    tolerance_m: float = 0.015
    wait_s: float = 6.0
    reach_m: float | None = None
    #: Aim relative to an object as it stands when the phase starts: (name, offset from its base centre).
    on_object: tuple[str, FloatArray] | None = None
    #: Lowering the hand beside an object: when the hand stays behind the wrist (the jaws came down on the
    #: object's top, see ``LANDED_M``), go back this many phases and aim again, at most ``landing_tries`` times;
    #: 0: never.
    landed_back: int = 0
    landing_tries: int = 2
    _progress: tuple[float, float] | None = None  # the hand's closest approach to the goal so far, and when
    _from: FloatArray | None = None  # the robot's hand when the phase began
    _behind_since: float | None = None  # since when the hand has stayed LANDED_M above the wrist's path
    _landed: bool = False

    def begin(self, view: OperatorView) -> None:
        """The phase starts: aim at the object where it stands now (a failed grasp may have pushed it)."""
        self._progress = None
        self._from = view.body_T_hand.translation.copy()
        self._behind_since = None
        self._landed = False
        if self.on_object is not None and view.objects_p_body is not None:
            name, offset = self.on_object
            if name in view.objects_p_body:
                self.p_body = np.asarray(view.objects_p_body[name], float) + offset

    def goal(self, view: OperatorView) -> tuple[FloatArray, float]:
        """See :meth:`Phase.goal`."""
        return np.asarray(self.p_body, float), self.yaw_rad

    def finished(self, elapsed_s: float, view: OperatorView) -> bool:
        """See :meth:`Phase.finished`.

        A correcting operator also waits (up to ``wait_s`` more) until the robot's hand is within
        ``tolerance_m`` of the goal, as a person watching the robot would before the next step, unless the hand
        has stopped short (no ``STILL_M`` closer in ``STILL_S``: the held object stands on the box floor, say).
        One that does not correct waits the same way for the hand to come within ``reach_m`` when that is set (a
        robot that lags behind the wrist on a slow link has not lifted the object yet when the wrist is up).
        """
        miss = float(np.linalg.norm(np.asarray(self.p_body, float) - view.body_T_hand.translation))
        if self._progress is None or miss < self._progress[0] - STILL_M:
            self._progress = (miss, elapsed_s)
        if self.landed_back and self.landing_tries > 0 and self._came_down_on_something(elapsed_s, view):
            # Seen at once, not only after the move: pressed on longer, a can tips over.
            self._landed = True
            return True
        due = self.move_s + self.hold_s
        if elapsed_s < due:
            return False
        tolerance = self.tolerance_m if self.correct else self.reach_m
        if tolerance is None or elapsed_s >= due + self.wait_s:
            return True
        if self.correct and elapsed_s - max(self._progress[1], due) >= STILL_S:
            return True
        return miss < tolerance

    def _came_down_on_something(self, elapsed_s: float, view: OperatorView) -> bool:
        assert self._from is not None
        s = minimum_jerk(elapsed_s / self.move_s) if self.move_s > 0 else 1.0
        path_z = self._from[2] + s * (float(self.p_body[2]) - self._from[2])  # where the wrist has taken the hand
        if view.body_T_hand.translation[2] - path_z <= LANDED_M:
            self._behind_since = None
            return False
        if self._behind_since is None:
            self._behind_since = elapsed_s
        return elapsed_s - self._behind_since >= LANDED_S

    def next_step(self, view: OperatorView) -> int:
        """See :meth:`Phase.next_step`: back ``landed_back`` phases after the jaws came down on the object."""
        if not self._landed:
            return 1
        self.landing_tries -= 1
        log.info("virtual operator: %s: the jaws came down on the object; aiming again (%d more tries)",
                 self.label, self.landing_tries)
        return -self.landed_back


@dataclass
class Show(Phase):
    """Keep the hand where it is and show a gesture for a while (``Gesture.NONE``: hide the hand).

    With ``until_mode`` the operator keeps showing it (up to ``timeout_s``) until the display shows that mode, as
    a person selecting a mode does when a low camera rate or a dropped frame made the robot miss the gesture.
    """

    gesture: Gesture
    duration_s: float
    label: str
    correct: bool = False
    until_mode: ControlMode | None = None
    timeout_s: float = 6.0
    _hold: tuple[FloatArray, float] | None = None

    def goal(self, view: OperatorView) -> tuple[FloatArray, float]:
        """See :meth:`Phase.goal`."""
        assert self._hold is not None
        return self._hold

    def finished(self, elapsed_s: float, view: OperatorView) -> bool:
        """See :meth:`Phase.finished`."""
        if elapsed_s < self.duration_s:
            return False
        if self.until_mode is None or view.mode is None or elapsed_s >= self.timeout_s:
            return True
        return view.mode is self.until_mode


@dataclass
class CheckHeld(Show):
    """Glance at the gripper (a short :class:`Show`): if it visibly holds nothing, go back ``back`` phases.

    A person whose grasp slipped opens the hand and aims again, at most ``tries`` times; a backend that cannot
    tell whether the gripper holds something (``holding`` None) is trusted.
    """

    back: int = 1
    tries: int = 2

    def next_step(self, view: OperatorView) -> int:
        """See :meth:`Phase.next_step`."""
        if view.holding is not False or self.tries <= 0:
            return 1
        self.tries -= 1
        log.info("virtual operator: the grasp slipped; trying again (%d more tries)", self.tries)
        return -self.back


@dataclass
class FollowRobot(Phase):
    """Keep the gesture and let the hand follow the robot's until the grasp routine ends (or a timeout)."""

    gesture: Gesture
    label: str
    timeout_s: float = 30.0
    min_s: float = 0.5

    def goal(self, view: OperatorView) -> tuple[FloatArray, float]:
        """See :meth:`Phase.goal`."""
        r = view.body_T_hand.rotation
        return view.body_T_hand.translation.copy(), float(np.arctan2(r[1, 2], r[0, 2]))

    def finished(self, elapsed_s: float, view: OperatorView) -> bool:
        """See :meth:`Phase.finished`."""
        return (elapsed_s >= self.min_s and not view.auto_running) or elapsed_s >= self.timeout_s


class VirtualOperator:
    """Runs the phases against a live view of the robot.

    Args:
        phases: The task.
        control: The mapping settings the robot side uses (axis map, scale, offset); the operator inverts them.
        view: Called at each frame time for what the operator sees of the robot.
        name: For logs and reports.
        correction_gain: Per-second share of the observed miss corrected while holding a pose.
    """

    def __init__(self, phases: Sequence[Phase], control: ControlConfig, view: Callable[[], OperatorView],
                 name: str = "task", correction_gain: float = 1.5) -> None:
        self.name = name
        self.phases = list(phases)
        self._view = view
        self._a = axis_matrix(control.axis_map)
        self._scale = control.scale
        self._offset = np.asarray(control.offset_m, float)
        self._gain = correction_gain
        self._i = -1
        self._phase_t0 = 0.0
        self._last_t = 0.0
        self._start_marker = np.zeros(3)
        self._goal_marker = np.zeros(3)
        self._yaw0 = 0.0
        self._yaw1 = 0.0
        self._correction = np.zeros(3)
        self._wrist = np.zeros(3)
        self._speed = 0.0
        self.done = False
        self.log: list[tuple[float, str]] = []

    @property
    def duration_s(self) -> float:
        """Unknown in advance (the operator reacts); a generous bound for progress bars."""
        return 60.0 * len(self.phases)

    @property
    def phase(self) -> Phase | None:
        """The current phase."""
        return self.phases[self._i] if 0 <= self._i < len(self.phases) else None

    def marker_from_body(self, p_body: FloatArray) -> FloatArray:
        """The wrist position (marker frame) the absolute mapping sends to ``p_body``."""
        return self._a.T @ ((np.asarray(p_body, float) - self._offset) / self._scale)

    def at(self, t_s: float) -> OperatorTruth:
        """The operator at time ``t_s`` (times must increase)."""
        view = self._view()
        dt = max(t_s - self._last_t, 0.0)
        self._last_t = t_s
        if self._i < 0:
            self._wrist = self.marker_from_body(view.body_T_hand.translation)
            self._start(0, t_s, view)
        phase = self.phase
        while phase is not None and phase.finished(t_s - self._phase_t0, view):
            go = phase.next_step(view)
            if go < 0:  # trying again: a person aims afresh, not by what the failed try looked like
                self._correction = np.zeros(3)
            self._start(self._i + go, t_s, view)
            phase = self.phase
        if phase is None:
            self.done = True
            return OperatorTruth(t_s, self._wrist.copy(), Gesture.NONE, 0.0, 0.0)
        elapsed = t_s - self._phase_t0
        p_goal_body, yaw = phase.goal(view)
        if isinstance(phase, FollowRobot):
            target = self.marker_from_body(p_goal_body)
            wrist = self._wrist + min(1.0, 4.0 * dt) * (target - self._wrist)
            self._yaw1 = yaw
            phi = yaw
        else:
            s = minimum_jerk(elapsed / phase.move_s) if phase.move_s > 0 else 1.0
            if phase.correct and s >= 1.0:
                # Watch the robot's hand and nudge the wrist to cancel the remaining miss.
                miss_body = p_goal_body - view.body_T_hand.translation
                step = np.clip(self._gain * dt * (self._a.T @ miss_body) / self._scale, -0.01, 0.01)
                self._correction += step
                size = float(np.linalg.norm(self._correction))
                if size > MAX_CORRECTION_M:  # a person corrects small misses, never chases a stuck robot
                    self._correction *= MAX_CORRECTION_M / size
            wrist = self._start_marker + s * (self._goal_marker - self._start_marker) + self._correction
            phi = self._yaw0 + s * (self._yaw1 - self._yaw0)
        self._speed = float(np.linalg.norm(wrist - self._wrist) / dt) if dt > 0 else 0.0
        self._wrist = wrist
        return OperatorTruth(t_s, wrist.copy(), phase.gesture, 0.0, self._speed, palm_phi_rad=phi)

    def _start(self, i: int, t_s: float, view: OperatorView) -> None:
        self._i = i
        self._phase_t0 = t_s
        phase = self.phase
        if phase is None:
            self.log.append((t_s, "done"))
            log.info("virtual operator: task %s done at %.1f s", self.name, t_s)
            return
        self.log.append((t_s, phase.label))
        log.debug("virtual operator: %s", phase.label)
        # A person keeps aiming off by what they saw the robot miss by, from one corrected move to the next
        # (from just above an object down to it, say); anything else starts afresh.
        if not (isinstance(phase, MoveTo) and phase.correct):
            self._correction = np.zeros(3)
        self._start_marker = self._wrist.copy() - self._correction
        self._yaw0 = self._yaw1
        if isinstance(phase, Show):
            phase._hold = (self._offset + self._scale * self._a @ self._wrist, self._yaw1)
        if isinstance(phase, MoveTo):
            phase.begin(view)
        p_goal_body, yaw = phase.goal(view)
        self._goal_marker = self.marker_from_body(p_goal_body)
        self._yaw1 = yaw
        if isinstance(phase, MoveTo):
            distance = float(np.linalg.norm(self._goal_marker - self._start_marker))
            phase.move_s = max(phase.min_move_s, distance * self._scale / phase.speed_mps)
