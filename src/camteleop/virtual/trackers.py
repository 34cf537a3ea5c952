"""Scripted trackers: the virtual operator's wrist pixel and hand landmarks, as MediaPipe would report them.

MediaPipe cannot see the rendered arm, so these read the ground truth of each frame from the
:class:`~camteleop.cameras.synthetic.SyntheticSource` and project it, with pixel noise, dropouts and
occasional outliers. They implement the same interfaces as the MediaPipe trackers, so everything
downstream (depth sampling, filtering, orientation, gestures, debouncing) runs unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from camteleop.cameras.synthetic import SyntheticSource
from camteleop.errors import InvalidInputError
from camteleop.perception.body import BodyTracker, WristDetection
from camteleop.perception.hands import HandTracker
from camteleop.types import HandLandmarks, RGBDFrame


@dataclass(frozen=True)
class TrackerNoise:
    """How the scripted trackers deviate from the truth.

    Attributes:
        pixel_sigma_px: Standard deviation of the pixel noise.
        dropout_prob: Probability that a frame has no detection.
        outlier_prob: Probability that a detection is displaced by ``outlier_px`` in a random direction.
        outlier_px: Size of an outlier, pixels.
        world_sigma_m: Noise of the metric (world) hand landmarks, metres.
    """

    pixel_sigma_px: float = 1.5
    dropout_prob: float = 0.02
    outlier_prob: float = 0.01
    outlier_px: float = 60.0
    world_sigma_m: float = 0.002

    def __post_init__(self) -> None:
        for name in ("pixel_sigma_px", "outlier_px", "world_sigma_m"):
            if not getattr(self, name) >= 0:
                raise InvalidInputError(f"TrackerNoise.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("dropout_prob", "outlier_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InvalidInputError(f"TrackerNoise.{name} must be in [0, 1], got {getattr(self, name)}")


class _Scripted:
    def __init__(self, source: SyntheticSource, noise: TrackerNoise | None, seed: int) -> None:
        self.source = source
        self.noise = noise or TrackerNoise()
        self._rng = np.random.default_rng(seed)

    def _perturb(self, uv: np.ndarray) -> np.ndarray | None:
        n = self.noise
        if self._rng.random() < n.dropout_prob:
            return None
        uv = uv + self._rng.normal(0.0, n.pixel_sigma_px, uv.shape)
        if self._rng.random() < n.outlier_prob:
            angle = self._rng.uniform(0, 2 * np.pi)
            uv = uv + n.outlier_px * np.array([np.cos(angle), np.sin(angle)])
        return uv


class ScriptedBodyTracker(_Scripted, BodyTracker):
    """The virtual operator's wrist pixel (the right wrist; the script drives one arm)."""

    def __init__(self, source: SyntheticSource, noise: TrackerNoise | None = None, seed: int = 1) -> None:
        super().__init__(source, noise, seed)

    def detect(self, color_rgb: np.ndarray) -> WristDetection | None:
        """Not available: the scripted tracker needs the frame's sequence number (use detect_frame)."""
        raise InvalidInputError("ScriptedBodyTracker works on frames of its SyntheticSource; call detect_frame")

    def detect_frame(self, frame: RGBDFrame) -> WristDetection | None:
        """The wrist of the frame's ground truth, projected, with noise."""
        truth = self.source.truth(frame.seq)
        uv = self._perturb(frame.intrinsics.project(truth.p_wrist_camera))
        k = frame.intrinsics
        if uv is None or not (0 <= uv[0] < k.width and 0 <= uv[1] < k.height):
            return None
        return WristDetection((float(uv[0]), float(uv[1])), 0.95, "right")


class ScriptedHandTracker(_Scripted, HandTracker):
    """The virtual operator's 21 hand landmarks (image-normalised + metric), MediaPipe-style."""

    def __init__(self, source: SyntheticSource, noise: TrackerNoise | None = None, seed: int = 2) -> None:
        super().__init__(source, noise, seed)

    def detect(self, color_rgb: np.ndarray) -> HandLandmarks | None:
        """Not available: the scripted tracker needs the frame's sequence number (use detect_frame)."""
        raise InvalidInputError("ScriptedHandTracker works on frames of its SyntheticSource; call detect_frame")

    def detect_frame(self, frame: RGBDFrame) -> HandLandmarks | None:
        """The hand of the frame's ground truth (None when the script hides it), with noise."""
        truth = self.source.truth(frame.seq)
        if truth.p_hand_camera is None:
            return None
        k = frame.intrinsics
        p = truth.p_hand_camera
        uv = self._perturb(k.project(p))
        if uv is None:
            return None
        # MediaPipe's z: depth relative to the wrist, in the same scale as x (normalised by image width).
        z_rel = (p[:, 2] - p[0, 2]) * k.fx / p[0, 2] / k.width
        image_xyz = np.column_stack([uv[:, 0] / k.width, uv[:, 1] / k.height, z_rel])
        # MediaPipe's world landmarks: metres, camera-aligned axes, origin near the hand's centre.
        world = p - p[[0, 5, 9, 13, 17]].mean(axis=0)
        world = world + self._rng.normal(0.0, self.noise.world_sigma_m, world.shape)
        return HandLandmarks(image_xyz, world, "Right", 0.95, (k.width, k.height))
