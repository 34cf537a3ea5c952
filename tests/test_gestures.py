"""Digit extension, gestures, the debouncer and the classify-hand CLI, on the real landmark files and photos."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from camteleop.cli import main
from camteleop.errors import ConfigError, InvalidInputError
from camteleop.perception.gestures import (
    GeometricGestureClassifier,
    GestureDebouncer,
    gesture_from_digits,
    read_digits,
)
from camteleop.perception.hands import load_hand_landmarks
from camteleop.types import Gesture, GestureEstimate, HandLandmarks

EXPECTED_GESTURE = {"fist": Gesture.FIST, "pointing_up": Gesture.ONE, "victory": Gesture.TWO,
                    "thumb_up": Gesture.UNKNOWN}
COMMANDS = {Gesture.OPEN_PALM, Gesture.FIST, Gesture.ONE, Gesture.TWO}


def _expected(path: Path) -> tuple[tuple[bool, ...], int, str]:
    data = json.loads(path.read_text())
    return tuple(bool(d) for d in data["digits_thumb_to_pinky"]), int(data["count"]), str(data["gesture"])


def _image_only(hand: HandLandmarks) -> HandLandmarks:
    return HandLandmarks(hand.image_xyz, None, hand.handedness, hand.score, hand.image_size)


# ----------------------------------------------------------------------------------------- real landmark files


def test_landmark_files_give_expected_digits_count_and_gesture(hand_landmark_files: list[Path]) -> None:
    classifier = GeometricGestureClassifier()
    assert len(hand_landmark_files) >= 6
    for path in hand_landmark_files:
        digits, count, gesture = _expected(path)
        hand = load_hand_landmarks(path)
        assert hand.world_m is not None
        for variant in (hand, _image_only(hand)):  # world landmarks, and the image-only fallback
            est = classifier.classify(variant)
            assert est.digits == digits, f"{path.name}: {est}"
            assert est.count == count
            assert est.gesture is EXPECTED_GESTURE[gesture]
            assert 0.5 <= est.confidence <= 1.0


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


_axis = st.tuples(*[st.floats(-1, 1) for _ in range(3)]).filter(lambda v: np.linalg.norm(v) > 0.1)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(axis=_axis, angle=st.floats(-math.pi, math.pi), mirror=st.booleans(), scale=st.floats(0.3, 3.0),
       seed=st.integers(0, 2**31 - 1), use_world=st.booleans())
def test_digits_survive_rotation_mirroring_scale_and_noise(hand_landmark_files: list[Path], axis: tuple[float, ...],
                                                            angle: float, mirror: bool, scale: float, seed: int,
                                                            use_world: bool) -> None:
    classifier = GeometricGestureClassifier()
    rng = np.random.default_rng(seed)
    R = _rotation(np.array(axis), angle)
    for path in hand_landmark_files:
        digits, count, _ = _expected(path)
        hand = load_hand_landmarks(path)
        assert hand.world_m is not None
        points = np.array(hand.world_m if use_world else hand.image_xyz)
        centre = points.mean(axis=0)
        palm = float(np.linalg.norm(points[9] - points[0]))
        moved = (points - centre) @ R.T * scale
        if mirror:
            moved[:, 0] = -moved[:, 0]
        moved += rng.normal(0.0, 0.01 * palm * scale, moved.shape)  # 1 % of the palm length
        side = hand.handedness if not mirror else {"Left": "Right", "Right": "Left"}[str(hand.handedness)]
        variant = HandLandmarks(hand.image_xyz, moved, side) if use_world else HandLandmarks(moved + 0.5, None, side)
        est = classifier.classify(variant)
        assert est.digits == digits, f"{path.name}: {est}"
        assert est.count == count


# ----------------------------------------------------------------------------------------- real photos


def test_photos_give_labelled_digits(hand_photos: Path) -> None:
    import cv2

    from camteleop.perception.hands import MediaPipeHandTracker

    rows = list(csv.DictReader((hand_photos / "labels.csv").open()))
    classifier = GeometricGestureClassifier()
    detected, wrong = 0, []
    with MediaPipeHandTracker(static_image_mode=True, handedness="any") as tracker:
        for row in rows:
            bgr = cv2.imread(str(hand_photos / row["file"]))
            hand = tracker.detect(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            if hand is None:
                continue
            detected += 1
            est = classifier.classify(hand)
            expected = tuple(row[d] == "1" for d in ("thumb", "index", "middle", "ring", "pinky"))
            if est.digits != expected or est.count != int(row["count"]):
                wrong.append((row["file"], est.digits, expected))
    # MediaPipe 0.10.21 misses 2 of the 20 (a small, dark person; a small person in a tall image).
    assert detected >= 16, f"only {detected} of {len(rows)} photos had a hand"
    assert not wrong, wrong


# ----------------------------------------------------------------------------------------- classifier


def _synthetic(finger_flex_deg: float, thumb_out: bool) -> HandLandmarks:
    """A right hand in metres (palm frame: x to the fingers, y to the little finger, z out of the palm)."""
    p = np.zeros((21, 3))
    for base, (x, y) in {5: (0.085, -0.03), 9: (0.09, 0.0), 13: (0.085, 0.018), 17: (0.075, 0.035)}.items():
        p[base] = (x, y, 0.0)
        direction, bend = 0.0, math.radians(finger_flex_deg) / 3  # equal share at MCP, PIP, DIP
        for k, length in enumerate((0.04, 0.025, 0.02)):
            direction += bend
            p[base + k + 1] = p[base + k] + length * np.array([math.cos(direction), 0.0, math.sin(direction)])
    p[1], p[2] = (0.02, -0.02, 0.0), (0.04, -0.045, 0.01)
    p[3], p[4] = ((0.055, -0.07, 0.02), (0.07, -0.09, 0.025)) if thumb_out else ((0.06, -0.03, 0.03),
                                                                                 (0.065, 0.0, 0.035))
    return HandLandmarks(p + 0.5, p, "Right")


@pytest.mark.parametrize(("flex", "thumb", "gesture", "count"), [
    (0.0, True, Gesture.OPEN_PALM, 5), (0.0, False, Gesture.OPEN_PALM, 4), (220.0, False, Gesture.FIST, 0),
    (220.0, True, Gesture.UNKNOWN, 1)])
def test_synthetic_hands_follow_the_anatomical_thresholds(flex: float, thumb: bool, gesture: Gesture,
                                                          count: int) -> None:
    est = GeometricGestureClassifier().classify(_synthetic(flex, thumb))
    assert est.gesture is gesture
    assert est.count == count
    assert est.confidence == pytest.approx(1.0)


def test_confidence_falls_near_the_threshold_and_becomes_unknown() -> None:
    near = GeometricGestureClassifier(min_confidence=0.5).classify(_synthetic(100.0, False))
    assert near.digits == (False, True, True, True, True)  # 100-107 < 120 degrees: still extended
    assert 0.2 < near.confidence < 0.5
    assert near.gesture is Gesture.UNKNOWN
    relaxed = GeometricGestureClassifier(min_confidence=0.2).classify(_synthetic(100.0, False))
    assert relaxed.gesture is Gesture.OPEN_PALM
    assert relaxed.confidence == near.confidence
    assert read_digits(_synthetic(130.0, False)).digits == (False,) * 5


def test_no_hand_is_none() -> None:
    assert GeometricGestureClassifier().classify(None) == GestureEstimate.none()


def test_gesture_table() -> None:
    assert gesture_from_digits((False, True, False, False, False)) is Gesture.ONE
    assert gesture_from_digits((True, True, False, False, False)) is Gesture.UNKNOWN  # "L": 1 or 2? neither
    assert gesture_from_digits((False, True, True, False, False)) is Gesture.TWO
    assert gesture_from_digits((True, True, True, True, True)) is Gesture.OPEN_PALM
    assert gesture_from_digits((False, False, False, False, False)) is Gesture.FIST
    assert gesture_from_digits((True, False, False, False, True)) is Gesture.UNKNOWN


def test_degenerate_hand_and_bad_settings_are_rejected() -> None:
    with pytest.raises(InvalidInputError, match="degenerate"):
        GeometricGestureClassifier().classify(HandLandmarks(np.zeros((21, 3))))
    with pytest.raises(ConfigError):
        GeometricGestureClassifier(min_confidence=2.0)
    with pytest.raises(ConfigError):
        GestureDebouncer(0)


# ----------------------------------------------------------------------------------------- debouncer


def _est(gesture: Gesture, count: int | None = None) -> GestureEstimate:
    counts = {Gesture.OPEN_PALM: 5, Gesture.FIST: 0, Gesture.ONE: 1, Gesture.TWO: 2, Gesture.UNKNOWN: 3,
              Gesture.NONE: 0}
    return GestureEstimate(gesture, count=counts[gesture] if count is None else count, confidence=0.9)


def test_debouncer_needs_n_identical_frames() -> None:
    deb = GestureDebouncer(3)
    out = [deb.update(_est(g)).gesture for g in [Gesture.FIST] * 4]
    assert out == [Gesture.NONE, Gesture.NONE, Gesture.FIST, Gesture.FIST]


def test_flicker_never_emits_a_command() -> None:
    deb = GestureDebouncer(3)
    seq = [Gesture.NONE, Gesture.OPEN_PALM, Gesture.OPEN_PALM, Gesture.NONE, Gesture.ONE, Gesture.TWO,
           Gesture.OPEN_PALM, Gesture.UNKNOWN, Gesture.OPEN_PALM, Gesture.OPEN_PALM, Gesture.NONE] * 5
    assert {deb.update(_est(g)).gesture for g in seq} == {Gesture.NONE}


def test_lost_hand_never_becomes_open_palm_and_holds_a_fist_through_a_dropout() -> None:
    deb = GestureDebouncer(3)
    for _ in range(3):
        deb.update(_est(Gesture.FIST))
    assert deb.stable.gesture is Gesture.FIST
    # A two-frame dropout keeps the fist (the gripper stays closed) ...
    assert [deb.update(GestureEstimate.none()).gesture for _ in range(2)] == [Gesture.FIST] * 2
    assert deb.update(_est(Gesture.FIST)).gesture is Gesture.FIST
    # ... a longer loss gives NONE, and NONE stays NONE however long the hand is gone.
    outs = [deb.update(GestureEstimate.none()).gesture for _ in range(50)]
    assert outs[:2] == [Gesture.FIST] * 2
    assert set(outs[2:]) == {Gesture.NONE}
    deb.reset()
    assert deb.stable.gesture is Gesture.NONE


def test_a_changed_count_is_a_new_reading() -> None:
    deb = GestureDebouncer(2)
    deb.update(_est(Gesture.UNKNOWN, 3))
    deb.update(_est(Gesture.UNKNOWN, 3))
    assert deb.stable.count == 3
    assert deb.update(_est(Gesture.UNKNOWN, 1)).count == 3
    assert deb.update(_est(Gesture.UNKNOWN, 1)).count == 1


@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 6), seq=st.lists(st.sampled_from(list(Gesture)), min_size=1, max_size=60))
def test_every_output_change_is_backed_by_n_identical_frames(n: int, seq: list[Gesture]) -> None:
    deb = GestureDebouncer(n)
    previous = Gesture.NONE
    for t, g in enumerate(seq):
        out = deb.update(_est(g)).gesture
        if out is not previous:
            assert t + 1 >= n and all(s is out for s in seq[t + 1 - n:t + 1]), (t, seq)
        if out in COMMANDS:
            assert out in seq[: t + 1]
        previous = out


# ----------------------------------------------------------------------------------------- CLI


def test_cli_on_landmark_files(hand_landmark_files: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["classify-hand", "--json", *map(str, hand_landmark_files)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == len(hand_landmark_files)
    for path, line in zip(hand_landmark_files, lines, strict=True):
        rec = json.loads(line)
        digits, count, gesture = _expected(path)
        assert set(rec) == {"path", "detected", "digits", "count", "gesture", "confidence"}
        assert rec["path"] == str(path)
        assert rec["detected"] is True
        assert rec["digits"] == [int(d) for d in digits]
        assert rec["count"] == count
        assert rec["gesture"] == EXPECTED_GESTURE[gesture].value


def test_cli_on_a_photo_and_handedness_filter(hand_photos: Path, hand_landmark_files: list[Path],
                                              capsys: pytest.CaptureFixture[str]) -> None:
    photo = hand_photos / "one_0a71a6e8.jpg"
    assert main(["classify-hand", "--json", str(photo)]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["detected"] and rec["gesture"] == "one" and rec["digits"] == [0, 1, 0, 0, 0]
    # The landmark files are right hands: asking for a left one finds nothing.
    assert main(["classify-hand", "--json", "--handedness", "left", str(hand_landmark_files[0])]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["detected"] is False and rec["gesture"] == "none" and rec["count"] == 0
    assert main(["classify-hand", str(hand_landmark_files[0])]) == 0
    assert hand_landmark_files[0].name in capsys.readouterr().out


def test_cli_reports_bad_paths_and_goes_on(tmp_path: Path, hand_landmark_files: list[Path],
                                           capsys: pytest.CaptureFixture[str],
                                           caplog: pytest.LogCaptureFixture) -> None:
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    not_image = tmp_path / "notes.jpg"
    not_image.write_text("hello")
    good = str(hand_landmark_files[0])
    code = main(["classify-hand", "--json", str(tmp_path / "missing.png"), str(broken), str(not_image), good])
    assert code == 2
    captured = capsys.readouterr()
    recs = [json.loads(line) for line in captured.out.strip().splitlines()]
    assert [r["path"] for r in recs] == [str(tmp_path / "missing.png"), str(broken), str(not_image), good]
    assert "not found" in recs[0]["error"]
    assert "not valid JSON" in recs[1]["error"]
    assert "cannot read" in recs[2]["error"]
    assert recs[3]["detected"] is True
    assert "Traceback" not in captured.err + captured.out
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 3 and "missing.png" in errors[0]


def test_cli_bad_option_is_a_clear_error(hand_landmark_files: list[Path], caplog: pytest.LogCaptureFixture) -> None:
    assert main(["classify-hand", "--min-confidence", "3", str(hand_landmark_files[0])]) == 2
    assert any("min_confidence" in r.getMessage() for r in caplog.records)
