"""A synthetic RGB-D view of the virtual operator: a room, an ArUco marker board, and the operator's arm.

Colour and depth are rendered with numpy/OpenCV so they are consistent by construction: the depth at the
wrist pixel is the distance of the rendered hand, with D435-like noise (standard deviation growing with the
square of the distance, quantised to millimetres, random holes).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import cv2
import numpy as np

from camteleop.geometry import FloatArray, Pose, rotation_from_rotvec
from camteleop.types import Intrinsics

# D435: depth RMS error ~ z^2 * subpixel / (focal_px * baseline_m) with a 50 mm baseline.
_D435_BASELINE_M = 0.050
_D435_FOCAL_PX = 382.0
SKIN_RGB = (205, 160, 130)
WRIST_RADIUS_M = 0.025  # half an adult wrist's thickness; matches tracking.wrist_surface_offset_m
HAND_CHAINS = ((0, 1, 2, 3, 4), (0, 5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (0, 17, 18, 19, 20),
               (5, 9, 13, 17))


@dataclass(frozen=True)
class SceneConfig:
    """Geometry and sensor model of the synthetic operator view.

    Attributes:
        intrinsics: Camera model (default: a D435 colour stream at 640x480).
        camera_T_marker: Pose of the marker board in the camera frame.
        p_shoulder_marker: The operator's shoulder, marker frame, metres (the arm is drawn from it).
        wall_depth_m: Distance of the back wall.
        depth_subpixel: Stereo matching sub-pixel accuracy (0.08 typical); 0 disables depth noise.
        hole_fraction: Fraction of depth pixels randomly missing.
        marker_id: ArUco id drawn on the board.
        marker_size_m: Marker side, metres.
        dictionary: ArUco dictionary name.
    """

    intrinsics: Intrinsics = field(default_factory=lambda: Intrinsics(640, 480, 615.0, 615.0, 319.5, 239.5))
    camera_T_marker: Pose = field(default_factory=lambda: Pose(
        np.diag([1.0, -1.0, -1.0]) @ rotation_from_rotvec([0.25, 0.35, 0.0]), np.array([-0.38, 0.22, 1.55])))
    p_shoulder_marker: tuple[float, float, float] = (0.62, 0.62, -0.10)
    wall_depth_m: float = 2.6
    depth_subpixel: float = 0.08
    hole_fraction: float = 0.02
    marker_id: int = 0
    marker_size_m: float = 0.20
    dictionary: str = "DICT_4X4_50"


class SceneRenderer:
    """Renders colour and depth of the operator view for a wrist position and a set of hand points."""

    def __init__(self, config: SceneConfig, seed: int = 0) -> None:
        from camteleop.perception.calibration import render_marker

        self.config = config
        self._rng = np.random.default_rng(seed)
        k = config.intrinsics
        h, w = k.height, k.width
        # Back wall: a warm gradient with a fixed texture so the image is not trivially flat.
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        tex = cv2.GaussianBlur(np.random.default_rng(1234).uniform(0, 40, (h, w)).astype(np.float32), (0, 0), 3)
        base = np.stack([105 + 0.04 * yy + tex, 125 + 0.03 * xx + tex, 150 + tex], axis=-1)  # cool grey-blue
        color = np.clip(base, 0, 255).astype(np.uint8)
        depth = np.full((h, w), config.wall_depth_m, np.float32)
        # Marker board: a plane through the marker pose; depth by ray-plane intersection inside the board.
        board_half_m = config.marker_size_m * 0.75
        corners_marker = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]], float) * board_half_m
        corners_px = k.project(config.camera_T_marker.apply(corners_marker)).astype(np.int32)
        board_mask = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(board_mask, corners_px, (1,))
        normal = config.camera_T_marker.rotation[:, 2]
        origin = config.camera_T_marker.translation
        rays = np.stack([(xx - k.cx) / k.fx, (yy - k.cy) / k.fy, np.ones_like(xx)], axis=-1)
        z_board = (normal @ origin) / (rays @ normal)
        depth = np.where(board_mask > 0, z_board, depth).astype(np.float32)
        color[board_mask > 0] = (235, 235, 235)
        color = render_marker(color, k, config.camera_T_marker, config.dictionary, config.marker_id,
                              config.marker_size_m)
        self._background_color = color
        self._background_depth = depth
        self.p_shoulder_camera = config.camera_T_marker.apply(np.array(config.p_shoulder_marker))

    def render(self, p_wrist_camera: FloatArray, p_hand_camera: FloatArray | None) -> tuple[np.ndarray, np.ndarray]:
        """Render one frame.

        Args:
            p_wrist_camera: The wrist, camera frame, metres.
            p_hand_camera: The 21 hand landmarks, camera frame (N x 3), or None when the hand is hidden.

        Returns:
            (color uint8 HxWx3 RGB, depth_m float32 HxW with NaN holes).
        """
        color = self._background_color.copy()
        depth = self._background_depth.copy()
        # The forearm, then the hand's bones; each drawn as short pieces at their own depth (nearer wins).
        self._segment(color, depth, self.p_shoulder_camera, p_wrist_camera, 0.035, 8)
        self._segment(color, depth, p_wrist_camera, p_wrist_camera, WRIST_RADIUS_M, 1)
        if p_hand_camera is not None:
            for chain in HAND_CHAINS:
                for i, j in itertools.pairwise(chain):
                    self._segment(color, depth, p_hand_camera[i], p_hand_camera[j], 0.009, 3)
        return color, self._sensor_depth(depth)

    def _segment(self, color: np.ndarray, depth: np.ndarray, pa: FloatArray, pb: FloatArray, radius_m: float,
                 pieces: int) -> None:
        """Draw a capsule of the given radius from pa to pb (camera frame) into colour and depth."""
        k = self.config.intrinsics
        ends = np.linspace(0.0, 1.0, pieces + 1)
        for a, b in itertools.pairwise(ends):
            qa, qb = pa + a * (pb - pa), pa + b * (pb - pa)
            z = float(0.5 * (qa[2] + qb[2])) - radius_m  # the surface faces the camera
            if z <= 0.05:
                continue
            thickness = max(2, round(2.0 * radius_m * k.fx / z))
            ua, ub = (tuple(round(c) for c in k.project(q)) for q in (qa, qb))
            x0 = max(0, min(ua[0], ub[0]) - thickness)
            x1 = min(k.width, max(ua[0], ub[0]) + thickness + 1)
            y0 = max(0, min(ua[1], ub[1]) - thickness)
            y1 = min(k.height, max(ua[1], ub[1]) + thickness + 1)
            if x0 >= x1 or y0 >= y1:
                continue
            mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
            cv2.line(mask, (ua[0] - x0, ua[1] - y0), (ub[0] - x0, ub[1] - y0), (1,), thickness)
            roi_depth = depth[y0:y1, x0:x1]
            hit = (mask > 0) & (roi_depth > z)
            roi_depth[hit] = z
            color[y0:y1, x0:x1][hit] = SKIN_RGB

    def _sensor_depth(self, depth: np.ndarray) -> np.ndarray:
        cfg = self.config
        out = depth.astype(np.float32, copy=True)
        if cfg.depth_subpixel > 0:
            sigma = out * out * (cfg.depth_subpixel / (_D435_FOCAL_PX * _D435_BASELINE_M))
            out += (self._rng.standard_normal(out.shape).astype(np.float32) * sigma).astype(np.float32)
        out = np.round(out * 1000.0) / 1000.0  # the sensor reports whole millimetres
        if cfg.hole_fraction > 0:
            out[self._rng.random(out.shape) < cfg.hole_fraction] = np.nan
        return out.astype(np.float32)
