"""Robust depth at a pixel and back-projection of the wrist to the camera frame.

Invalid depth is reported as None, never replaced by a made-up value (the original used 0.3 m).

A hand whose fingers point towards the camera hides its own wrist: the depth at the wrist pixel is then the
palm's, several centimetres in front of the wrist. With the hand's landmarks, each knuckle that the camera sees
tells where the wrist is too (its surface depth, half a knuckle, and the wrist's depth behind it from the
hand's metric landmarks, whose z grows away from the camera as MediaPipe's). Being hidden only ever makes a
reading nearer, so when the knuckles put the wrist clearly further away than its own pixel does (by
``HIDDEN_WRIST_MIN_M`` to ``HIDDEN_WRIST_MAX_M``: less is noise, more is the body behind the knuckles' pixels
rather than a palm in front of the wrist), the knuckles' reading is used.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import NDArray

from camteleop.errors import InvalidInputError
from camteleop.perception.body import WristDetection
from camteleop.types import HandLandmarks, RGBDFrame, WristMeasurement

log = logging.getLogger(__name__)

WRIST_SOURCES = ("pose", "hand")
#: MediaPipe hand landmarks of the index, middle, ring and little finger knuckles (MCP joints).
KNUCKLES = (5, 9, 13, 17)
#: From a knuckle's skin, as the camera sees it, to the joint the landmark marks (half a knuckle), metres.
KNUCKLE_SURFACE_OFFSET_M = 0.01
#: The knuckles put the wrist this much further away than its own pixel: the hand hides the wrist, metres.
HIDDEN_WRIST_MIN_M, HIDDEN_WRIST_MAX_M = 0.02, 0.08


def _check_range(window_px: int, min_m: float, max_m: float) -> None:
    if isinstance(window_px, bool) or not isinstance(window_px, int | np.integer) or window_px <= 0 \
            or window_px % 2 == 0:
        raise InvalidInputError(f"depth window_px must be a positive odd integer (the patch is centred on the "
                                f"pixel), got {window_px!r}")
    if not (math.isfinite(min_m) and math.isfinite(max_m) and 0.0 <= min_m < max_m):
        raise InvalidInputError(f"depth range must satisfy 0 <= min_m < max_m (finite), got "
                                f"min_m={min_m!r} max_m={max_m!r}")


def sample_depth(depth_m: NDArray[np.floating], u_px: float, v_px: float, window_px: int = 5,
                 min_m: float = 0.2, max_m: float = 6.0) -> float | None:
    """Median depth of the valid pixels in a square patch around a pixel.

    Args:
        depth_m: H x W depth image in metres; NaN, inf, zero and out-of-range values count as "no data".
        u_px: Column coordinate of the pixel (rounded to the nearest pixel).
        v_px: Row coordinate of the pixel (rounded to the nearest pixel).
        window_px: Odd side of the patch, pixels; the patch is clipped at the image border.
        min_m: Smallest valid depth, metres (inclusive).
        max_m: Largest valid depth, metres (inclusive).

    Returns:
        The median of the valid depths in metres, or None when the pixel lies outside the image or the patch
        holds no valid depth.

    Raises:
        InvalidInputError: The depth image is not 2-D float, the pixel is not finite, the window is not a
            positive odd integer or the range is empty.
    """
    _check_range(window_px, min_m, max_m)
    if not isinstance(depth_m, np.ndarray) or depth_m.ndim != 2 or not np.issubdtype(depth_m.dtype, np.floating):
        shape = getattr(depth_m, "shape", None)
        dtype = getattr(depth_m, "dtype", type(depth_m).__name__)
        raise InvalidInputError(f"depth_m must be an H x W float array in metres, got shape {shape} dtype "
                                f"{dtype}; convert raw 16-bit depth with the camera's depth scale first")
    if not (math.isfinite(u_px) and math.isfinite(v_px)):
        raise InvalidInputError(f"depth sample pixel must be finite, got ({u_px}, {v_px})")
    h, w = depth_m.shape
    col = math.floor(u_px + 0.5)
    row = math.floor(v_px + 0.5)
    if not (0 <= col < w and 0 <= row < h):
        log.debug("depth sample pixel (%.1f, %.1f) outside the %dx%d image", u_px, v_px, w, h)
        return None
    r = window_px // 2
    patch = depth_m[max(row - r, 0):row + r + 1, max(col - r, 0):col + r + 1]
    # NaN compares False, so this mask also drops NaN; inf fails the upper bound.
    values = patch[(patch >= min_m) & (patch <= max_m)]
    n = values.size
    if n == 0:
        log.debug("no valid depth in the %dx%d patch at (%d, %d)", window_px, window_px, col, row)
        return None
    values.sort()  # a copy already (boolean indexing); a sort of <= window^2 values beats np.median's overhead
    mid = n // 2
    if n % 2:
        return float(values[mid])
    return 0.5 * (float(values[mid - 1]) + float(values[mid]))


def wrist_depth_from_knuckles(depth_m: NDArray[np.floating], hand: HandLandmarks, window_px: int = 5,
                              min_m: float = 0.2, max_m: float = 6.0) -> float | None:
    """The wrist joint's depth as the knuckles put it: the median over the knuckles with valid depth.

    Each knuckle gives its surface depth, plus ``KNUCKLE_SURFACE_OFFSET_M``, plus how far the wrist lies behind
    it in the hand's metric landmarks (camera-aligned, as MediaPipe's world landmarks). None without metric
    landmarks or image size, or with fewer than two knuckles on valid depth.
    """
    if hand.world_m is None or hand.image_size is None:
        return None
    px = hand.pixels()
    z = hand.world_m[:, 2]
    implied = []
    for i in KNUCKLES:
        d = sample_depth(depth_m, px[i, 0], px[i, 1], window_px, min_m, max_m)
        if d is not None:
            implied.append(d + KNUCKLE_SURFACE_OFFSET_M + (z[0] - z[i]))
    return float(np.median(implied)) if len(implied) >= 2 else None


def measure_wrist(frame: RGBDFrame, detection: WristDetection, window_px: int = 5, min_m: float = 0.2,
                  max_m: float = 6.0, source: str = "pose", surface_offset_m: float = 0.0,
                  hand: HandLandmarks | None = None) -> WristMeasurement:
    """The wrist measurement of one frame: pixel, robust depth and the back-projected camera-frame point.

    Args:
        frame: The RGB-D frame the detection came from.
        detection: The wrist pixel and visibility.
        window_px: Odd side of the depth median patch, pixels.
        min_m: Smallest valid depth, metres.
        max_m: Largest valid depth, metres.
        source: Which tracker found the wrist: "pose" or "hand".
        surface_offset_m: Added to the measured depth before back-projection: the distance from the skin the
            camera sees to the wrist joint the tracker reports (``depth_m`` stays the raw reading).
        hand: This wrist's hand, if tracked: its knuckles correct a wrist the hand hides (module docstring).

    Returns:
        The measurement; ``depth_m`` and ``p_camera`` are None when the frame has no depth image or no valid
        depth around the wrist.

    Raises:
        InvalidInputError: Bad window, range or source.
    """
    if source not in WRIST_SOURCES:
        raise InvalidInputError(f"wrist source must be one of {WRIST_SOURCES}, got {source!r}")
    u_px, v_px = detection.uv_px
    depth: float | None = None
    p_camera: tuple[float, float, float] | None = None
    if frame.depth_m is not None:
        depth = sample_depth(frame.depth_m, u_px, v_px, window_px, min_m, max_m)
    else:
        _check_range(window_px, min_m, max_m)
    hidden = False
    if depth is not None:
        # The sensor sees the skin; the wrist joint lies about half the wrist's thickness behind it.
        z_joint = depth + surface_offset_m
        if hand is not None and frame.depth_m is not None:
            z_knuckles = wrist_depth_from_knuckles(frame.depth_m, hand, window_px, min_m, max_m)
            if z_knuckles is not None and HIDDEN_WRIST_MIN_M < z_knuckles - z_joint < HIDDEN_WRIST_MAX_M:
                z_joint, hidden = z_knuckles, True
        x, y, z = frame.intrinsics.deproject(u_px, v_px, z_joint)
        p_camera = (float(x), float(y), float(z))
    return WristMeasurement(t_s=frame.t_s, uv_px=(float(u_px), float(v_px)), visibility=detection.visibility,
                            source=source, depth_m=depth, p_camera=p_camera, hidden_by_hand=hidden)


__all__ = ["WRIST_SOURCES", "measure_wrist", "sample_depth", "wrist_depth_from_knuckles"]
