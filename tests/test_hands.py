"""MediaPipe hand tracker on real photos (handedness, mirroring, the raised hand) and the landmarks JSON loader."""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from camteleop.errors import ConfigError, InvalidInputError, TrackingError
from camteleop.perception.hands import MediaPipeHandTracker, hand_from_mapping, load_hand_landmarks
from camteleop.perception.orientation import palm_orientation
from camteleop.types import HandLandmarks


def _rgb(path: Path) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(path))
    assert bgr is not None, path
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def any_tracker() -> Iterator[MediaPipeHandTracker]:
    with MediaPipeHandTracker(static_image_mode=True, handedness="any") as tracker:
        yield tracker


# Photos whose printed T-shirt text reads the right way round, so they are not mirrored:
# one_0a0ef3d2 raises the hand on the image's left (the person's right), one_0a71a6e8 on the image's right.
@pytest.mark.parametrize(("name", "side", "image_left"), [("one_0a0ef3d2.jpg", "Right", True),
                                                          ("one_0a71a6e8.jpg", "Left", False)])
def test_handedness_is_the_persons_side(hand_photos: Path, any_tracker: MediaPipeHandTracker, name: str, side: str,
                                        image_left: bool) -> None:
    image = _rgb(hand_photos / name)
    hand = any_tracker.detect(image)
    assert hand is not None
    assert hand.handedness == side
    assert bool(hand.image_xyz[0, 0] < 0.5) == image_left
    assert hand.image_size == (image.shape[1], image.shape[0])
    assert hand.world_m is not None and 0.05 < np.linalg.norm(hand.world_m[9] - hand.world_m[0]) < 0.15
    assert 0.5 <= hand.score <= 1.0
    # The same photo mirrored (a selfie view) and declared mirrored gives the same anatomical side.
    with MediaPipeHandTracker(static_image_mode=True, handedness="any", mirrored=True) as selfie:
        flipped = selfie.detect(np.ascontiguousarray(image[:, ::-1]))
    assert flipped is not None and flipped.handedness == side
    assert flipped.image_xyz[0, 0] == pytest.approx(1.0 - hand.image_xyz[0, 0], abs=0.02)


def test_requested_side_and_raised_hand(hand_photos: Path, any_tracker: MediaPipeHandTracker) -> None:
    # one_0a0ef3d2: the raised right hand points, the left hand hangs at the bottom right of the image.
    image = _rgb(hand_photos / "one_0a0ef3d2.jpg")
    raised = any_tracker.detect(image)
    assert raised is not None and raised.handedness == "Right"
    with MediaPipeHandTracker(static_image_mode=True, handedness="left") as left_tracker:
        resting = left_tracker.detect(image)
    assert resting is not None and resting.handedness == "Left"
    assert resting.image_xyz[0, 1] > raised.image_xyz[0, 1] + 0.2  # lower in the image
    assert resting.image_xyz[0, 0] > 0.5


def test_palm_normal_points_to_the_curled_fingers_on_real_photos(hand_photos: Path,
                                                                 any_tracker: MediaPipeHandTracker) -> None:
    """Fingers curl towards the palm: with the detected side, the normal must point to the curled tips."""
    rows = [r for r in csv.DictReader((hand_photos / "labels.csv").open()) if r["middle"] == r["ring"] == "0"]
    checked = 0
    for row in rows:
        hand = any_tracker.detect(_rgb(hand_photos / row["file"]))
        if hand is None:
            continue
        assert hand.world_m is not None
        # The world landmarks' 3D shape is the more reliable one for which side the tips are on.
        shape = HandLandmarks(hand.world_m, None, hand.handedness)
        n = np.array(palm_orientation(shape).normal_camera)
        tips = (hand.world_m[12] + hand.world_m[16]) / 2 - hand.world_m[0]
        assert tips @ n > 0, row["file"]
        checked += 1
    assert checked >= 10


def test_no_hand_in_a_blank_image(any_tracker: MediaPipeHandTracker) -> None:
    assert any_tracker.detect(np.full((240, 320, 3), 127, np.uint8)) is None


def test_astronaut_photo_has_no_raised_hand_or_a_valid_one(any_tracker: MediaPipeHandTracker) -> None:
    skimage_data = pytest.importorskip("skimage.data")
    hand = any_tracker.detect(skimage_data.astronaut())
    assert hand is None or (hand.image_size == (512, 512) and hand.handedness in ("Left", "Right"))


@pytest.mark.parametrize("bad", [np.zeros((10, 10, 3), np.float32), np.zeros((10, 10), np.uint8),
                                 np.zeros((10, 10, 4), np.uint8), np.zeros((0, 10, 3), np.uint8), [[1, 2, 3]]])
def test_bad_images_are_rejected(any_tracker: MediaPipeHandTracker, bad: object) -> None:
    with pytest.raises(InvalidInputError, match="color_rgb"):
        any_tracker.detect(bad)  # type: ignore[arg-type]


def test_bad_arguments_and_closed_tracker() -> None:
    with pytest.raises(ConfigError, match="handedness"):
        MediaPipeHandTracker(handedness="both")
    with pytest.raises(ConfigError, match="min_score"):
        MediaPipeHandTracker(min_score=1.5)
    with pytest.raises(ConfigError, match="model_complexity"):
        MediaPipeHandTracker(model_complexity=2)
    tracker = MediaPipeHandTracker(static_image_mode=True)
    tracker.close()
    tracker.close()
    with pytest.raises(TrackingError, match="closed"):
        tracker.detect(np.zeros((32, 32, 3), np.uint8))


# ----------------------------------------------------------------------------------------- landmarks JSON


def test_real_landmark_files_load(hand_landmark_files: list[Path]) -> None:
    for path in hand_landmark_files:
        hand = load_hand_landmarks(path)
        assert hand.image_xyz.shape == (21, 3) and hand.world_m is not None
        assert hand.handedness == json.loads(path.read_text())["handedness"]
        assert hand.image_size is None


def _valid() -> dict[str, object]:
    return {"landmarks": [[0.5 + 0.01 * i, 0.5, 0.0] for i in range(21)]}


@pytest.mark.parametrize(("change", "message"), [
    ({"landmarks": [[0.1, 0.2, 0.3]] * 20}, "21"),
    ({"landmarks": [[0.1, 0.2, 0.3, 0.4]] * 21}, "21"),
    ({"landmarks": "nope"}, "landmarks"),
    ({"landmarks": [[0.1, "a", 0.3]] * 21}, "landmarks"),
    ({"landmarks": [[float("nan"), 0.2, 0.3]] * 21}, "NaN"),
    ({"world_landmarks": [[0.0, 0.0, 0.0]] * 3}, "world_landmarks"),
    ({"handedness": "both"}, "handedness"),
    ({"score": 7}, "score"),
    ({"image_size": [640]}, "image_size"),
])
def test_malformed_landmarks_are_rejected(change: dict[str, object], message: str) -> None:
    data = {**_valid(), **change}
    with pytest.raises(InvalidInputError, match=message):
        hand_from_mapping(data, source="test.json")


def test_landmark_mapping_fields() -> None:
    hand = hand_from_mapping({**_valid(), "handedness": "left", "score": 0.7, "image_size": [640, 480],
                              "extra": "ignored"})
    assert hand.handedness == "Left" and hand.score == 0.7 and hand.image_size == (640, 480)
    with pytest.raises(InvalidInputError, match="missing field 'landmarks'"):
        hand_from_mapping({"world_landmarks": []})
    with pytest.raises(InvalidInputError, match="JSON object"):
        hand_from_mapping([1, 2])  # type: ignore[arg-type]


def test_landmark_files_errors(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="not found"):
        load_hand_landmarks(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"landmarks": [1, 2')
    with pytest.raises(InvalidInputError, match="not valid JSON"):
        load_hand_landmarks(bad)
    nan = tmp_path / "nan.json"
    nan.write_text(json.dumps({"landmarks": [[0.5, 0.5, 0.0]] * 20 + [["NaN", 0.5, 0.0]]}).replace('"NaN"', "NaN"))
    with pytest.raises(InvalidInputError, match="NaN"):
        load_hand_landmarks(nan)
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(InvalidInputError, match=r"binary\.json"):
        load_hand_landmarks(binary)


def test_video_mode_tracks_over_frames(hand_photos: Path) -> None:
    image = _rgb(hand_photos / "four_249c5023.jpg")
    with MediaPipeHandTracker(static_image_mode=False, handedness="any") as tracker:
        hands = [tracker.detect(image) for _ in range(3)]
    assert all(h is not None for h in hands)
    wrists = np.array([h.image_xyz[0] for h in hands if h is not None])
    assert np.ptp(wrists[:, :2], axis=0).max() < 0.02  # same photo, same place
