"""Hand tracking: 21 MediaPipe hand landmarks of the operator's hand, one model call per frame.

Handedness. MediaPipe Hands (the ``solutions`` API) labels hands as if the image were mirrored (a selfie
view). For an ordinary, non-mirrored camera image its "Left" is the person's *right* hand. We checked this
on the real HaGRID photos in ``shared/data/hands/photos``: in the photos whose printed T-shirt text reads
the right way round (so the photo is not mirrored), the hand raised on the image's left (the person's
right) is labelled "Left", and the palm geometry of every detected gesturing hand agrees with the swapped
label. :class:`MediaPipeHandTracker` therefore swaps the label unless ``mirrored=True``, and
:attr:`HandLandmarks.handedness` is always the operator's anatomical side.
"""

from __future__ import annotations

import abc
import json
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np

from camteleop.errors import ConfigError, InvalidInputError, TrackingError, require
from camteleop.types import NUM_HAND_LANDMARKS, HandLandmarks, RGBDFrame, check_rgb_image

log = logging.getLogger(__name__)

HANDEDNESS_CHOICES = ("right", "left", "any")


class HandTracker(abc.ABC):
    """Finds the operator's hand in an RGB image. Use as a context manager or call :meth:`close`."""

    @abc.abstractmethod
    def detect(self, color_rgb: np.ndarray) -> HandLandmarks | None:
        """Return the landmarks of the requested hand, or None when no such hand is visible.

        Args:
            color_rgb: H x W x 3 uint8 image, RGB order.

        Raises:
            InvalidInputError: The image is not H x W x 3 uint8.
            TrackingError: The tracker itself failed (closed, internal error).
        """

    def detect_frame(self, frame: RGBDFrame) -> HandLandmarks | None:
        """Find the hand in a frame (the pipeline calls this).

        Trackers that need more than the colour image override it (the virtual operator's scripted tracker
        reads its ground truth by ``frame.seq``).
        """
        return self.detect(frame.color)

    def close(self) -> None:  # noqa: B027 - optional hook, nothing to release by default
        """Release the model."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class MediaPipeHandTracker(HandTracker):
    """MediaPipe Hands (``mediapipe.solutions.hands``), one ``process()`` call per frame.

    In static-image mode the model looks for up to two hands (``max_hands``). With ``handedness="right"`` or
    ``"left"`` only the requested side is kept (hands whose handedness score is below ``min_score`` are
    dropped: their side is not trustworthy). Whenever several hands qualify, the one whose wrist is highest in
    the image is returned: the operator raises the hand that gestures while the other one rests (true in
    every two-hand photo of the test data).

    Args:
        static_image_mode: True for unrelated photos (detect every time), False for video (track).
        handedness: Which of the operator's hands to return: "right", "left" or "any".
        min_score: Minimum detection/tracking confidence, [0, 1]; also the minimum handedness score when a
            side is requested.
        mirrored: The images are mirrored (selfie view); then MediaPipe's labels are already anatomical.
        model_complexity: 0 (lite) or 1 (full); both ship in the mediapipe 0.10.21 wheel.
        max_hands: Hands the model looks for; default 2 for photos, 1 for video. While fewer hands than this
            are tracked MediaPipe runs its palm detector on every frame, so 2 hands cost about twice as much
            as 1 when only the operator's hand is in view (measured: 20 ms vs 9 ms per 640x480 frame).

    Raises:
        ConfigError: An argument is out of range.
        DependencyError: mediapipe is not installed.
    """

    def __init__(self, static_image_mode: bool = False, handedness: str = "right", min_score: float = 0.5,
                 mirrored: bool = False, model_complexity: int = 1, max_hands: int | None = None) -> None:
        if handedness not in HANDEDNESS_CHOICES:
            raise ConfigError(f"handedness {handedness!r} is not allowed; choose one of {HANDEDNESS_CHOICES}")
        if not (0.0 <= min_score <= 1.0):
            raise ConfigError(f"min_score must be in [0, 1], got {min_score}")
        if model_complexity not in (0, 1):
            raise ConfigError(f"model_complexity must be 0 or 1 (the models in the wheel), got {model_complexity}")
        if max_hands is None:
            max_hands = 2 if static_image_mode else 1
        if max_hands not in (1, 2):
            raise ConfigError(f"max_hands must be 1 or 2, got {max_hands}")
        mp_hands: Any = require("mediapipe.python.solutions.hands", "mediapipe")
        self.handedness = handedness
        self.min_score = float(min_score)
        self.mirrored = bool(mirrored)
        # Two hands let the requested (or the raised) hand be picked: with one, the model returns whichever
        # it finds first, often the resting hand. Either way it is one process() call per frame.
        self._hands: Any = mp_hands.Hands(static_image_mode=static_image_mode, max_num_hands=max_hands,
                                          model_complexity=model_complexity,
                                          min_detection_confidence=self.min_score,
                                          min_tracking_confidence=self.min_score)

    def _anatomical(self, mediapipe_label: str) -> str:
        if self.mirrored:
            return mediapipe_label
        return "Right" if mediapipe_label == "Left" else "Left"

    def detect(self, color_rgb: np.ndarray) -> HandLandmarks | None:
        """Run the model once and return the requested hand (see the class docstring), or None."""
        image = check_rgb_image(color_rgb)
        if self._hands is None:
            raise TrackingError("MediaPipeHandTracker is closed; create a new one")
        try:
            result = self._hands.process(image)
        except Exception as exc:  # MediaPipe raises plain RuntimeError/ValueError from its graph
            raise TrackingError(f"MediaPipe Hands failed on a {image.shape[1]}x{image.shape[0]} image: {exc}") from exc
        if not result.multi_hand_landmarks:
            return None
        height, width = image.shape[:2]
        world_list = result.multi_hand_world_landmarks or [None] * len(result.multi_hand_landmarks)
        candidates: list[HandLandmarks] = []
        for lms, world, classes in zip(result.multi_hand_landmarks, world_list, result.multi_handedness,
                                       strict=False):
            top = classes.classification[0]
            side = self._anatomical(top.label)
            score = float(top.score)
            if self.handedness != "any" and (side.lower() != self.handedness or score < self.min_score):
                continue
            image_xyz = np.array([[p.x, p.y, p.z] for p in lms.landmark], dtype=np.float64)
            world_m = None if world is None else np.array([[p.x, p.y, p.z] for p in world.landmark])
            candidates.append(HandLandmarks(image_xyz, world_m, side, score, (width, height)))
        if not candidates:
            log.debug("no %s hand among %d detected", self.handedness, len(result.multi_hand_landmarks))
            return None
        return min(candidates, key=lambda hand: float(hand.image_xyz[0, 1]))

    def close(self) -> None:
        """Release the MediaPipe graph (idempotent)."""
        if self._hands is not None:
            self._hands.close()
            self._hands = None


def _points(value: Any, field: str, source: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{source}: {field!r} must be a list of 21 [x, y, z] numbers") from None
    if arr.ndim != 2 or arr.shape[0] != NUM_HAND_LANDMARKS or arr.shape[1] not in (2, 3):
        count = len(value) if isinstance(value, list) else arr.shape
        raise InvalidInputError(f"{source}: {field!r} must hold {NUM_HAND_LANDMARKS} [x, y, z] points, "
                                f"got {count} entries (shape {arr.shape})")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{source}: {field!r} contains NaN or infinite values")
    return arr


def hand_from_mapping(data: Mapping[str, Any], source: str = "landmarks") -> HandLandmarks:
    """Build :class:`HandLandmarks` from the landmarks JSON form.

    The form is ``{"landmarks": [[x, y, z] x 21], "world_landmarks": optional, "handedness": optional,
    "score": optional, "image_size": optional [width, height]}``, landmarks image-normalised as MediaPipe
    gives them; other fields are ignored. ``handedness`` ("Left"/"Right", any case) is taken as the
    person's anatomical side (the shared MediaPipe Tasks files label it so; their palm geometry agrees).

    Raises:
        InvalidInputError: A field is missing or malformed (the message names it and ``source``).
    """
    if not isinstance(data, Mapping):
        raise InvalidInputError(f"{source}: expected a JSON object with a 'landmarks' field")
    if "landmarks" not in data:
        raise InvalidInputError(f"{source}: missing field 'landmarks' (21 [x, y, z] image-normalised points)")
    image_xyz = _points(data["landmarks"], "landmarks", source)
    world = data.get("world_landmarks")
    world_m = None if world is None else _points(world, "world_landmarks", source)
    side = data.get("handedness")
    if side is not None:
        if not isinstance(side, str) or side.lower() not in ("left", "right"):
            raise InvalidInputError(f"{source}: 'handedness' must be 'Left' or 'Right', got {side!r}")
        side = side.capitalize()
    score = data.get("score", 1.0)
    if isinstance(score, bool) or not isinstance(score, int | float) or not (0.0 <= score <= 1.0):
        raise InvalidInputError(f"{source}: 'score' must be a number in [0, 1], got {score!r}")
    size = data.get("image_size")
    image_size = None
    if size is not None:
        if (not isinstance(size, list | tuple) or len(size) != 2
                or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in size)):
            raise InvalidInputError(f"{source}: 'image_size' must be [width, height] positive integers, got {size!r}")
        image_size = (int(size[0]), int(size[1]))
    return HandLandmarks(image_xyz, world_m, side, float(score), image_size)


def load_hand_landmarks(path: str | Path) -> HandLandmarks:
    """Read a landmarks JSON file (see :func:`hand_from_mapping`).

    Raises:
        InvalidInputError: The file is missing, unreadable, not JSON, or malformed.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise InvalidInputError(f"landmarks file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"cannot read landmarks file {p}: {exc}") from None
    try:
        # NaN/Infinity literals are parsed (Python's json accepts them) and then rejected as non-finite.
        data = json.loads(text, parse_constant=lambda c: math.nan)
    except json.JSONDecodeError as exc:
        raise InvalidInputError(f"landmarks file {p} is not valid JSON: {exc}") from None
    return hand_from_mapping(data, source=str(p))


__all__ = [
    "HANDEDNESS_CHOICES",
    "HandTracker",
    "MediaPipeHandTracker",
    "hand_from_mapping",
    "load_hand_landmarks",
]
