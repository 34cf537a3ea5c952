"""The shared-control state machine: every transition, dropouts, switching, the grasp protocol."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from camteleop.config import ControlConfig
from camteleop.control import ClutchMapping, ControlContext, GraspStatus, SharedController
from camteleop.control.mapping import AbsoluteMapping
from camteleop.errors import InvalidInputError
from camteleop.geometry import Pose
from camteleop.perception.gestures import GestureDebouncer
from camteleop.types import (
    ArmCommand,
    CommandSource,
    ControlMode,
    Gesture,
    GestureEstimate,
    ObservationFlags,
    OperatorObservation,
)

G = Gesture
M = ControlMode
DT = 1.0 / 30.0
WRIST = (0.30, 0.30, 0.10)
COUNTS = {G.ONE: 1, G.TWO: 2, G.OPEN_PALM: 5, G.FIST: 0, G.UNKNOWN: 3, G.NONE: 0}
DIGITS = {G.ONE: (False, True, False, False, False), G.TWO: (False, True, True, False, False),
          G.OPEN_PALM: (True, True, True, True, True), G.FIST: (False,) * 5,
          G.UNKNOWN: (True, True, True, False, False), G.NONE: (False,) * 5}
# Where the default absolute mapping puts the hand for WRIST: the robot is already there (no planned move).
HAND_AT_TARGET = Pose(np.eye(3), AbsoluteMapping().target(WRIST, None, 0.0).translation)
HAND_STOWED = Pose(np.eye(3), np.array([0.0, 0.0, 0.25]))


def estimate(g: Gesture) -> GestureEstimate:
    if g is G.NONE:
        return GestureEstimate.none()
    return GestureEstimate(g, DIGITS[g], COUNTS[g], 0.9)  # type: ignore[arg-type]


def obs(t: float, g: Gesture = G.NONE, wrist: Sequence[float] | None = WRIST,
        roll: tuple[float, float, float, float] | None = None, seq: int = 0) -> OperatorObservation:
    has_wrist = wrist is not None
    flags = ObservationFlags(wrist_detected=has_wrist, depth_valid=has_wrist, wrist_accepted=has_wrist,
                             track_lost=not has_wrist, hand_detected=g is not G.NONE, roll_valid=roll is not None)
    return OperatorObservation(t_s=t, seq=seq, p_wrist_camera=None,
                               p_wrist_marker=None if wrist is None else tuple(wrist),  # type: ignore[arg-type]
                               roll_quat_xyzw=roll, orientation=None, gesture=g, finger_count=COUNTS[g],
                               raw_gesture=estimate(g), flags=flags)


def ctx(hand: Pose = HAND_AT_TARGET, **kw: object) -> ControlContext:
    return ControlContext(body_T_hand=hand, **kw)  # type: ignore[arg-type]


class Clock:
    """Feeds a controller observations at 30 Hz."""

    def __init__(self, controller: SharedController) -> None:
        self.c = controller
        self.t = 0.0

    def run(self, g: Gesture, seconds: float, context: ControlContext | None = None,
            wrist: Sequence[float] | None = WRIST, roll: tuple[float, float, float, float] | None = None
            ) -> list[ArmCommand]:
        out = []
        for _ in range(max(1, round(seconds / DT))):
            out.append(self.c.update(obs(self.t, g, wrist, roll), context or ctx()))
            self.t += DT
        return out

    def step(self, g: Gesture, context: ControlContext | None = None,
             wrist: Sequence[float] | None = WRIST) -> ArmCommand:
        return self.run(g, DT, context, wrist)[0]


def names(c: SharedController) -> list[str]:
    return [e.name for e in c.events]


def in_mode(mode: ControlMode, cfg: ControlConfig | None = None) -> Clock:
    clock = Clock(SharedController(cfg or ControlConfig()))
    if mode is M.MANUAL:
        clock.run(G.ONE, 0.6)
    elif mode is M.SEMI:
        clock.run(G.TWO, 0.6)
    assert clock.c.mode is mode
    return clock


# -- selection and switching ------------------------------------------------------------------------------

def test_starts_in_select_and_holds_arm_and_gripper() -> None:
    clock = Clock(SharedController())
    for g in (G.NONE, G.FIST, G.OPEN_PALM, G.UNKNOWN):
        for cmd in clock.run(g, 0.3):
            assert cmd.mode is M.SELECT
            assert cmd.source is CommandSource.HOLD
            assert cmd.body_T_hand_target is None and cmd.gripper_open_fraction is None


@pytest.mark.parametrize(("gesture", "mode"), [(G.ONE, M.MANUAL), (G.TWO, M.SEMI)])
def test_select_needs_the_gesture_held(gesture: Gesture, mode: ControlMode) -> None:
    clock = Clock(SharedController(ControlConfig(select_hold_s=0.5)))
    cmds = clock.run(gesture, 0.45)
    assert clock.c.mode is M.SELECT and all(c.body_T_hand_target is None for c in cmds)
    clock.run(G.UNKNOWN, 0.1)  # a different gesture restarts the timer
    clock.run(gesture, 0.45)
    assert clock.c.mode is M.SELECT
    cmds = clock.run(gesture, 0.1)
    assert clock.c.mode is mode
    assert cmds[-1].body_T_hand_target is not None and cmds[-1].mode is mode
    assert f"enter_{mode.value}" in names(clock.c)


def test_switch_between_manual_and_semi_at_any_time_while_following() -> None:
    clock = in_mode(M.MANUAL)
    cmds = clock.run(G.TWO, 0.6)
    assert clock.c.mode is M.SEMI
    assert all(c.body_T_hand_target is not None for c in cmds)  # the arm keeps following while switching
    assert all(c.gripper_open_fraction is None for c in cmds)
    clock.run(G.FIST, 0.3)
    clock.run(G.ONE, 0.6)
    assert clock.c.mode is M.MANUAL
    assert names(clock.c).count("enter_manual") == 2 and names(clock.c).count("enter_semi") == 1


@pytest.mark.parametrize(("start", "gesture"), [(M.MANUAL, G.TWO), (M.SEMI, G.ONE)])
def test_refuses_to_switch_while_holding(start: ControlMode, gesture: Gesture) -> None:
    clock = in_mode(start)
    holding = ctx(holding=True)
    clock.run(gesture, 2.0, holding)
    assert clock.c.mode is start
    assert names(clock.c).count("switch_refused") == 1  # reported once per attempt, not every frame
    clock.run(gesture, 0.1, ctx(holding=False))  # released: the held gesture now switches
    assert clock.c.mode is not start


def test_select_is_left_even_while_holding() -> None:
    """SELECT can neither move nor release, so refusing would trap the operator."""
    clock = Clock(SharedController())
    cmds = clock.run(G.ONE, 0.6, ctx(holding=True))
    assert clock.c.mode is M.MANUAL
    assert all(c.gripper_open_fraction is None for c in cmds)


# -- manual mode and dropouts -----------------------------------------------------------------------------

def test_manual_gripper_gestures() -> None:
    clock = in_mode(M.MANUAL)
    close = clock.run(G.FIST, 0.2)
    assert all(c.gripper_open_fraction == 0.0 and c.source is CommandSource.MANUAL for c in close)
    for g in (G.UNKNOWN, G.ONE, G.TWO):
        keep = clock.run(g, 0.2)  # TWO shorter than select_hold_s: no switch
        assert all(c.gripper_open_fraction is None and c.body_T_hand_target is not None for c in keep)
    assert clock.c.mode is M.MANUAL
    opened = clock.run(G.OPEN_PALM, 0.2)
    assert all(c.gripper_open_fraction == 1.0 for c in opened)
    assert names(clock.c).count("gripper_close") == 1 and names(clock.c).count("gripper_open") == 1


def test_target_follows_the_mapping_with_roll() -> None:
    clock = in_mode(M.MANUAL)
    phi = 0.6
    cmd = clock.run(G.UNKNOWN, DT, roll=(-math.sin(phi / 2), 0.0, 0.0, math.cos(phi / 2)))[0]
    expected = AbsoluteMapping().target(WRIST, None, 0.0).translation
    assert cmd.body_T_hand_target is not None
    np.testing.assert_allclose(cmd.body_T_hand_target.translation, expected)
    np.testing.assert_allclose(cmd.body_T_hand_target.rotation[:, 0], [1.0, 0.0, 0.0], atol=1e-12)
    assert cmd.track_orientation == "position_roll"


@pytest.mark.parametrize("mode", [M.MANUAL, M.SEMI])
def test_losing_the_hand_mid_fist_keeps_the_gripper_closed(mode: ControlMode) -> None:
    clock = in_mode(mode)
    assert clock.run(G.FIST, 0.3)[-1].gripper_open_fraction == 0.0
    n_lost = names(clock.c).count("track_lost")
    for cmd in clock.run(G.NONE, 1.0) + clock.run(G.FIST, 0.5, wrist=None) + clock.run(G.NONE, 0.5, wrist=None):
        assert cmd.source is CommandSource.HOLD
        assert cmd.body_T_hand_target is None and cmd.gripper_open_fraction is None
    assert names(clock.c).count("track_lost") == n_lost + 1
    assert clock.run(G.FIST, 0.1)[-1].gripper_open_fraction == 0.0  # back: still closed, never opened


def test_no_wrist_holds_even_with_a_hand() -> None:
    clock = in_mode(M.MANUAL)
    cmd = clock.step(G.OPEN_PALM, wrist=None)
    assert cmd.body_T_hand_target is None and cmd.gripper_open_fraction is None
    assert "wrist" in cmd.reason


def test_non_finite_inputs_are_treated_as_missing() -> None:
    clock = in_mode(M.MANUAL)
    cmd = clock.step(G.FIST, wrist=(0.3, float("nan"), 0.1))
    assert cmd.body_T_hand_target is None and cmd.gripper_open_fraction is None
    bad_roll = clock.c.update(obs(clock.t, G.UNKNOWN, WRIST, (float("nan"), 0.0, 0.0, 1.0)), ctx())
    assert bad_roll.body_T_hand_target is not None  # follows with the last good roll
    assert np.all(np.isfinite(bad_roll.body_T_hand_target.matrix))
    with pytest.raises(InvalidInputError, match="t_s"):
        clock.c.update(obs(float("nan"), G.FIST), ctx())


def test_time_going_back_restarts_timers_without_crashing() -> None:
    clock = Clock(SharedController())
    clock.run(G.ONE, 0.4)
    clock.t = 0.0  # a looping recording restarts its clock
    clock.run(G.ONE, 0.2)
    assert clock.c.mode is M.SELECT  # 0.2 s since the reset is not enough
    assert "time_reset" in names(clock.c)
    clock.run(G.ONE, 0.4)
    assert clock.c.mode is M.MANUAL


# -- re-engagement ----------------------------------------------------------------------------------------

def test_engaging_far_from_the_hand_asks_for_a_planned_move_until_it_arrives() -> None:
    clock = Clock(SharedController(ControlConfig(replan_distance_m=0.15)))
    cmds = clock.run(G.ONE, 0.6, ctx(HAND_STOWED))
    assert cmds[-1].body_T_hand_target is not None and cmds[-1].planned
    assert clock.step(G.UNKNOWN, ctx(HAND_STOWED)).planned  # still far
    assert not clock.step(G.UNKNOWN, ctx(HAND_AT_TARGET)).planned  # arrived: differential moves again
    assert not clock.step(G.UNKNOWN, ctx(HAND_STOWED)).planned  # a fast hand while tracking is not a re-engage
    clock.run(G.NONE, 0.2, ctx(HAND_STOWED))  # lost ...
    assert clock.step(G.UNKNOWN, ctx(HAND_STOWED)).planned  # ... and re-engaged far away
    assert names(clock.c).count("engage") == 2


def test_clutch_reanchors_after_a_loss() -> None:
    cfg = ControlConfig(mapping="clutch", scale=1.0)
    clock = Clock(SharedController(cfg))
    clock.run(G.ONE, 0.6, ctx(HAND_STOWED), wrist=(0.3, 0.3, 0.1))
    assert isinstance(clock.c.mapping, ClutchMapping)
    moved = clock.run(G.UNKNOWN, DT, ctx(HAND_STOWED), wrist=(0.3, 0.3, 0.15))[0]
    assert moved.body_T_hand_target is not None and not moved.planned
    np.testing.assert_allclose(moved.body_T_hand_target.translation,
                               HAND_STOWED.translation + np.array([0.05, 0.0, 0.0]))
    clock.run(G.NONE, 0.3, wrist=None)
    elsewhere = Pose(np.eye(3), np.array([0.7, 0.1, 0.4]))
    back = clock.run(G.UNKNOWN, DT, ctx(elsewhere), wrist=(0.0, 0.5, 0.4))[0]
    assert back.body_T_hand_target is not None and not back.planned  # no lunge: anchored where the hand is
    np.testing.assert_allclose(back.body_T_hand_target.translation, elsewhere.translation)


# -- semi-autonomous mode and the grasp routine -----------------------------------------------------------

def start_grasp(clock: Clock, name: str = "bottle") -> ArmCommand:
    clock.run(G.UNKNOWN, 0.1)
    cmd = clock.step(G.FIST, ctx(object_under_hand=name))
    assert clock.c.mode is M.AUTO
    return cmd


def test_fist_over_an_object_requests_the_grasp() -> None:
    clock = in_mode(M.SEMI)
    cmd = start_grasp(clock, "cup")
    assert cmd.source is CommandSource.HOLD and cmd.mode is M.AUTO and cmd.gripper_open_fraction is None
    assert clock.c.wants_grasp
    request = clock.c.take_grasp_request()
    assert request is not None and request.object_name == "cup"
    assert clock.c.take_grasp_request() is None and not clock.c.wants_grasp
    assert names(clock.c)[-2:] == ["grasp_requested", "enter_auto"]
    for c in clock.run(G.FIST, 1.0, ctx(grasp_status=GraspStatus.RUNNING)):
        assert c.source is CommandSource.HOLD and c.mode is M.AUTO


def test_stale_status_on_the_entry_tick_is_ignored() -> None:
    clock = in_mode(M.SEMI)
    clock.run(G.UNKNOWN, 0.1)
    clock.step(G.FIST, ctx(object_under_hand="cup", grasp_status=GraspStatus.SUCCEEDED))
    assert clock.c.mode is M.AUTO


def test_semi_fist_over_nothing_closes_and_is_used_up() -> None:
    clock = in_mode(M.SEMI)
    assert clock.step(G.FIST).gripper_open_fraction == 0.0
    cmd = clock.step(G.FIST, ctx(object_under_hand="cup"))  # the closed fist moves over an object
    assert clock.c.mode is M.SEMI and cmd.gripper_open_fraction == 0.0
    clock.run(G.NONE, 0.3, wrist=None)  # a dropout does not make the fist new
    clock.step(G.FIST, ctx(object_under_hand="cup"))
    assert clock.c.mode is M.SEMI
    assert clock.step(G.OPEN_PALM).gripper_open_fraction == 1.0
    clock.step(G.FIST, ctx(object_under_hand="cup"))  # a new fist
    assert clock.c.mode is M.AUTO


def test_no_grasp_while_holding_or_without_a_wrist() -> None:
    clock = in_mode(M.SEMI)
    clock.run(G.UNKNOWN, 0.1)
    clock.step(G.FIST, ctx(object_under_hand="cup", holding=True))
    assert clock.c.mode is M.SEMI
    clock.run(G.UNKNOWN, 0.1)
    cmd = clock.step(G.FIST, ctx(object_under_hand="cup"), wrist=None)
    assert clock.c.mode is M.SEMI and cmd.body_T_hand_target is None


def test_manual_fist_over_an_object_only_closes() -> None:
    clock = in_mode(M.MANUAL)
    assert clock.step(G.FIST, ctx(object_under_hand="cup")).gripper_open_fraction == 0.0
    assert clock.c.mode is M.MANUAL and not clock.c.wants_grasp


def test_success_returns_to_semi_holding_and_the_held_fist_does_nothing() -> None:
    clock = in_mode(M.SEMI)
    start_grasp(clock)
    clock.run(G.FIST, 0.5, ctx(grasp_status=GraspStatus.RUNNING))
    grasped_at = Pose(np.eye(3), np.array([0.9, -0.3, 0.0]))
    done = ctx(grasped_at, holding=True, grasp_status=GraspStatus.SUCCEEDED)
    cmd = clock.step(G.FIST, done)
    assert clock.c.mode is M.SEMI and "grasp_succeeded" in names(clock.c)
    assert cmd.body_T_hand_target is not None and cmd.planned  # the routine left the hand far from the wrist
    assert cmd.gripper_open_fraction is None
    assert not clock.c.wants_grasp and not clock.c.abort_requested
    # The operator still holds the object and can release it with a new open palm.
    assert clock.step(G.OPEN_PALM, ctx(holding=True)).gripper_open_fraction == 1.0


@pytest.mark.parametrize(("status", "event"), [(GraspStatus.FAILED, "grasp_failed"),
                                               (GraspStatus.ABORTED, "grasp_aborted")])
def test_failure_returns_control_with_the_gripper_unchanged(status: GraspStatus, event: str) -> None:
    clock = in_mode(M.SEMI)
    start_grasp(clock)
    clock.run(G.FIST, 0.3, ctx(grasp_status=GraspStatus.RUNNING))
    cmds = clock.run(G.FIST, 0.3, ctx(grasp_status=status))
    assert clock.c.mode is M.SEMI
    assert event in names(clock.c) and "grasp_timeout" not in names(clock.c)
    assert all(c.gripper_open_fraction is None for c in cmds)
    assert cmds[0].body_T_hand_target is not None  # control is back at once
    clock.run(G.UNKNOWN, 0.1, ctx(grasp_status=status))
    clock.step(G.FIST, ctx(object_under_hand="bottle", grasp_status=status))  # and a retry is possible
    assert clock.c.mode is M.AUTO


def test_abort_by_open_palm_then_the_palm_does_not_drop_anything() -> None:
    clock = in_mode(M.SEMI, ControlConfig(abort_hold_s=0.5))
    start_grasp(clock)
    running = ctx(grasp_status=GraspStatus.RUNNING)
    clock.run(G.OPEN_PALM, 0.4, running)
    assert not clock.c.abort_requested
    cmds = clock.run(G.OPEN_PALM, 0.2, running)
    assert clock.c.abort_requested and clock.c.mode is M.AUTO
    assert all(c.source is CommandSource.HOLD for c in cmds)
    assert names(clock.c).count("abort_requested") == 1
    # The routine picked the object up just as it stopped: the palm that aborted must not release it.
    back = clock.run(G.OPEN_PALM, 0.5, ctx(holding=True, grasp_status=GraspStatus.ABORTED))
    assert clock.c.mode is M.SEMI
    assert all(c.gripper_open_fraction is None for c in back)
    assert not clock.c.abort_requested  # the routine has stopped: nothing left to abort
    clock.step(G.UNKNOWN, ctx(holding=True))
    assert clock.step(G.OPEN_PALM, ctx(holding=True)).gripper_open_fraction == 1.0


def test_a_gesture_held_through_a_mode_change_must_be_held_again() -> None:
    clock = in_mode(M.SEMI, ControlConfig(select_hold_s=0.5))
    start_grasp(clock)
    clock.run(G.ONE, 1.0, ctx(grasp_status=GraspStatus.RUNNING))  # ONE during AUTO selects nothing
    assert clock.c.mode is M.AUTO
    clock.run(G.ONE, 0.3, ctx(grasp_status=GraspStatus.FAILED))
    assert clock.c.mode is M.SEMI  # not straight on to MANUAL: the hold counts from the return
    clock.run(G.ONE, 0.3)
    assert clock.c.mode is M.MANUAL


def test_success_after_an_abort_request_clears_the_request() -> None:
    clock = in_mode(M.SEMI, ControlConfig(abort_hold_s=0.1))
    start_grasp(clock)
    clock.run(G.OPEN_PALM, 0.2, ctx(grasp_status=GraspStatus.RUNNING))
    assert clock.c.abort_requested
    clock.step(G.OPEN_PALM, ctx(holding=True, grasp_status=GraspStatus.SUCCEEDED))
    assert clock.c.mode is M.SEMI and not clock.c.abort_requested  # nothing is running any more


def test_an_ignored_abort_hands_control_back() -> None:
    clock = in_mode(M.SEMI, ControlConfig(abort_hold_s=0.2, abort_wait_s=1.0))
    start_grasp(clock)
    running = ctx(grasp_status=GraspStatus.RUNNING)
    clock.run(G.OPEN_PALM, 0.3, running)
    assert clock.c.take_abort_request()
    clock.run(G.OPEN_PALM, 0.9, running)
    assert clock.c.mode is M.AUTO
    clock.run(G.OPEN_PALM, 0.3, running)
    assert clock.c.mode is M.SEMI and "abort_unacknowledged" in names(clock.c)
    assert clock.c.abort_requested


def test_a_routine_that_never_finishes_times_out() -> None:
    clock = in_mode(M.SEMI, ControlConfig(auto_timeout_s=2.0))
    start_grasp(clock)
    t0 = clock.t
    for status in (GraspStatus.IDLE, GraspStatus.RUNNING):
        clock.run(G.FIST, 0.9, ctx(grasp_status=status))
    assert clock.c.mode is M.AUTO
    clock.run(G.FIST, 0.3, ctx(grasp_status=GraspStatus.RUNNING))
    assert clock.c.mode is M.SEMI
    timeout = [e for e in clock.c.events if e.name == "grasp_timeout"]
    assert len(timeout) == 1 and timeout[0].t_s - t0 == pytest.approx(2.0, abs=2 * DT)
    assert timeout[0].mode is M.SEMI
    assert clock.c.take_abort_request() and not clock.c.take_abort_request()
    assert not clock.c.wants_grasp


def test_reset_returns_to_select() -> None:
    clock = in_mode(M.SEMI)
    start_grasp(clock)
    clock.c.reset(clock.t)
    assert clock.c.mode is M.SELECT and not clock.c.wants_grasp
    assert clock.c.events[-1].name == "enter_select"
    assert clock.step(G.FIST).body_T_hand_target is None


# -- assist ---------------------------------------------------------------------------------------------

def test_assist_pulls_in_manual_only() -> None:
    cfg = ControlConfig(assist_enabled=True, assist_gain=0.2, assist_radius_m=0.4, assist_taper_m=0.0)
    p_target = HAND_AT_TARGET.translation
    near = ctx(nearest_object_body=p_target + np.array([0.1, 0.0, 0.0]))
    clock = in_mode(M.MANUAL, cfg)
    cmd = clock.step(G.UNKNOWN, near)
    assert cmd.source is CommandSource.ASSIST and cmd.body_T_hand_target is not None
    np.testing.assert_allclose(cmd.body_T_hand_target.translation, p_target + np.array([0.02, 0.0, 0.0]))
    far = clock.step(G.UNKNOWN, ctx(nearest_object_body=p_target + np.array([0.5, 0.0, 0.0])))
    assert far.source is CommandSource.MANUAL
    clock.run(G.TWO, 0.6, near)
    semi = clock.step(G.UNKNOWN, near)
    assert clock.c.mode is M.SEMI and semi.source is CommandSource.MANUAL
    assert semi.body_T_hand_target is not None
    np.testing.assert_allclose(semi.body_T_hand_target.translation, p_target)


def test_context_validation() -> None:
    with pytest.raises(InvalidInputError, match="nearest_object_body"):
        ctx(nearest_object_body=(0.0, float("nan"), 0.0))
    with pytest.raises(InvalidInputError, match="grasp_status"):
        ctx(grasp_status="maybe")
    with pytest.raises(InvalidInputError, match="object_under_hand"):
        ctx(object_under_hand="")
    assert ctx(grasp_status="running").grasp_status is GraspStatus.RUNNING


# -- properties over random streams -----------------------------------------------------------------------

raw_gestures = st.sampled_from([G.OPEN_PALM, G.FIST, G.ONE, G.TWO, G.UNKNOWN, G.NONE])
ticks = st.tuples(raw_gestures, st.sampled_from(["ok", "none", "nan"]), st.booleans(), st.booleans(),
                  st.sampled_from(list(GraspStatus)), st.floats(0.005, 0.2))


@settings(max_examples=150, deadline=None)
@given(stream=st.lists(ticks, min_size=1, max_size=120), clutch=st.booleans())
def test_random_streams_are_safe(stream: list[tuple], clutch: bool) -> None:
    """Through the real debouncer: the gripper opens only on a debounced open palm, never without a hand or
    wrist, no switch while holding, commands always finite."""
    cfg = ControlConfig(select_hold_s=0.2, abort_hold_s=0.2, auto_timeout_s=3.0,
                        mapping="clutch" if clutch else "absolute", assist_enabled=True)
    controller = SharedController(cfg)
    debouncer = GestureDebouncer(stable_frames=3)
    t, palm_run, palm_earned = 0.0, 0, False
    for i, (raw, wrist_kind, holding, over_object, status, dt) in enumerate(stream):
        t += dt
        stable = debouncer.update(estimate(raw))
        palm_run = palm_run + 1 if raw is G.OPEN_PALM else 0
        palm_earned = stable.gesture is G.OPEN_PALM and (palm_earned or palm_run >= 3)
        wrist = {"ok": (0.3 + 0.01 * (i % 7), 0.3, 0.1), "none": None, "nan": (float("nan"), 0.3, 0.1)}[wrist_kind]
        o = obs(t, stable.gesture, wrist, seq=i)
        before = controller.mode
        cmd = controller.update(o, ControlContext(HAND_STOWED, holding, status, "cup" if over_object else None,
                                                  (0.5, 0.3, 0.6)))
        after = controller.mode
        if cmd.gripper_open_fraction == 1.0:
            assert stable.gesture is G.OPEN_PALM and palm_earned
        if cmd.gripper_open_fraction == 0.0:
            assert stable.gesture is G.FIST
        if wrist_kind != "ok" or stable.gesture is G.NONE:
            assert cmd.body_T_hand_target is None and cmd.gripper_open_fraction is None
            assert cmd.source is CommandSource.HOLD
        if cmd.body_T_hand_target is not None:
            assert np.all(np.isfinite(cmd.body_T_hand_target.matrix))
        else:
            assert not cmd.planned
        if holding and {before, after} == {M.MANUAL, M.SEMI}:
            pytest.fail(f"switched {before} -> {after} while holding")
        assert cmd.mode is after
