"""The virtual operator: hand model, script, synthetic RGB-D source and scripted trackers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from camteleop.cameras import EndOfStream, open_source
from camteleop.cameras.synthetic import SyntheticSource
from camteleop.config import CameraConfig
from camteleop.errors import CameraError, InvalidInputError
from camteleop.geometry import rotation_from_rotvec
from camteleop.perception.gestures import GeometricGestureClassifier
from camteleop.perception.orientation import palm_orientation
from camteleop.types import Gesture, HandLandmarks
from camteleop.virtual.hand_model import GESTURE_DIGITS, gesture_landmarks_m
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
