"""MediaPipe Pose wrist tracking on real photos (skimage's astronaut, HaGRID photos in ../shared/data)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from camteleop.config import TrackingConfig
from camteleop.errors import ConfigError, InvalidInputError, TrackingError
from camteleop.perception.body import MediaPipePoseTracker, WristDetection

skimage_data = pytest.importorskip("skimage.data")

# The operator's anatomical arm that is raised in each photo, labelled by looking at the photos (and consistent
# with MediaPipe Hands' handedness, which names the mirrored side for a non-mirrored photo).
RAISED_SIDE = {
    "call_0413d5c5": "left", "call_0e022ee9": "right", "call_172ba7f6": "left", "call_17d804b5": "right",
    "call_1f5fb137": "right", "dislike_00af1db1": "left", "dislike_00c84257": "left", "dislike_0a4a8907": "right",
    "four_06aa70cc": "left", "four_07a5a144": "right", "four_0c960166": "right", "four_116292ef": "right",
    "four_249c5023": "left", "one_0a0ef3d2": "right", "one_0a71a6e8": "left", "rock_026fd791": "right",
    "rock_09a619ab": "right", "rock_0cc7ad09": "right", "rock_15cb4e8b": "right", "rock_1bed937b": "left",
}
# Photos where MediaPipe finds both wrists with visibility >= 0.5 (checked below), used for the mirror test.
BOTH_WRISTS_VISIBLE = ("call_0e022ee9", "call_17d804b5", "four_116292ef", "rock_09a619ab")


@pytest.fixture(scope="module")
def trackers() -> Iterator[dict[str, MediaPipePoseTracker]]:
    with MediaPipePoseTracker("right", static_image_mode=True) as right, \
            MediaPipePoseTracker("left", static_image_mode=True) as left:
        yield {"right": right, "left": left}


@pytest.fixture(scope="module")
def photos(hand_photos: Path) -> dict[str, np.ndarray]:
    out = {}
    for name in RAISED_SIDE:
        path = hand_photos / f"{name}.jpg"
        if not path.is_file():
            pytest.skip(f"photo {path} missing")
        out[name] = np.asarray(Image.open(path).convert("RGB"))
    return out


def _hand_boxes(image: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Pixel bounding boxes of the hands MediaPipe Hands finds, keyed by the person's anatomical side."""
    from mediapipe.python.solutions import hands as mp_hands

    h, w = image.shape[:2]
    boxes = {}
    with mp_hands.Hands(static_image_mode=True, max_num_hands=2) as hands:
        result = hands.process(image)
    for landmarks, handedness in zip(result.multi_hand_landmarks or [], result.multi_handedness or [],
                                     strict=True):
        # MediaPipe Hands assumes a selfie (mirrored) image: its "Left" is the person's right in a photo.
        side = "right" if handedness.classification[0].label == "Left" else "left"
        xy = np.array([[p.x * w, p.y * h] for p in landmarks.landmark])
        boxes[side] = (xy.min(axis=0), xy.max(axis=0))
    return boxes


def test_astronaut_right_wrist_is_at_her_visible_hand(trackers: dict[str, MediaPipePoseTracker]) -> None:
    image = skimage_data.astronaut()
    with MediaPipePoseTracker("right", visibility_min=0.0, static_image_mode=True) as right, \
            MediaPipePoseTracker("left", visibility_min=0.0, static_image_mode=True) as left:
        r = right.detect(image)
        lft = left.detect(image)
    assert r is not None and lft is not None
    # Her right hand (image left, bottom) shows the glove and the metal wrist ring at about u 100-200,
    # v 450-512 (checked on the image); her left hand is hidden behind the helmet.
    u, v = r.uv_px
    assert 100 <= u <= 200 and 440 <= v <= 512, r
    assert r.side == "right" and lft.side == "left"
    assert r.visibility > lft.visibility
    assert r.elbow_uv_px is not None and r.shoulder_uv_px is not None
    assert r.shoulder_uv_px[1] < r.elbow_uv_px[1] < v  # arm hanging down: shoulder above elbow above wrist
    # At the paper's threshold 0.5 the half-hidden wrist (visibility about 0.3) counts as not detected.
    assert r.visibility < 0.5
    assert trackers["right"].detect(image) is None


def test_raised_wrist_found_on_real_photos(trackers: dict[str, MediaPipePoseTracker],
                                          photos: dict[str, np.ndarray]) -> None:
    found, near_hand, checked = 0, 0, 0
    for name, side in RAISED_SIDE.items():
        image = photos[name]
        det = trackers[side].detect(image)
        if det is None:
            continue
        assert det.visibility >= 0.5 and det.side == side
        assert det.elbow_uv_px is not None
        assert det.uv_px[1] < det.elbow_uv_px[1], f"{name}: raised wrist should be above its elbow: {det}"
        found += 1
        boxes = _hand_boxes(image)
        if side in boxes:
            checked += 1
            lo, hi = boxes[side]
            margin = 0.35 * float(np.max(hi - lo))
            uv = np.array(det.uv_px)
            near_hand += bool(np.all(uv >= lo - margin) and np.all(uv <= hi + margin))
    rate = found / len(RAISED_SIDE)
    # Measured: 19 of 20 (the masked person in a wig, dislike_0a4a8907, is not found as a body).
    assert rate >= 0.85, f"raised wrist found in only {found}/{len(RAISED_SIDE)} photos"
    assert checked >= 12 and near_hand == checked, f"wrist near the MediaPipe Hands box in {near_hand}/{checked}"


def test_mirroring_swaps_sides(photos: dict[str, np.ndarray]) -> None:
    with MediaPipePoseTracker("right", static_image_mode=True) as right, \
            MediaPipePoseTracker("left", static_image_mode=True) as left, \
            MediaPipePoseTracker("right", static_image_mode=True, mirrored=True) as right_mirrored:
        for name in BOTH_WRISTS_VISIBLE:
            image = photos[name]
            w = image.shape[1]
            flipped = np.ascontiguousarray(image[:, ::-1])
            tol_px = 0.05 * float(np.hypot(*image.shape[:2]))
            r, lft = right.detect(image), left.detect(image)
            assert r is not None and lft is not None, name
            assert abs(r.uv_px[0] - lft.uv_px[0]) > 3 * tol_px, name  # the two wrists are far apart
            # A plain tracker on the flipped photo reports the person's left wrist as "right" ...
            swapped = right.detect(flipped)
            assert swapped is not None, name
            assert np.hypot(w - swapped.uv_px[0] - lft.uv_px[0], swapped.uv_px[1] - lft.uv_px[1]) < tol_px, name
            # ... and mirrored=True undoes it: the same anatomical right wrist, at the mirrored pixel.
            m = right_mirrored.detect(flipped)
            assert m is not None and m.side == "right", name
            assert np.hypot(w - m.uv_px[0] - r.uv_px[0], m.uv_px[1] - r.uv_px[1]) < tol_px, name


def test_video_mode_tracks_a_repeated_photo(photos: dict[str, np.ndarray]) -> None:
    image = photos["four_116292ef"]
    with MediaPipePoseTracker("right") as video, MediaPipePoseTracker("right", static_image_mode=True) as still:
        ref = still.detect(image)
        dets = [video.detect(image) for _ in range(3)]
    assert ref is not None
    for det in dets:
        assert det is not None
        assert np.hypot(det.uv_px[0] - ref.uv_px[0], det.uv_px[1] - ref.uv_px[1]) < 10.0


def test_no_person_gives_none(trackers: dict[str, MediaPipePoseTracker]) -> None:
    assert trackers["right"].detect(np.full((240, 320, 3), 128, np.uint8)) is None


@pytest.mark.parametrize("bad", [
    np.zeros((48, 64), np.uint8),
    np.zeros((48, 64, 4), np.uint8),
    np.zeros((48, 64, 3), np.float32),
    np.zeros((0, 64, 3), np.uint8),
    [[[0, 0, 0]]],
])
def test_bad_image_raises(trackers: dict[str, MediaPipePoseTracker], bad: object) -> None:
    with pytest.raises(InvalidInputError):
        trackers["right"].detect(bad)  # type: ignore[arg-type]


def test_non_contiguous_image_is_accepted(trackers: dict[str, MediaPipePoseTracker]) -> None:
    image = skimage_data.astronaut()[:, ::-1]
    assert not image.flags.c_contiguous
    det = MediaPipePoseTracker("left", visibility_min=0.0, static_image_mode=True).detect(image)
    assert det is not None  # her right wrist, now on the image right, read as "left" by MediaPipe
    assert det.uv_px[0] > 512 - 200


@pytest.mark.parametrize("complexity", [0, 2])
def test_only_bundled_model_complexity(complexity: int) -> None:
    with pytest.raises(ConfigError, match="download"):
        MediaPipePoseTracker(model_complexity=complexity)


def test_bad_parameters() -> None:
    with pytest.raises(ConfigError, match="side"):
        MediaPipePoseTracker(side="middle")
    with pytest.raises(ConfigError, match="visibility_min"):
        MediaPipePoseTracker(visibility_min=1.5)
    with pytest.raises(InvalidInputError):
        WristDetection(uv_px=(float("nan"), 1.0), visibility=1.0, side="right")
    with pytest.raises(InvalidInputError):
        WristDetection(uv_px=(1.0, 1.0), visibility=1.0, side="up")


def test_closed_tracker_raises_and_close_is_idempotent() -> None:
    tracker = MediaPipePoseTracker.from_config(TrackingConfig(side="left", mirrored=True))
    assert tracker.side == "left" and tracker.mirrored
    tracker.close()
    tracker.close()
    with pytest.raises(TrackingError, match="closed"):
        tracker.detect(np.zeros((32, 32, 3), np.uint8))
