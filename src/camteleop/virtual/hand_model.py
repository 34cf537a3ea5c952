"""A kinematic hand that produces the 21 MediaPipe landmarks for a gesture at a given pose.

Hand frame (metres), right hand: origin at the wrist, x from the wrist towards the middle-finger knuckle,
z out of the palm, y = z x x (towards the pinky side; the thumb is on -y). A left hand mirrors y.
Bone lengths are those of an average adult hand.
"""

from __future__ import annotations

import numpy as np

from camteleop.geometry import FloatArray, rotation_from_rotvec
from camteleop.types import Gesture

# Knuckle (MCP) positions of index, middle, ring, pinky in the hand frame, and their phalanx lengths.
_MCP_M = np.array([[0.094, -0.024, 0.0], [0.095, 0.0, 0.0], [0.089, 0.020, 0.0], [0.080, 0.038, 0.0]])
_PHALANX_M = np.array([[0.040, 0.024, 0.020], [0.044, 0.027, 0.021], [0.041, 0.026, 0.021], [0.032, 0.019, 0.019]])
# Finger splay (radians about z) so extended fingers fan out slightly.
_SPLAY_RAD = np.radians([-6.0, 0.0, 6.0, 12.0])
# Thumb: CMC position, and the lengths CMC->MCP, MCP->IP, IP->TIP.
_THUMB_CMC_M = np.array([0.022, -0.022, -0.004])
_THUMB_LEN_M = np.array([0.040, 0.032, 0.026])

# Joint flexion (MCP, PIP, DIP), radians, for an extended and a curled finger.
_EXTENDED_RAD = np.radians([4.0, 5.0, 3.0])
_CURLED_RAD = np.radians([75.0, 100.0, 65.0])

GESTURE_DIGITS: dict[Gesture, tuple[bool, bool, bool, bool, bool]] = {
    Gesture.OPEN_PALM: (True, True, True, True, True),
    Gesture.FIST: (False, False, False, False, False),
    Gesture.ONE: (False, True, False, False, False),
    Gesture.TWO: (False, True, True, False, False),
}


def _rot_y(angle: float) -> FloatArray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _finger(mcp: FloatArray, lengths: FloatArray, splay: float, flex: FloatArray) -> list[FloatArray]:
    # Flexion about the hand's y axis bends the finger towards +z (the palm side); the finger starts along x.
    points = [mcp]
    direction_rot = rotation_from_rotvec([0.0, 0.0, splay])
    for length, angle in zip(lengths, flex, strict=True):
        direction_rot = direction_rot @ _rot_y(-angle)
        points.append(points[-1] + direction_rot @ np.array([length, 0.0, 0.0]))
    return points[1:]


def _thumb(extended: bool) -> list[FloatArray]:
    if extended:  # abducted away from the palm, roughly straight
        dirs = [np.array([0.55, -0.80, -0.20]), np.array([0.70, -0.70, -0.10]), np.array([0.80, -0.60, -0.05])]
    else:  # folded across the palm towards the little finger
        dirs = [np.array([0.70, -0.45, 0.55]), np.array([0.50, 0.55, 0.70]), np.array([-0.05, 0.90, 0.45])]
    points = [_THUMB_CMC_M]
    for length, d in zip(_THUMB_LEN_M, dirs, strict=True):
        points.append(points[-1] + length * d / np.linalg.norm(d))
    return points


def hand_landmarks_m(digits: tuple[bool, bool, bool, bool, bool], side: str = "right") -> FloatArray:
    """Return the 21 landmarks (21 x 3, metres) in the hand frame for the given extended digits.

    Args:
        digits: Extension of (thumb, index, middle, ring, pinky).
        side: "right" or "left".
    """
    out = [np.zeros(3)]
    out += _thumb(digits[0])
    for i in range(4):
        flex = _EXTENDED_RAD if digits[i + 1] else _CURLED_RAD
        # MediaPipe order per finger: MCP, PIP, DIP, TIP.
        out += [_MCP_M[i], *_finger(_MCP_M[i], _PHALANX_M[i], _SPLAY_RAD[i], flex)]
    pts = np.array(out)
    if side == "left":
        pts[:, 1] *= -1.0
    return pts


def gesture_landmarks_m(gesture: Gesture, side: str = "right") -> FloatArray:
    """The 21 hand-frame landmarks of a scripted gesture (OPEN_PALM, FIST, ONE or TWO)."""
    return hand_landmarks_m(GESTURE_DIGITS[gesture], side)
