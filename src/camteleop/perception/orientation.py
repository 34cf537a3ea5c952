"""Palm orientation: the paper's palm normal and roll, a full palm frame, and a roll that holds when ill-defined.

Coordinates. Like the paper we use MediaPipe's *image* landmarks (x right, y down, z relative depth, the
OpenCV optical axes), not the world landmarks: they are tied to the camera, the world landmarks are a
regressed hand-centred shape. Unlike the paper we first undo the normalisation's aspect ratio (x times the
image width, y times the height, z times the width, MediaPipe's scale for z), because a 640x480 image would
otherwise shear every direction; without ``image_size`` the values are used as given. For a mirrored
(selfie) image x is negated first, so the result is in the real camera frame.

Palm normal. The paper's ``(p17 - p0) x (p5 - p17)`` (0 wrist, 5 index MCP, 17 pinky MCP) points out of
the *back* of a right hand and out of the *palm* of a left hand (a mirror image flips a cross product;
checked on the real photos: the curled fingertips lie on the side the formula points to only for left
hands). We negate it for right hands so ``normal_camera`` always points out of the palm; for a right hand
our ``roll_rad`` is therefore the paper's phi plus pi. A hand of unknown side is treated as a right hand.
So a right hand in the handshake pose (palm towards the person's left, i.e. image right) has roll 0.

Conditioning. ``roll_rad = atan2(n_y, n_x)`` only measures something when the normal has a sideways part:
with the palm facing (or facing away from) the camera, n is nearly the optical axis and atan2 of two
near-zero numbers is noise. The estimate is ``well_conditioned`` when ``hypot(n_x, n_y) >= roll_min_sin``.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import NDArray

from camteleop.errors import InvalidInputError
from camteleop.types import HandLandmarks, HandOrientation

log = logging.getLogger(__name__)

WRIST, INDEX_MCP, MIDDLE_MCP, PINKY_MCP = 0, 5, 9, 17


def camera_points(hand: HandLandmarks, mirrored: bool = False) -> NDArray[np.float64]:
    """The image landmarks (21 x 3) with the aspect ratio undone and, for mirrored images, x negated.

    Args:
        hand: The landmarks.
        mirrored: The image was mirrored (selfie view).
    """
    points = np.array(hand.image_xyz, dtype=np.float64)
    if hand.image_size is not None:
        width, height = hand.image_size
        points *= np.array([width, height, width], dtype=np.float64)
    if mirrored:
        points[:, 0] = -points[:, 0]
    return points


def roll_quat_xyzw(roll_rad: float) -> tuple[float, float, float, float]:
    """The paper's roll quaternion ``(-sin(phi/2), 0, 0, cos(phi/2))``, order (x, y, z, w)."""
    half = 0.5 * roll_rad
    return (-math.sin(half), 0.0, 0.0, math.cos(half))


def palm_orientation(hand: HandLandmarks, roll_min_sin: float = 0.35, mirrored: bool = False) -> HandOrientation:
    """Palm normal, roll and palm frame of one hand, in the camera frame (see the module docstring).

    Args:
        hand: The landmarks; ``hand.handedness`` selects the sign of the normal.
        roll_min_sin: Sideways share of the normal below which the roll is ill-conditioned, [0, 1]
            (``TrackingConfig.roll_min_sin``).
        mirrored: The image was mirrored (selfie view).

    Returns:
        The orientation. ``camera_R_palm`` has columns x: wrist -> middle MCP, z: the palm normal,
        y = z cross x (towards the little finger on a right hand, towards the thumb on a left hand).

    Raises:
        InvalidInputError: The palm landmarks are degenerate (coincident or collinear).
    """
    if not (0.0 <= roll_min_sin <= 1.0):
        raise InvalidInputError(f"roll_min_sin must be in [0, 1], got {roll_min_sin}")
    p = camera_points(hand, mirrored)
    scale = float(np.linalg.norm(p[MIDDLE_MCP] - p[WRIST]))
    paper_n = np.cross(p[PINKY_MCP] - p[WRIST], p[INDEX_MCP] - p[PINKY_MCP])
    norm = float(np.linalg.norm(paper_n))
    if scale < 1e-9 or norm < 1e-6 * scale * scale:
        raise InvalidInputError("hand landmarks are degenerate: wrist, index MCP and pinky MCP (0, 5, 17) "
                                "coincide or lie on a line, so the palm has no normal")
    if hand.handedness is None:
        log.debug("handedness unknown; assuming a right hand for the palm normal's sign")
    normal = paper_n / norm if hand.handedness == "Left" else -paper_n / norm
    roll_rad = math.atan2(float(normal[1]), float(normal[0]))
    well_conditioned = math.hypot(float(normal[0]), float(normal[1])) >= roll_min_sin

    x_axis = (p[MIDDLE_MCP] - p[WRIST]) / scale
    z_axis = normal - float(normal @ x_axis) * x_axis
    z_norm = float(np.linalg.norm(z_axis))
    if z_norm < 1e-6:
        raise InvalidInputError("hand landmarks are degenerate: the wrist -> middle MCP line is along the palm "
                                "normal, so the palm frame is undefined")
    z_axis /= z_norm
    y_axis = np.cross(z_axis, x_axis)
    camera_R_palm = np.column_stack([x_axis, y_axis, z_axis])
    return HandOrientation(
        normal_camera=(float(normal[0]), float(normal[1]), float(normal[2])),
        roll_rad=roll_rad,
        roll_quat_xyzw=roll_quat_xyzw(roll_rad),
        camera_R_palm=tuple((float(r[0]), float(r[1]), float(r[2])) for r in camera_R_palm),
        well_conditioned=well_conditioned,
    )


class RollHolder:
    """Keeps the last well-conditioned roll quaternion.

    ``update`` returns this frame's roll when it is well-conditioned, otherwise the last good one (held
    indefinitely, until :meth:`reset`; the pipeline resets it when the hand track is lost), or None before
    any good one.
    """

    def __init__(self) -> None:
        self._last: tuple[float, float, float, float] | None = None

    @property
    def value(self) -> tuple[float, float, float, float] | None:
        """The held roll quaternion (x, y, z, w), or None."""
        return self._last

    def update(self, orientation: HandOrientation | None) -> tuple[float, float, float, float] | None:
        """Feed this frame's orientation (None: no hand) and return the roll quaternion (x, y, z, w) to use."""
        if orientation is not None and orientation.well_conditioned:
            self._last = orientation.roll_quat_xyzw
        return self._last

    def reset(self) -> None:
        """Forget the held roll."""
        self._last = None


__all__ = ["RollHolder", "camera_points", "palm_orientation", "roll_quat_xyzw"]
