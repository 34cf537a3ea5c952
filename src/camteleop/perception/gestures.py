"""Gesture classification from hand landmark geometry, and a debouncer that turns frames into stable gestures.

Every feature is a 3D angle or a ratio of 3D distances inside the hand, so it does not change when the
hand is rotated, mirrored (a left hand is a mirrored right hand), scaled or moved: no "fingertip above the
knuckle" rules that assume an upright hand. The world landmarks (metres) are used when present, otherwise
the image landmarks with x, y scaled back by the image size (MediaPipe's z is in the same scale as x).

Fingers (index .. pinky). Total flexion = the MCP angle (metacarpal wrist -> MCP against the proximal
phalanx) plus the PIP and DIP angles. A straight finger bends about 0 degrees (MediaPipe's world model
reports 40-90 for visibly straight fingers: the metacarpals fan out and it bends the DIP a little), a
fist about MCP 90 + PIP 100 + DIP 70 = 260 (measured 150-250). A finger is extended below 120 degrees,
under half of a full curl; the confidence ramps to 1 over 45 degrees either side.

Thumb. Joint angles do not separate an extended thumb from one folded flat across the palm (both are
fairly straight), so we use where its tip is: its offset beyond the index MCP, along the palm's width
(pinky MCP -> index MCP, perpendicular to wrist -> middle MCP), in palm widths. The thumb's own MCP joint
sits about 0.3 palm widths beyond the index MCP; an extended thumb reaches further out, a folded one comes
back over the palm or the fingers (offset <= 0). Extended above 0.3; the confidence ramps over 0.3.

Gestures (from the five digits):

* ``OPEN_PALM``: index, middle, ring and pinky extended, the thumb either way (a relaxed open hand often
  keeps the thumb in, and the thumb is the least certain digit);
* ``FIST``: no digit extended;
* ``ONE``: only the index extended (thumb folded);
* ``TWO``: only index and middle extended (thumb folded);
* ``UNKNOWN``: anything else, or a reading whose confidence is below ``min_confidence``;
* ``NONE``: no hand.

The confidence is the smallest per-digit confidence among the digits the label depends on (all five,
except the thumb for ``OPEN_PALM``).
"""

from __future__ import annotations

import abc
import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from camteleop.errors import ConfigError, InvalidInputError
from camteleop.types import Gesture, GestureEstimate, HandLandmarks

log = logging.getLogger(__name__)

WRIST, THUMB_TIP, INDEX_MCP, MIDDLE_MCP, PINKY_MCP = 0, 4, 5, 9, 17
FINGER_JOINTS = ((5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19, 20))

FINGER_EXTENDED_MAX_DEG = 120.0
FINGER_RAMP_DEG = 45.0
THUMB_EXTENDED_MIN_WIDTHS = 0.3
THUMB_RAMP_WIDTHS = 0.3

Digits = tuple[bool, bool, bool, bool, bool]


@dataclass(frozen=True)
class DigitReading:
    """Per-digit evidence, thumb to pinky.

    Attributes:
        finger_flexion_deg: Total flexion (MCP + PIP + DIP) of index, middle, ring, pinky, degrees.
        thumb_offset_widths: Thumb tip offset beyond the index MCP across the palm, palm widths.
        scores: Signed scores in [-1, 1] for the five digits; > 0 extended, |score| is the confidence.
    """

    finger_flexion_deg: tuple[float, float, float, float]
    thumb_offset_widths: float
    scores: tuple[float, float, float, float, float]

    @property
    def digits(self) -> Digits:
        """True where a digit is extended (thumb, index, middle, ring, pinky)."""
        s = self.scores
        return (s[0] > 0, s[1] > 0, s[2] > 0, s[3] > 0, s[4] > 0)


def hand_points(hand: HandLandmarks) -> NDArray[np.float64]:
    """The 21 x 3 points the features are computed on: world landmarks, else aspect-corrected image ones."""
    if hand.world_m is not None:
        return np.array(hand.world_m, dtype=np.float64)
    points = np.array(hand.image_xyz, dtype=np.float64)
    if hand.image_size is not None:
        width, height = hand.image_size
        points *= np.array([width, height, width], dtype=np.float64)
    return points


def _unit(v: NDArray[np.float64], what: str) -> NDArray[np.float64]:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(norm < 1e-9):
        raise InvalidInputError(f"hand landmarks are degenerate: {what} has zero length (coincident points); "
                                "landmarks must come from a detected hand")
    return v / norm


def read_digits(hand: HandLandmarks) -> DigitReading:
    """Measure each digit's extension (see the module docstring).

    Raises:
        InvalidInputError: The landmarks are degenerate (coincident points).
    """
    p = hand_points(hand)
    flexion = []
    for mcp, pip, dip, tip in FINGER_JOINTS:
        bones = _unit(np.stack([p[mcp] - p[WRIST], p[pip] - p[mcp], p[dip] - p[pip], p[tip] - p[dip]]),
                      "a finger bone")
        cosines = np.clip(np.sum(bones[:-1] * bones[1:], axis=1), -1.0, 1.0)
        flexion.append(float(np.degrees(np.arccos(cosines)).sum()))
    along = _unit(p[MIDDLE_MCP] - p[WRIST], "the palm (wrist -> middle MCP)")
    across = p[INDEX_MCP] - p[PINKY_MCP]
    width = float(np.linalg.norm(across))
    across = _unit(across - float(across @ along) * along, "the palm width (pinky MCP -> index MCP)")
    thumb_offset = float((p[THUMB_TIP] - p[INDEX_MCP]) @ across) / width
    finger_scores = [float(np.clip((FINGER_EXTENDED_MAX_DEG - f) / FINGER_RAMP_DEG, -1.0, 1.0)) for f in flexion]
    thumb_score = float(np.clip((thumb_offset - THUMB_EXTENDED_MIN_WIDTHS) / THUMB_RAMP_WIDTHS, -1.0, 1.0))
    s = [thumb_score, *finger_scores]
    return DigitReading((flexion[0], flexion[1], flexion[2], flexion[3]), thumb_offset,
                        (s[0], s[1], s[2], s[3], s[4]))


def gesture_from_digits(digits: Digits) -> Gesture:
    """Map extended digits (thumb .. pinky) to a gesture (see the module docstring); never NONE."""
    thumb, index, middle, ring, pinky = digits
    if index and middle and ring and pinky:
        return Gesture.OPEN_PALM
    if thumb:
        return Gesture.UNKNOWN
    return {(False, False, False, False): Gesture.FIST, (True, False, False, False): Gesture.ONE,
            (True, True, False, False): Gesture.TWO}.get((index, middle, ring, pinky), Gesture.UNKNOWN)


class GestureClassifier(abc.ABC):
    """Turns one hand (or no hand) into a gesture estimate."""

    @abc.abstractmethod
    def classify(self, hand: HandLandmarks | None) -> GestureEstimate:
        """Classify a hand; None (no hand) gives ``Gesture.NONE``."""


class GeometricGestureClassifier(GestureClassifier):
    """Gestures from joint angles and the thumb's position (module docstring).

    Args:
        min_confidence: Readings less certain than this are labelled ``UNKNOWN``
            (``GestureConfig.min_confidence``), [0, 1].
    """

    def __init__(self, min_confidence: float = 0.5) -> None:
        if not (0.0 <= min_confidence <= 1.0):
            raise ConfigError(f"min_confidence must be in [0, 1], got {min_confidence}")
        self.min_confidence = float(min_confidence)

    def classify(self, hand: HandLandmarks | None) -> GestureEstimate:
        """Classify a hand; None gives ``GestureEstimate.none()``."""
        if hand is None:
            return GestureEstimate.none()
        reading = read_digits(hand)
        digits = reading.digits
        gesture = gesture_from_digits(digits)
        relevant = reading.scores[1:] if gesture is Gesture.OPEN_PALM else reading.scores
        confidence = float(min(abs(s) for s in relevant))
        if confidence < self.min_confidence:
            gesture = Gesture.UNKNOWN
        return GestureEstimate(gesture, digits, int(sum(digits)), confidence)


class GestureDebouncer:
    """Reports the last *stable* gesture.

    A reading (gesture and finger count) becomes the output only after ``stable_frames`` consecutive
    identical readings; until then the previous stable output is repeated. This applies to every label,
    ``NONE`` included: losing the hand yields ``NONE`` after ``stable_frames`` frames, and a brief dropout
    keeps the held gesture (a held fist stays a fist, so the gripper does not open). Consequences: a
    flicker shorter than ``stable_frames`` never produces a command, and ``NONE`` is never turned into
    ``OPEN_PALM`` or any other gesture: only ``stable_frames`` real frames of that gesture make it. The
    output starts as ``NONE``. While the current reading matches the output, the output carries the
    latest reading's confidence.

    Args:
        stable_frames: Consecutive identical readings needed (``GestureConfig.stable_frames``), >= 1.
    """

    def __init__(self, stable_frames: int = 3) -> None:
        if isinstance(stable_frames, bool) or not isinstance(stable_frames, int) or stable_frames < 1:
            raise ConfigError(f"stable_frames must be an integer >= 1, got {stable_frames!r}")
        self.stable_frames = stable_frames
        self.reset()

    def reset(self) -> None:
        """Forget everything; the output becomes ``NONE``."""
        self._stable = GestureEstimate.none()
        self._candidate = GestureEstimate.none()
        self._run = 0

    @property
    def stable(self) -> GestureEstimate:
        """The current stable estimate."""
        return self._stable

    def update(self, estimate: GestureEstimate) -> GestureEstimate:
        """Feed this frame's estimate; return the stable one."""
        key = (estimate.gesture, estimate.count)
        if self._run > 0 and key == (self._candidate.gesture, self._candidate.count):
            self._run += 1
        else:
            self._run = 1
        self._candidate = estimate
        if self._run >= self.stable_frames or key == (self._stable.gesture, self._stable.count):
            self._stable = estimate
        return self._stable


__all__ = [
    "FINGER_EXTENDED_MAX_DEG",
    "THUMB_EXTENDED_MIN_WIDTHS",
    "DigitReading",
    "GeometricGestureClassifier",
    "GestureClassifier",
    "GestureDebouncer",
    "gesture_from_digits",
    "hand_points",
    "read_digits",
]
