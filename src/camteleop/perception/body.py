"""Body tracking: find the operator's wrist in the color image with MediaPipe Pose.

Pixel coordinates are MediaPipe's normalised landmark coordinates times the image size (``u = x * width``,
``v = y * height``), the same convention as :meth:`camteleop.types.HandLandmarks.pixels`.
"""

from __future__ import annotations

import abc
import logging
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from camteleop.config import TrackingConfig
from camteleop.errors import ConfigError, DependencyError, InvalidInputError, TrackingError
from camteleop.types import RGBDFrame, check_rgb_image

log = logging.getLogger(__name__)

SIDES = ("right", "left")
# MediaPipe Pose landmark indices (wrist, elbow, shoulder) per anatomical side, for a non-mirrored image.
_LANDMARKS = {"right": (16, 14, 12), "left": (15, 13, 11)}
_OTHER_SIDE = {"right": "left", "left": "right"}


@dataclass(frozen=True)
class WristDetection:
    """The operator's wrist in one color image.

    Attributes:
        uv_px: Wrist pixel (u, v); may lie slightly outside the image when the wrist is at the border.
        visibility: MediaPipe's confidence that the wrist is visible, in [0, 1].
        side: The operator's anatomical arm, "right" or "left".
        elbow_uv_px: Elbow pixel (u, v) of the same arm (for overlays), or None.
        shoulder_uv_px: Shoulder pixel (u, v) of the same arm (for overlays), or None.
    """

    uv_px: tuple[float, float]
    visibility: float
    side: str
    elbow_uv_px: tuple[float, float] | None = None
    shoulder_uv_px: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.side not in SIDES:
            raise InvalidInputError(f"WristDetection.side must be one of {SIDES}, got {self.side!r}")
        if not all(np.isfinite(self.uv_px)) or not np.isfinite(self.visibility):
            raise InvalidInputError(f"WristDetection needs a finite pixel and visibility, got "
                                    f"uv_px={self.uv_px} visibility={self.visibility}")


class BodyTracker(abc.ABC):
    """Finds the operator's wrist in a color image. Use as a context manager or call :meth:`close`."""

    @abc.abstractmethod
    def detect(self, color_rgb: NDArray[np.uint8]) -> WristDetection | None:
        """Find the wrist in one image.

        Args:
            color_rgb: H x W x 3 uint8 image, RGB order.

        Returns:
            The wrist, or None when no body is found or the wrist is not visible enough.

        Raises:
            InvalidInputError: The image is not H x W x 3 uint8.
            TrackingError: The tracker failed or is closed.
        """

    def detect_frame(self, frame: RGBDFrame) -> WristDetection | None:
        """Find the wrist in a frame (the pipeline calls this).

        Trackers that need more than the colour image override it (the virtual operator's scripted tracker
        reads its ground truth by ``frame.seq``).
        """
        return self.detect(frame.color)

    def close(self) -> None:  # noqa: B027 - optional hook; trackers without resources need not override it
        """Release the tracker's resources. Safe to call twice."""

    def __enter__(self) -> BodyTracker:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class MediaPipePoseTracker(BodyTracker):
    """The wrist from MediaPipe Pose (33 body landmarks), one model call per frame.

    Args:
        side: The operator's arm to track, "right" (landmark 16) or "left" (landmark 15).
        visibility_min: Wrists below this MediaPipe visibility are reported as not detected.
        static_image_mode: True for unrelated photos (detect on every image); False for video (track
            between frames, faster and steadier).
        mirrored: The image is mirrored (selfie view). MediaPipe names landmarks by the side the body appears
            to have in the image, so a mirrored image swaps them; this undoes the swap.
        model_complexity: Must be 1: it is the only pose model shipped inside the mediapipe 0.10.21 wheel
            (0 and 2 are downloaded on first use, which fails offline).

    Raises:
        ConfigError: A parameter is out of range.
        DependencyError: mediapipe is not installed.
    """

    def __init__(self, side: str = "right", visibility_min: float = 0.5, static_image_mode: bool = False,
                 mirrored: bool = False, model_complexity: int = 1) -> None:
        if side not in SIDES:
            raise ConfigError(f"side: {side!r} is not allowed; choose one of {SIDES}")
        if not 0.0 <= visibility_min <= 1.0:
            raise ConfigError(f"visibility_min: {visibility_min!r} must be in [0, 1]")
        if model_complexity != 1:
            raise ConfigError(
                f"model_complexity: {model_complexity!r} is not available; use 1. Only the complexity-1 pose "
                "model ships inside the mediapipe wheel; 0 (lite) and 2 (heavy) are downloaded at first use, "
                "which fails without internet access")
        self.side = side
        self.visibility_min = float(visibility_min)
        self.mirrored = bool(mirrored)
        # In a mirrored image the person's right arm looks like a left arm to MediaPipe.
        image_side = _OTHER_SIDE[side] if mirrored else side
        self._indices = _LANDMARKS[image_side]
        try:
            from mediapipe.python.solutions import pose as mp_pose
        except ImportError as exc:
            raise DependencyError(f"mediapipe is not available ({exc}); install it with: "
                                  "pip install mediapipe==0.10.21") from exc
        self._pose: Any = mp_pose.Pose(static_image_mode=static_image_mode, model_complexity=1)
        log.debug("MediaPipe Pose ready: side=%s mirrored=%s static=%s", side, mirrored, static_image_mode)

    @classmethod
    def from_config(cls, cfg: TrackingConfig, static_image_mode: bool = False) -> MediaPipePoseTracker:
        """A tracker with the side, visibility threshold and mirroring of the tracking config."""
        return cls(side=cfg.side, visibility_min=cfg.visibility_min, static_image_mode=static_image_mode,
                   mirrored=cfg.mirrored)

    def detect(self, color_rgb: NDArray[np.uint8]) -> WristDetection | None:
        """Find the wrist in one RGB image; see :meth:`BodyTracker.detect`."""
        image = check_rgb_image(color_rgb)
        if self._pose is None:
            raise TrackingError("MediaPipePoseTracker is closed; create a new tracker")
        try:
            result = self._pose.process(image)
        except (RuntimeError, ValueError) as exc:
            raise TrackingError(f"MediaPipe Pose failed on a {image.shape} image: {exc}") from exc
        if result.pose_landmarks is None:
            log.debug("no body found")
            return None
        h, w = image.shape[:2]
        landmarks = result.pose_landmarks.landmark
        wrist, elbow, shoulder = (landmarks[i] for i in self._indices)
        visibility = float(wrist.visibility)
        if visibility < self.visibility_min:
            log.debug("%s wrist visibility %.2f below %.2f", self.side, visibility, self.visibility_min)
            return None
        return WristDetection(uv_px=(float(wrist.x) * w, float(wrist.y) * h), visibility=visibility,
                              side=self.side, elbow_uv_px=(float(elbow.x) * w, float(elbow.y) * h),
                              shoulder_uv_px=(float(shoulder.x) * w, float(shoulder.y) * h))

    def close(self) -> None:
        """Release the MediaPipe graph. Safe to call twice."""
        if self._pose is not None:
            self._pose.close()
            self._pose = None


__all__ = ["SIDES", "BodyTracker", "MediaPipePoseTracker", "WristDetection"]
