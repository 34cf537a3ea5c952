"""Debug overlays on camera frames, and an annotated-video writer."""

from __future__ import annotations

import logging
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np

from camteleop.errors import CamTeleopError
from camteleop.geometry import Pose
from camteleop.types import Intrinsics, OperatorObservation

log = logging.getLogger(__name__)

HAND_EDGES = ((0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (5, 9), (9, 10), (10, 11),
              (11, 12), (9, 13), (13, 14), (14, 15), (15, 16), (13, 17), (0, 17), (17, 18), (18, 19), (19, 20))


def draw_overlay(color_rgb: np.ndarray, obs: OperatorObservation, intrinsics: Intrinsics,
                 camera_T_marker: Pose | None = None, marker_size_m: float = 0.2) -> np.ndarray:
    """Return a copy of the frame with landmarks, wrist, marker axes, gesture and stage timings drawn.

    Args:
        color_rgb: The frame's colour image (RGB).
        obs: The observation computed from that frame.
        intrinsics: The camera model (for the marker axes).
        camera_T_marker: The calibration, drawn as axes at the marker; None to skip.
        marker_size_m: Axis length scale, metres.
    """
    img = np.ascontiguousarray(color_rgb).copy()
    if camera_T_marker is not None:
        rvec, _ = cv2.Rodrigues(camera_T_marker.rotation)
        cv2.drawFrameAxes(img, intrinsics.K, intrinsics.dist_array, rvec, camera_T_marker.translation,
                          marker_size_m * 0.75, 2)
    if obs.hand is not None and obs.hand.image_size is not None:
        px = obs.hand.pixels().astype(int)
        for i, j in HAND_EDGES:
            cv2.line(img, tuple(px[i]), tuple(px[j]), (0, 220, 0), 2, cv2.LINE_AA)
        for p in px:
            cv2.circle(img, tuple(p), 3, (255, 40, 40), -1, cv2.LINE_AA)
    if obs.wrist is not None:
        u, v = (round(c) for c in obs.wrist.uv_px)
        accepted = obs.flags.wrist_accepted
        cv2.circle(img, (u, v), 7, (0, 255, 255) if accepted else (255, 0, 0), 2, cv2.LINE_AA)
        depth = "no depth" if obs.wrist.depth_m is None else f"{obs.wrist.depth_m:.3f} m"
        _text(img, depth, (u + 10, v - 10))
    lines = [f"gesture: {obs.gesture.value} ({obs.finger_count})",
             "wrist[marker]: " + ("lost" if obs.p_wrist_marker is None else
                                  " ".join(f"{c:+.3f}" for c in obs.p_wrist_marker))]
    if obs.roll_quat_xyzw is not None:
        roll = 2.0 * np.arctan2(-obs.roll_quat_xyzw[0], obs.roll_quat_xyzw[3])
        lines.append(f"roll: {np.degrees(roll):+.0f} deg")
    if obs.stage_ms:
        lines.append(" ".join(f"{k} {v:.1f}" for k, v in obs.stage_ms.items()) + " ms")
    for i, line in enumerate(lines):
        _text(img, line, (8, 20 + 20 * i))
    return img


def _text(img: np.ndarray, text: str, org: tuple[int, int]) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)


class VideoWriter:
    """Writes RGB frames to an mp4 (or avi) file; the size is taken from the first frame."""

    def __init__(self, path: str | Path, fps: float = 30.0) -> None:
        self.path = Path(path)
        self.fps = fps
        self._writer: cv2.VideoWriter | None = None
        self.frames = 0

    def write(self, frame_rgb: np.ndarray) -> None:
        """Append one RGB frame."""
        if self._writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            h, w = frame_rgb.shape[:2]
            fourcc = cv2.VideoWriter.fourcc(*("mp4v" if self.path.suffix.lower() == ".mp4" else "MJPG"))
            self._writer = cv2.VideoWriter(str(self.path), fourcc, self.fps, (w, h))
            if not self._writer.isOpened():
                raise CamTeleopError(f"cannot write video {self.path}: OpenCV has no encoder for it; use .avi")
        self._writer.write(cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR))
        self.frames += 1

    def close(self) -> None:
        """Finish the file."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            log.info("wrote %d frames to %s", self.frames, self.path)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
