"""The virtual operator: hand model, script, synthetic RGB-D source and scripted trackers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from camteleop.cameras import EndOfStream, open_source
from camteleop.cameras.synthetic import SyntheticSource
from camteleop.config import CameraConfig, ControlConfig
from camteleop.control.mapping import axis_matrix
from camteleop.errors import CameraError, InvalidInputError
from camteleop.geometry import Pose, rotation_from_rotvec
from camteleop.perception.gestures import GeometricGestureClassifier
from camteleop.perception.orientation import palm_orientation
from camteleop.types import Gesture, HandLandmarks
from camteleop.virtual.hand_model import GESTURE_DIGITS, gesture_landmarks_m
from camteleop.virtual.operator import CheckHeld, MoveTo, OperatorView, Show, VirtualOperator
from camteleop.virtual.script import Keyframe, OperatorScript, demo_script, minimum_jerk
from camteleop.virtual.trackers import ScriptedBodyTracker, ScriptedHandTracker, TrackerNoise

CLASSIFIER = GeometricGestureClassifier()


@settings(max_examples=40, deadline=None)
@given(gesture=st.sampled_from(list(GESTURE_DIGITS)), rotvec=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
       side=st.sampled_from(["right", "left"]))
def test_model_hands_are_classified_as_scripted(gesture: Gesture, rotvec: list[float], side: str) -> None:
    # The scripted hands must read as their gesture to the same classifier real MediaPipe hands go through.
    world = gesture_landmarks_m(gesture, side) @ rotation_from_rotvec(rotvec).T
    hand = HandLandmarks(np.zeros((21, 3)) + 0.5, world, side.capitalize(), 1.0, (640, 480))
    estimate = CLASSIFIER.classify(hand)
    assert estimate.gesture is gesture
    assert estimate.digits == GESTURE_DIGITS[gesture]


def test_minimum_jerk_profile() -> None:
    assert minimum_jerk(0.0) == 0.0
    assert minimum_jerk(1.0) == 1.0
    assert minimum_jerk(0.5) == pytest.approx(0.5)
    s = np.linspace(0, 1, 101)
    values = np.array([minimum_jerk(x) for x in s])
    assert np.all(np.diff(values) >= 0)
    # Zero velocity at both ends.
    assert (values[1] - values[0]) < 1e-4
    assert (values[-1] - values[-2]) < 1e-4


def test_script_interpolates_and_rejects_bad_keyframes() -> None:
    script = OperatorScript("t", (Keyframe(0.0, (0, 0, 0)), Keyframe(1.0, (0.2, 0, 0), Gesture.FIST)))
    assert script.at(0.5).p_wrist_marker[0] == pytest.approx(0.1)
    assert script.at(0.5).speed_mps == pytest.approx(0.2 * 1.875)  # peak of the min-jerk speed profile
    assert script.at(2.0).gesture is Gesture.FIST
    with pytest.raises(InvalidInputError, match="must increase"):
        OperatorScript("bad", (Keyframe(1.0, (0, 0, 0)), Keyframe(1.0, (0, 0, 0))))


def test_synthetic_depth_matches_the_rendered_wrist() -> None:
    source = open_source(CameraConfig(source="synthetic", realtime=False))
    assert isinstance(source, SyntheticSource)
    with source:
        for _ in range(40):
            frame = source.read()
        truth = source.truth(frame.seq)
        assert frame.depth_m is not None
        u, v = np.round(frame.intrinsics.project(truth.p_wrist_camera)).astype(int)
        patch = frame.depth_m[v - 2:v + 3, u - 2:u + 3]
        # The camera sees the near surface of the wrist (2.5 cm radius) with D435-like noise.
        assert np.nanmedian(patch) == pytest.approx(truth.p_wrist_camera[2] - 0.025, abs=0.02)
        assert np.isnan(frame.depth_m).mean() == pytest.approx(0.02, abs=0.01)
        with pytest.raises(CameraError, match="no ground truth"):
            source.truth(frame.seq + 5)


def test_synthetic_source_ends_or_loops() -> None:
    script = OperatorScript("short", (Keyframe(0.0, (0.3, 0.3, 0.1)), Keyframe(0.2, (0.35, 0.3, 0.1))))
    with SyntheticSource(CameraConfig(source="synthetic", realtime=False, fps=10), script) as source:
        frames = list(source)
        assert len(frames) == 3
        with pytest.raises(EndOfStream):
            source.read()
    with SyntheticSource(CameraConfig(source="synthetic", realtime=False, fps=10, loop=True), script) as source:
        seqs = [source.read().seq for _ in range(7)]
        assert seqs == list(range(7))


def test_scripted_trackers_follow_the_truth_with_noise() -> None:
    cfg = CameraConfig(source="synthetic", realtime=False)
    with SyntheticSource(cfg, demo_script()) as source:
        body = ScriptedBodyTracker(source, TrackerNoise(pixel_sigma_px=1.0, dropout_prob=0.0, outlier_prob=0.0))
        hands = ScriptedHandTracker(source, TrackerNoise(pixel_sigma_px=0.0, dropout_prob=0.0, outlier_prob=0.0,
                                                         world_sigma_m=0.0))
        errors = []
        for _ in range(60):
            frame = source.read()
            truth = source.truth(frame.seq)
            det = body.detect_frame(frame)
            assert det is not None
            errors.append(np.linalg.norm(np.array(det.uv_px) - frame.intrinsics.project(truth.p_wrist_camera)))
            hand = hands.detect_frame(frame)
            if truth.p_hand_camera is None:
                assert hand is None
                continue
            assert hand is not None
            assert CLASSIFIER.classify(hand).gesture is truth.gesture
            # The roll the pipeline computes from the image landmarks agrees with the hand's true palm normal.
            orientation = palm_orientation(hand)
            true_normal = truth.camera_R_hand[:, 2]
            assert np.dot(orientation.normal_camera, true_normal) > 0.95
        assert 0.5 < np.mean(errors) < 2.5
        with pytest.raises(InvalidInputError, match="detect_frame"):
            body.detect(frame.color)


def test_tracker_noise_is_validated() -> None:
    with pytest.raises(InvalidInputError, match="dropout_prob"):
        TrackerNoise(dropout_prob=1.5)
    with pytest.raises(InvalidInputError, match="pixel_sigma_px"):
        TrackerNoise(pixel_sigma_px=-1)


class _Robot:
    """What the reactive operator sees: a hand that reaches every goal at once, a can that a slipped grasp pushed."""

    def __init__(self) -> None:
        self.hand = np.array([0.6, 0.0, 0.3])
        self.can = np.array([0.72, 0.16, -0.12])
        self.holding: bool | None = False

    def view(self) -> OperatorView:
        return OperatorView(Pose(translation=self.hand), holding=self.holding, objects_p_body={"can": self.can})


def _grasp_phases() -> list:
    return [MoveTo(np.zeros(3), 0.0, Gesture.OPEN_PALM, "above", on_object=("can", np.array([0.0, 0.0, 0.3]))),
            Show(Gesture.FIST, 0.5, "fist"),
            MoveTo(np.zeros(3), 0.0, Gesture.FIST, "lift", correct=False, on_object=("can", np.array([0, 0, 0.5]))),
            CheckHeld(Gesture.FIST, 0.3, "did it come up?", back=3, tries=2),
            Show(Gesture.OPEN_PALM, 0.5, "release")]


def _run(robot: _Robot, operator: VirtualOperator, until_s: float, on_phase=None) -> list[str]:
    labels: list[str] = []
    t = 0.0
    while t < until_s and not operator.done:
        operator.at(t)
        phase = operator.phase
        if phase is not None and (not labels or labels[-1] != phase.label):
            labels.append(phase.label)
            if on_phase is not None:
                on_phase(phase.label)
        if isinstance(phase, MoveTo):
            robot.hand = np.asarray(phase.p_body, float).copy()  # the robot reaches it
        t += 1 / 30
    return labels


def test_operator_aims_again_at_the_object_where_it_is_when_a_grasp_slipped() -> None:
    robot = _Robot()
    aims: list[np.ndarray] = []

    def moved(label: str) -> None:
        if label == "above":
            aims.append(robot.hand.copy())
            robot.can = robot.can + np.array([-0.05, 0.0, 0.0])  # every failed grasp pushes the can 5 cm

    operator = VirtualOperator(_grasp_phases(), ControlConfig(), robot.view)
    labels = _run(robot, operator, 60.0, moved)
    # Two tries more, then the operator goes on (a person gives up rather than loop for ever).
    assert labels == ["above", "fist", "lift", "did it come up?"] * 3 + ["release"]
    assert operator.done
    first_aim = operator.phases[0]
    assert isinstance(first_aim, MoveTo)
    # Each try aims where the can stands then (it was pushed 5 cm after each aim was taken).
    np.testing.assert_allclose(first_aim.p_body, np.array([0.62, 0.16, 0.18]), atol=1e-9)


@pytest.mark.parametrize("holding", [True, None])
def test_operator_goes_on_when_the_grasp_held_or_nobody_can_tell(holding: bool | None) -> None:
    robot = _Robot()
    robot.holding = holding
    operator = VirtualOperator(_grasp_phases(), ControlConfig(), robot.view)
    assert _run(robot, operator, 60.0) == ["above", "fist", "lift", "did it come up?", "release"]


def test_a_correcting_operator_goes_on_when_the_robot_hand_stopped_short() -> None:
    """Lowering an object into the box: it stands on the floor 3 cm early; the operator sees the hand stop."""
    robot = _Robot()
    robot.holding = True
    down = MoveTo(np.array([0.4, -0.55, -0.30]), 0.0, Gesture.FIST, "lower", hold_s=0.4, wait_s=6.0)
    operator = VirtualOperator([down, Show(Gesture.OPEN_PALM, 0.5, "release")], ControlConfig(), robot.view)
    stopped = np.array([0.4, -0.55, -0.27])  # out of the 1.5 cm tolerance
    t, switched = 0.0, None
    while t < 20.0 and switched is None:
        operator.at(t)
        if operator.phase is not down:
            switched = t
        robot.hand = stopped.copy()
        t += 1 / 30
    assert switched is not None
    # The move itself, the hold, then half a second of a still hand: well before the 6 s wait is over.
    assert down.move_s + down.hold_s + 0.5 <= switched < down.move_s + down.hold_s + 1.0


@pytest.mark.parametrize("landings", [1, 5])
def test_operator_lifts_and_aims_again_when_the_jaws_come_down_on_the_object(landings: int) -> None:
    """Lowering the open jaws beside the can, the hand stops 6 cm high (on the can's rim): a person sees it."""
    robot = _Robot()
    goal = np.array([0.67, 0.14, 0.065])
    above = MoveTo(goal + np.array([0.0, 0.0, 0.1]), 0.0, Gesture.OPEN_PALM, "just above", hold_s=0.3)
    down = MoveTo(goal, 0.0, Gesture.OPEN_PALM, "down", speed_mps=0.08, hold_s=1.2, landed_back=1)
    operator = VirtualOperator([above, down, Show(Gesture.FIST, 0.5, "fist")], ControlConfig(), robot.view)
    labels: list[str] = []
    left_down_after: list[float] = []
    t, t_down = 0.0, 0.0
    while t < 60.0 and not operator.done:
        operator.at(t)
        phase = operator.phase
        label = phase.label if phase is not None else "done"
        if not labels or labels[-1] != label:
            if labels and labels[-1] == "down":
                left_down_after.append(t - t_down)
            t_down = t
            labels.append(label)
        if phase is down and labels.count("down") <= landings:
            robot.hand = goal + np.array([0.0, 0.0, 0.06])  # on the rim
        elif isinstance(phase, MoveTo):
            robot.hand = np.asarray(phase.p_body, float).copy()
        t += 1 / 30
    # One landing: a second try that reaches the goal. More: two tries more (landing_tries), then a person
    # goes on with the hand where it stopped rather than loop for ever.
    tries = 2 if landings == 1 else 3
    assert labels == ["just above", "down"] * tries + ["fist", "done"]
    # Each landing is seen soon after the wrist went 4 cm below the hand, before the slow move would have ended.
    assert down.move_s > 1.0
    assert all(dt < down.move_s for dt in left_down_after[:min(landings, 2)])
    assert landings == 1 or left_down_after[2] > down.move_s + down.hold_s


def test_a_robot_lagging_behind_a_slow_descent_has_not_landed() -> None:
    """The hand follows the wrist 0.25 s late (Spot: 0.22 s): 3-4 cm behind at the fastest, not a landing."""
    robot = _Robot()
    goal = np.array([0.67, 0.14, 0.065])
    robot.hand = goal + np.array([0.0, 0.0, 0.1])
    above = MoveTo(robot.hand.copy(), 0.0, Gesture.OPEN_PALM, "just above", hold_s=0.3)
    down = MoveTo(goal, 0.0, Gesture.OPEN_PALM, "down", speed_mps=0.08, hold_s=1.2, landed_back=1)
    operator = VirtualOperator([above, down, Show(Gesture.FIST, 0.5, "fist")], ControlConfig(), robot.view)
    control = ControlConfig()
    a, scale, offset = axis_matrix(control.axis_map), control.scale, np.asarray(control.offset_m)
    sent: list[np.ndarray] = []
    labels: list[str] = []
    behind_m = 0.0
    dt = 1 / 30
    t = 0.0
    while t < 30.0 and not operator.done:
        truth = operator.at(t)
        sent.append(offset + scale * a @ truth.p_wrist_marker)
        robot.hand = sent[max(0, len(sent) - 1 - round(0.25 / dt))]
        if operator.phase is down:
            behind_m = max(behind_m, float(robot.hand[2] - sent[-1][2]))
        label = operator.phase.label if operator.phase is not None else "done"
        if not labels or labels[-1] != label:
            labels.append(label)
        t += dt
    assert labels == ["just above", "down", "fist", "done"]
    assert 0.03 < behind_m < 0.04  # a real lag, just below LANDED_M
