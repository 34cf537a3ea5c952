"""Choose the object to grasp: allowed class, then highest confidence and closest to the gripper.

The paper chooses by "highest confidence and closest"; its code used class priority and box area instead
(DESIGN.md section 6, item 6). Here both criteria are combined into one score::

    score = confidence * exp(-distance_m / distance_scale_m)

and the highest score wins. Why this rule: it is monotone in both criteria (more confident or closer always
helps), has no hard thresholds that make the choice flip between frames, and has one interpretable knob: a
target ``d`` metres further away needs ``exp(d / distance_scale_m)`` times the confidence to win (with the
default 0.5 m: 0.1 m further needs 1.22x the confidence, 0.3 m further 1.82x). A small scale makes proximity
dominate, a large one confidence. Candidates below ``min_confidence``, beyond ``max_distance_m`` or without
valid depth are dropped first; ties go to the closer object.

Proximity is the distance from the gripper to the object's 3D position: from a given reference point in the
body frame (e.g. the hand frame's origin), else from the camera's origin (the hand camera rides on the
gripper). The 3D position is the robust median of the valid aligned depth inside the mask (or inside the
central part of the box without a mask), back-projected at the mask centroid (box centre) and mapped into
the body frame with ``body_T_camera``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from camteleop.autonomy.detection import Detection
from camteleop.config import DetectionConfig
from camteleop.errors import InvalidInputError
from camteleop.geometry import FloatArray, Pose
from camteleop.types import Intrinsics

log = logging.getLogger(__name__)

#: Graspable classes: the paper's COCO classes and the simulation's object labels.
DEFAULT_ALLOWED_CLASSES: tuple[str, ...] = DetectionConfig().allowed_classes


@dataclass(frozen=True)
class Target:
    """The object chosen for grasping.

    Attributes:
        detection: The detection it came from.
        p_camera: Object point in the camera's optical frame, metres.
        p_body: The same point in the robot body frame, metres.
        distance_m: Distance from the gripper reference point (or the camera origin), metres.
        score: The selection score ``confidence * exp(-distance_m / distance_scale_m)``.
    """

    detection: Detection
    p_camera: tuple[float, float, float]
    p_body: tuple[float, float, float]
    distance_m: float
    score: float


def _check_depth(depth_m: object, intrinsics: Intrinsics) -> NDArray[np.floating]:
    if not isinstance(depth_m, np.ndarray) or depth_m.ndim != 2 or not np.issubdtype(depth_m.dtype, np.floating):
        raise InvalidInputError(f"depth_m must be an H x W float array in metres, got "
                                f"{getattr(depth_m, 'shape', type(depth_m).__name__)} "
                                f"{getattr(depth_m, 'dtype', '')}")
    if depth_m.shape != (intrinsics.height, intrinsics.width):
        raise InvalidInputError(f"depth_m is {depth_m.shape[1]}x{depth_m.shape[0]} but the intrinsics are "
                                f"{intrinsics.width}x{intrinsics.height}; use depth aligned to the color image")
    return depth_m


def locate_object(detection: Detection, depth_m: NDArray[np.floating], intrinsics: Intrinsics, *,
                  min_depth_m: float = 0.05, max_depth_m: float = 6.0, box_keep_fraction: float = 0.5,
                  min_depth_pixels: int = 10) -> FloatArray | None:
    """The object's 3D point in the camera frame from the aligned depth image.

    With a mask: median of the valid depths on the mask, back-projected at the mask centroid. Without one:
    median over the central ``box_keep_fraction`` of the box (per side; the box corners are mostly
    background), back-projected at the box centre.

    Args:
        detection: The detection.
        depth_m: H x W depth in metres aligned to the color image; NaN, inf, zero and values outside
            [min_depth_m, max_depth_m] count as no data.
        intrinsics: The color camera model.
        min_depth_m: Smallest valid depth, metres.
        max_depth_m: Largest valid depth, metres.
        box_keep_fraction: Share of the box width and height sampled when there is no mask, (0, 1].
        min_depth_pixels: Fewest valid depth pixels for a position.

    Returns:
        ``p_camera`` (3,) in metres, or None without enough valid depth.

    Raises:
        InvalidInputError: Depth or mask shapes that do not match the intrinsics.
    """
    depth = _check_depth(depth_m, intrinsics)
    h, w = depth.shape
    if detection.mask is not None:
        if detection.mask.shape != (h, w):
            raise InvalidInputError(f"detection mask is {detection.mask.shape}, depth is {(h, w)}; both must "
                                    f"match the color image")
        rows, cols = np.nonzero(detection.mask)
        if rows.size == 0:
            return None
        values = depth[rows, cols]
        u_px, v_px = float(cols.mean()), float(rows.mean())
    else:
        x0, y0, x1, y1 = detection.box_xyxy_px
        cx, cy = detection.center_px
        hw, hh = 0.5 * box_keep_fraction * (x1 - x0), 0.5 * box_keep_fraction * (y1 - y0)
        # Pixels overlapping the shrunken box (at least the one holding the centre), clipped to the image.
        c0, c1 = math.floor(cx - hw), math.ceil(cx + hw)
        r0, r1 = math.floor(cy - hh), math.ceil(cy + hh)
        c0, c1 = max(c0, 0), min(max(c1, c0 + 1), w)
        r0, r1 = max(r0, 0), min(max(r1, r0 + 1), h)
        values = depth[r0:r1, c0:c1].ravel()
        u_px, v_px = cx - 0.5, cy - 0.5  # box convention -> pixel-centre (index) convention
    # NaN fails both comparisons, inf the upper bound.
    valid = values[(values >= min_depth_m) & (values <= max_depth_m)]
    if valid.size < min_depth_pixels:
        return None
    z_m = float(np.median(valid))
    return intrinsics.deproject(u_px, v_px, z_m)


def rank_targets(detections: Iterable[Detection], depth_m: NDArray[np.floating], intrinsics: Intrinsics,
                 body_T_camera: Pose, allowed: Sequence[str] = DEFAULT_ALLOWED_CLASSES, *,
                 p_reference_body: ArrayLike | None = None, min_confidence: float = 0.4,
                 distance_scale_m: float = 0.5, max_distance_m: float = 2.0, min_depth_m: float = 0.05,
                 max_depth_m: float = 6.0, box_keep_fraction: float = 0.5, min_depth_pixels: int = 10
                 ) -> list[Target]:
    """Every valid candidate as a :class:`Target`, best first (see the module docstring for the rule).

    Args:
        detections: This frame's detections.
        depth_m: H x W depth in metres aligned to the color image (NaN = no data).
        intrinsics: The color camera model.
        body_T_camera: Camera pose in the robot body frame.
        allowed: Class names that may be grasped.
        p_reference_body: The gripper point (body frame, metres) distances are measured from; None: the
            camera origin.
        min_confidence: Drop detections below this confidence.
        distance_scale_m: Distance over which the score falls by a factor e, metres (> 0).
        max_distance_m: Drop objects further than this, metres.
        min_depth_m: Smallest valid depth, metres.
        max_depth_m: Largest valid depth, metres.
        box_keep_fraction: Share of the box sampled for depth without a mask, (0, 1].
        min_depth_pixels: Fewest valid depth pixels for a position.

    Returns:
        The candidates, highest score first (ties: closer first); empty when none is valid.

    Raises:
        InvalidInputError: Bad depth image, mask, reference point or parameters.
    """
    if not (math.isfinite(distance_scale_m) and distance_scale_m > 0):
        raise InvalidInputError(f"distance_scale_m must be a positive number, got {distance_scale_m!r}")
    if not (0.0 < box_keep_fraction <= 1.0):
        raise InvalidInputError(f"box_keep_fraction must be in (0, 1], got {box_keep_fraction!r}")
    if not (math.isfinite(min_depth_m) and math.isfinite(max_depth_m) and 0.0 <= min_depth_m < max_depth_m):
        raise InvalidInputError(f"need 0 <= min_depth_m < max_depth_m, got {min_depth_m!r}, {max_depth_m!r}")
    if isinstance(min_depth_pixels, bool) or not isinstance(min_depth_pixels, int) or min_depth_pixels < 1:
        raise InvalidInputError(f"min_depth_pixels must be a positive integer, got {min_depth_pixels!r}")
    p_ref: FloatArray | None = None
    if p_reference_body is not None:
        p_ref = np.asarray(p_reference_body, dtype=np.float64).reshape(-1)
        if p_ref.shape != (3,) or not np.all(np.isfinite(p_ref)):
            raise InvalidInputError(f"p_reference_body must be 3 finite numbers (metres), got {p_reference_body!r}")
    _check_depth(depth_m, intrinsics)
    allowed_set = set(allowed)
    targets: list[Target] = []
    for det in detections:
        why = f"{det.class_name} ({det.confidence:.2f}) at {tuple(round(v) for v in det.box_xyxy_px)}"
        if det.class_name not in allowed_set:
            log.debug("dropped %s: class not in the allowed list %s", why, sorted(allowed_set))
            continue
        if det.confidence < min_confidence:
            log.debug("dropped %s: confidence below %.2f", why, min_confidence)
            continue
        p_camera = locate_object(det, depth_m, intrinsics, min_depth_m=min_depth_m, max_depth_m=max_depth_m,
                                 box_keep_fraction=box_keep_fraction, min_depth_pixels=min_depth_pixels)
        if p_camera is None:
            log.debug("dropped %s: fewer than %d valid depth pixels on it", why, min_depth_pixels)
            continue
        p_body = body_T_camera.apply(p_camera)
        distance = float(np.linalg.norm(p_camera if p_ref is None else p_body - p_ref))
        if distance > max_distance_m:
            log.debug("dropped %s: %.2f m away, beyond %.2f m", why, distance, max_distance_m)
            continue
        score = det.confidence * math.exp(-distance / distance_scale_m)
        targets.append(Target(det, (float(p_camera[0]), float(p_camera[1]), float(p_camera[2])),
                              (float(p_body[0]), float(p_body[1]), float(p_body[2])), distance, score))
    targets.sort(key=lambda t: (-t.score, t.distance_m))
    return targets


def select_target(detections: Iterable[Detection], depth_m: NDArray[np.floating], intrinsics: Intrinsics,
                  body_T_camera: Pose, allowed: Sequence[str] = DEFAULT_ALLOWED_CLASSES, *,
                  p_reference_body: ArrayLike | None = None, min_confidence: float = 0.4,
                  distance_scale_m: float = 0.5, max_distance_m: float = 2.0, min_depth_m: float = 0.05,
                  max_depth_m: float = 6.0, box_keep_fraction: float = 0.5, min_depth_pixels: int = 10
                  ) -> Target | None:
    """The best grasp target, or None when no candidate is valid (the debug log says why each was dropped).

    Same arguments as :func:`rank_targets`.
    """
    ranked = rank_targets(detections, depth_m, intrinsics, body_T_camera, allowed,
                          p_reference_body=p_reference_body, min_confidence=min_confidence,
                          distance_scale_m=distance_scale_m, max_distance_m=max_distance_m,
                          min_depth_m=min_depth_m, max_depth_m=max_depth_m, box_keep_fraction=box_keep_fraction,
                          min_depth_pixels=min_depth_pixels)
    if not ranked:
        log.debug("no valid grasp target")
        return None
    return ranked[0]


class TargetSelector:
    """:func:`select_target` with its parameters from the ``detection`` config section.

    Args:
        cfg: The detection section of the configuration.
    """

    def __init__(self, cfg: DetectionConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else DetectionConfig()

    def rank(self, detections: Iterable[Detection], depth_m: NDArray[np.floating], intrinsics: Intrinsics,
             body_T_camera: Pose, p_reference_body: ArrayLike | None = None) -> list[Target]:
        """All valid candidates, best first (see :func:`rank_targets`)."""
        c = self.cfg
        return rank_targets(detections, depth_m, intrinsics, body_T_camera, c.allowed_classes,
                            p_reference_body=p_reference_body, min_confidence=c.min_confidence,
                            distance_scale_m=c.distance_scale_m, max_distance_m=c.max_distance_m,
                            min_depth_m=c.min_depth_m, max_depth_m=c.max_depth_m,
                            box_keep_fraction=c.box_keep_fraction, min_depth_pixels=c.min_depth_pixels)

    def select(self, detections: Iterable[Detection], depth_m: NDArray[np.floating], intrinsics: Intrinsics,
               body_T_camera: Pose, p_reference_body: ArrayLike | None = None) -> Target | None:
        """The best target or None (see :func:`select_target`)."""
        ranked = self.rank(detections, depth_m, intrinsics, body_T_camera, p_reference_body)
        if not ranked:
            log.debug("no valid grasp target")
        return ranked[0] if ranked else None


__all__ = ["DEFAULT_ALLOWED_CLASSES", "Target", "TargetSelector", "locate_object", "rank_targets",
           "select_target"]
