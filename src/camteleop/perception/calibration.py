"""Camera-to-marker calibration with one ArUco marker (DESIGN.md section 2, fix 8 of section 6).

The marker defines the operator frame. Its pose ``camera_T_marker`` follows the OpenCV ArUco convention:
origin at the marker centre, x right, y up, z out of the printed face; corners in the detector's order
(top-left, top-right, bottom-right, bottom-left of the marker image). Only the configured id counts, the
pose is averaged over several frames with outliers dropped, and it can be re-checked later.

``render_marker`` draws a marker into an image at a known pose with the same convention, for tests and
synthetic scenes.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from camteleop.config import MarkerConfig
from camteleop.errors import CalibrationError, CameraTimeoutError, InvalidInputError, MarkerNotFoundError
from camteleop.geometry import FloatArray, Pose, mean_rotation, rotation_angle_rad
from camteleop.types import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)


class FrameReader(Protocol):
    """Anything with ``read() -> RGBDFrame`` (a ``camteleop.cameras`` frame source)."""

    def read(self) -> RGBDFrame:
        """Return the next frame."""
        ...


def aruco_dictionary(name: str) -> Any:
    """Return the predefined OpenCV ArUco dictionary called ``name`` (e.g. ``"DICT_4X4_50"``)."""
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        raise InvalidInputError(f"unknown ArUco dictionary {name!r}; use a name like 'DICT_4X4_50' "
                                "(see marker.dictionary in the config)")
    return cv2.aruco.getPredefinedDictionary(code)


def marker_corners_m(size_m: float) -> FloatArray:
    """The marker's four corners (4 x 3, metres) in its own frame, in the detector's order.

    Top-left, top-right, bottom-right, bottom-left as seen on the printed face: x right, y up, z = 0.
    """
    if not (math.isfinite(size_m) and size_m > 0):
        raise InvalidInputError(f"marker size must be a positive number of metres, got {size_m!r}")
    h = size_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _project(points_m: FloatArray, camera_T_marker: Pose, intrinsics: Intrinsics) -> FloatArray:
    """Project marker-frame points to distorted pixels."""
    p_camera = camera_T_marker.apply(points_m).reshape(-1, 1, 3)
    uv, _ = cv2.projectPoints(p_camera, np.zeros(3), np.zeros(3), intrinsics.K, intrinsics.dist_array)
    return np.asarray(uv, dtype=np.float64).reshape(-1, 2)


def _undistort_px(points_px: FloatArray, intrinsics: Intrinsics) -> FloatArray:
    """Distorted pixels to the pixels of the same camera without distortion (where lines are straight)."""
    if not any(intrinsics.dist):
        return points_px
    und = cv2.undistortPoints(points_px.reshape(-1, 1, 2), intrinsics.K, intrinsics.dist_array, P=intrinsics.K)
    return np.asarray(und, dtype=np.float64).reshape(-1, 2)


def _distort_px(points_px: FloatArray, intrinsics: Intrinsics) -> FloatArray:
    """Inverse of :func:`_undistort_px`."""
    if not any(intrinsics.dist):
        return points_px
    rays = np.column_stack([(points_px[:, 0] - intrinsics.cx) / intrinsics.fx,
                            (points_px[:, 1] - intrinsics.cy) / intrinsics.fy, np.ones(len(points_px))])
    uv, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intrinsics.K, intrinsics.dist_array)
    return np.asarray(uv, dtype=np.float64).reshape(-1, 2)


def _fit_line(points: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """Total-least-squares line (point, unit direction) with one pass of outlier removal."""
    for _ in range(2):
        if len(points) < 5:
            return None
        centre = points.mean(axis=0)
        _, _, vt = np.linalg.svd(points - centre)
        direction, normal = vt[0], vt[1]
        residual = np.abs((points - centre) @ normal)
        limit = max(0.3, 3.0 * 1.4826 * float(np.median(residual)))
        if np.all(residual <= limit):
            break
        points = points[residual <= limit]
    return centre, direction


def _refine_on_edges(gray: NDArray[np.uint8], corners_px: FloatArray, cells: int,
                     intrinsics: Intrinsics) -> FloatArray | None:
    """Re-estimate the corners as intersections of lines fitted to the square's four edges.

    Corner-based refinement (cornerSubPix) pulls the corners of a blurred black square inwards by a few
    tenths of a pixel, which biases distance by about 0.4 % for a 80 px marker; the edges themselves are
    not biased. Each edge is located to sub-pixel precision as the centroid of the dark-to-light gradient
    across it, sampled between the corners; lines are fitted where lens distortion is removed.

    Returns:
        Refined 4 x 2 corners (distorted pixels), or None when the edges cannot be measured.
    """
    image = gray.astype(np.float32)
    corners = corners_px.copy()
    for _ in range(2):  # the second pass re-centres the sampling window on the refined edges
        sides_px = np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)  # side i: corner i -> i+1
        centre = corners.mean(axis=0)
        lines = []
        for i in range(4):
            # Across edge i one cell spans about the adjacent sides' length / cells (perspective foreshortens).
            cell_px = min(sides_px[i - 1], sides_px[(i + 1) % 4]) / cells
            half_px = float(np.clip(0.4 * cell_px, 1.5, 8.0))
            offsets = np.arange(-half_px, half_px + 1e-9, 0.25)
            mids = 0.5 * (offsets[:-1] + offsets[1:])
            a, b = corners[i], corners[(i + 1) % 4]
            length = float(np.linalg.norm(b - a))
            if not length > 8.0:
                return None
            u = (b - a) / length
            n = np.array([u[1], -u[0]])
            if np.dot(n, 0.5 * (a + b) - centre) < 0:
                n = -n  # outwards: from the black border into the white quiet zone
            margin = max(half_px + 4.0, 0.1 * length)
            along = np.arange(margin, length - margin, 1.0)
            if len(along) < 5:
                return None
            base = a + along[:, None] * u
            grid = (base[:, None, :] + offsets[None, :, None] * n).astype(np.float32)
            profile = cv2.remap(image, grid[..., 0], grid[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            rise = np.clip(np.diff(profile.astype(np.float64), axis=1), 0.0, None)
            weight = rise.sum(axis=1)
            ok = (weight > 10.0) & (weight > 0.3 * float(np.median(weight)))
            shift = (rise[ok] @ mids) / weight[ok]
            fit = _fit_line(_undistort_px(base[ok] + shift[:, None] * n, intrinsics))
            if fit is None:
                return None
            lines.append(fit)
        refined = np.empty((4, 2))
        for i in range(4):
            (p1, d1), (p2, d2) = lines[i - 1], lines[i]  # the edges ending and starting at corner i
            det = d1[0] * (-d2[1]) + d2[0] * d1[1]
            if abs(det) < 0.17:  # edges closer than 10 degrees to parallel
                return None
            t = ((p2 - p1)[0] * (-d2[1]) + d2[0] * (p2 - p1)[1]) / det
            refined[i] = p1 + t * d1
        corners = _distort_px(refined, intrinsics)
    return corners


def _rms_px(a: FloatArray, b: FloatArray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def _check_image(image: Any, intrinsics: Intrinsics) -> NDArray[np.uint8]:
    """Return ``image`` as grayscale uint8 after checking it is an RGB (or gray) image of the right size."""
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 3)):
        raise InvalidInputError(f"expected an HxWx3 uint8 RGB image, got shape {arr.shape} dtype {arr.dtype}")
    h, w = arr.shape[:2]
    if (w, h) != (intrinsics.width, intrinsics.height):
        raise InvalidInputError(f"image is {w}x{h} but the intrinsics are for {intrinsics.width}x"
                                f"{intrinsics.height}; use the intrinsics of the camera mode that took it")
    gray = arr if arr.ndim == 2 else cv2.cvtColor(arr, cv2.COLOR_RGB2GRAY)
    return np.asarray(gray, dtype=np.uint8)


def render_marker(color_rgb: NDArray[np.uint8], intrinsics: Intrinsics, camera_T_marker: Pose,
                  dictionary: str = "DICT_4X4_50", marker_id: int = 0, size_m: float = 0.20,
                  border_bits: int = 1, white_margin: float = 0.25, supersample: int = 4) -> NDArray[np.uint8]:
    """Draw an ArUco marker (with a white quiet zone) into a copy of an image at a known pose.

    The marker's 3D square (with its quiet zone) is projected with the intrinsics and the marker image
    (``cv2.aruco.generateImageMarker``) is warped onto it, supersampled and area-averaged so the edges are
    anti-aliased. Without lens distortion the warp is the homography of the projected corners
    (``cv2.warpPerspective``); with distortion every sample is undistorted before the homography, so
    edges curve as a real lens bends them. Detecting the result gives back ``camera_T_marker``.

    Args:
        color_rgb: Background, H x W x 3 uint8 RGB (the intrinsics' size).
        intrinsics: Camera model.
        camera_T_marker: Marker pose in the camera frame (OpenCV ArUco convention), metres.
        dictionary: ArUco dictionary name.
        marker_id: Marker id in that dictionary.
        size_m: Side of the black marker square, metres.
        border_bits: Width of the black border in marker cells.
        white_margin: Width of the white quiet zone around the square, as a fraction of ``size_m``.
        supersample: Rendering scale before area averaging (1 = no anti-aliasing).

    Returns:
        A new H x W x 3 uint8 RGB image.

    Raises:
        InvalidInputError: Bad image, id, size, or a marker corner at or behind the camera plane.
    """
    if np.asarray(color_rgb).ndim != 3:
        raise InvalidInputError(f"render_marker: expected an HxWx3 uint8 RGB image, got shape {np.shape(color_rgb)}")
    _check_image(color_rgb, intrinsics)  # dtype and size
    if not (0.0 <= white_margin <= 10.0) or supersample < 1 or border_bits < 1:
        raise InvalidInputError(f"render_marker: need 0 <= white_margin <= 10, supersample >= 1, border_bits >= 1; "
                                f"got {white_margin}, {supersample}, {border_bits}")
    aruco = aruco_dictionary(dictionary)
    n_ids = int(aruco.bytesList.shape[0])
    if not 0 <= marker_id < n_ids:
        raise InvalidInputError(f"marker id {marker_id} is not in {dictionary} (ids 0..{n_ids - 1})")
    cells = int(aruco.markerSize) + 2 * border_bits

    # Size the marker texture to the projected size so the warp never has to minify much.
    square_px = _project(marker_corners_m(size_m), camera_T_marker, intrinsics)
    side_px = float(np.max(np.linalg.norm(square_px - np.roll(square_px, 1, axis=0), axis=1)))
    cell_px = int(np.clip(math.ceil(side_px * supersample / cells), 4, 256)) if np.isfinite(side_px) else 4
    marker_px = cells * cell_px
    margin_px = round(white_margin * marker_px)
    texture = np.full((marker_px + 2 * margin_px,) * 2, 255, np.uint8)
    texture[margin_px:margin_px + marker_px, margin_px:margin_px + marker_px] = cv2.aruco.generateImageMarker(
        aruco, marker_id, marker_px, borderBits=border_bits)
    total_px = texture.shape[0]

    outer_half_m = size_m / 2.0 * total_px / marker_px
    outer_m = marker_corners_m(2.0 * outer_half_m)
    if np.any(camera_T_marker.apply(outer_m)[:, 2] <= 1e-6):
        raise InvalidInputError("render_marker: the marker reaches behind the camera; move it in front (z > 0)")
    # With lens distortion the edges curve, so bound the region by points along them, not just the corners.
    steps = np.linspace(0.0, 1.0, 16, endpoint=False)[:, None]
    boundary_m = np.concatenate([a + steps * (b - a) for a, b in zip(outer_m, np.roll(outer_m, -1, axis=0),
                                                                      strict=True)])
    boundary_px = _project(boundary_m, camera_T_marker, intrinsics)

    out = np.array(color_rgb, dtype=np.uint8, copy=True)
    h, w = out.shape[:2]
    x0, y0 = (max(0, int(np.floor(v))) for v in boundary_px.min(axis=0))
    x1, y1 = (min(n, int(np.ceil(v)) + 2) for n, v in zip((w, h), boundary_px.max(axis=0), strict=True))
    if x1 <= x0 or y1 <= y0:
        log.debug("render_marker: the marker is outside the image")
        return out

    # Texture pixel edges are at -0.5 and total-0.5; an image pixel u spans [u-0.5, u+0.5], and in the
    # supersampled region it is the block s*(u - x0) .. s*(u - x0) + s - 1.
    s = supersample
    src = np.array([[-0.5, -0.5], [total_px - 0.5, -0.5], [total_px - 0.5, total_px - 0.5],
                    [-0.5, total_px - 0.5]], dtype=np.float32)
    layers = np.dstack([texture, np.full_like(texture, 255)])  # gray + coverage mask
    size = ((x1 - x0) * s, (y1 - y0) * s)
    if not any(intrinsics.dist):
        dst = ((_project(outer_m, camera_T_marker, intrinsics) - [x0, y0] + 0.5) * s - 0.5).astype(np.float32)
        warped = cv2.warpPerspective(layers, cv2.getPerspectiveTransform(src, dst), size, flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
    else:
        # Exact per sample: undistort each supersampled pixel centre, then map it into the texture.
        ideal_px = intrinsics.project(camera_T_marker.apply(outer_m)).astype(np.float32)
        ideal_T_texture = cv2.getPerspectiveTransform(src, ideal_px)
        # The sample -> texture map is smooth: evaluate it exactly every `step` samples, interpolate between.
        step = 4
        node_cols, node_rows = np.meshgrid(np.arange(0, size[0] + step, step), np.arange(0, size[1] + step, step))
        nodes_px = np.column_stack([x0 + (node_cols.ravel() + 0.5) / s - 0.5,
                                    y0 + (node_rows.ravel() + 0.5) / s - 0.5])
        ideal = _undistort_px(nodes_px, intrinsics).reshape(-1, 1, 2)
        texture_nodes = cv2.perspectiveTransform(ideal, np.linalg.inv(ideal_T_texture))
        texture_nodes = texture_nodes.reshape(*node_cols.shape, 2).astype(np.float32)
        cols, rows = np.meshgrid(np.arange(size[0], dtype=np.float32) / step,
                                 np.arange(size[1], dtype=np.float32) / step)
        texture_map = cv2.remap(texture_nodes, cols, rows, cv2.INTER_LINEAR)
        warped = cv2.remap(layers, texture_map[..., 0], texture_map[..., 1], cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
    if s > 1:
        warped = cv2.resize(warped, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    value = warped[..., 0:1].astype(np.float32)
    alpha = warped[..., 1:2].astype(np.float32) / 255.0
    roi = out[y0:y1, x0:x1].astype(np.float32)
    out[y0:y1, x0:x1] = np.clip(roi * (1.0 - alpha) + value * alpha + 0.5, 0, 255).astype(np.uint8)
    return out


@dataclass(frozen=True, eq=False)
class MarkerObservation:
    """The configured marker seen in one image.

    Attributes:
        camera_T_marker: Marker pose in the camera frame, metres.
        corners_px: 4 x 2 refined corners (detector order), pixels.
        reprojection_error_px: RMS distance between the corners and the reprojected pose, pixels.
    """

    camera_T_marker: Pose
    corners_px: NDArray[np.float64]
    reprojection_error_px: float

    def __post_init__(self) -> None:
        corners = np.array(self.corners_px, dtype=np.float64).reshape(4, 2)
        corners.setflags(write=False)
        object.__setattr__(self, "corners_px", corners)


@dataclass(frozen=True)
class Calibration:
    """The averaged camera-to-marker calibration.

    Attributes:
        camera_T_marker: Marker pose in the camera frame, metres.
        reprojection_error_px: Mean per-frame RMS reprojection error of the frames used, pixels.
        frames_used: Frames averaged.
        frames_rejected: Frames dropped (marker missing, reprojection error too high, or pose outlier).
        marker_id: The marker's id.
        dictionary: The ArUco dictionary name.
        size_m: Marker side, metres.
        created: ISO 8601 time of the calibration (UTC).
    """

    camera_T_marker: Pose
    reprojection_error_px: float
    frames_used: int
    frames_rejected: int
    marker_id: int
    dictionary: str
    size_m: float
    created: str

    def to_dict(self) -> dict[str, Any]:
        """Plain form for YAML/JSON (the 4x4 matrix as nested lists)."""
        return {"camera_T_marker": self.camera_T_marker.to_list(),
                "reprojection_error_px": float(self.reprojection_error_px),
                "frames_used": int(self.frames_used), "frames_rejected": int(self.frames_rejected),
                "marker_id": int(self.marker_id), "dictionary": self.dictionary, "size_m": float(self.size_m),
                "created": self.created}

    def save(self, path: str | Path) -> None:
        """Write the calibration as YAML."""
        p = Path(path)
        try:
            p.write_text("# camteleop camera-to-marker calibration (metres, OpenCV ArUco marker frame)\n"
                         + yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None))
        except OSError as exc:
            raise CalibrationError(f"cannot write calibration file {p}: {exc}") from None

    @staticmethod
    def from_dict(data: Any, source: str = "calibration") -> Calibration:
        """Parse the plain form, with errors naming ``source`` and the bad field."""
        if not isinstance(data, dict):
            raise CalibrationError(f"{source}: expected a mapping of calibration fields, got {type(data).__name__}")
        fields = {"camera_T_marker": list, "reprojection_error_px": float, "frames_used": int,
                  "frames_rejected": int, "marker_id": int, "dictionary": str, "size_m": float, "created": str}
        if isinstance(data.get("created"), datetime):  # an unquoted time in a hand-edited file
            data = {**data, "created": data["created"].isoformat()}
        missing = [k for k in fields if k not in data]
        if missing:
            raise CalibrationError(f"{source}: missing field(s) {missing}; re-run `camteleop calibrate --out ...`")
        for key, kind in fields.items():
            value = data[key]
            ok = isinstance(value, int | float) and not isinstance(value, bool) if kind is float else (
                isinstance(value, kind) and not isinstance(value, bool))
            if not ok:
                raise CalibrationError(f"{source}: field {key} must be a {kind.__name__}, got {value!r}")
        try:
            m = np.array(data["camera_T_marker"], dtype=np.float64)
        except (TypeError, ValueError):
            raise CalibrationError(f"{source}: camera_T_marker must be a 4x4 list of numbers") from None
        r = m[:3, :3] if m.shape == (4, 4) else None
        if r is None or not np.all(np.isfinite(m)) or not np.allclose(r.T @ r, np.eye(3), atol=1e-4) \
                or np.linalg.det(r) <= 0:
            raise CalibrationError(f"{source}: camera_T_marker must be a finite 4x4 rigid transform "
                                   f"(orthonormal rotation), got {data['camera_T_marker']!r}")
        try:
            pose = Pose.from_matrix(m)
        except InvalidInputError as exc:
            raise CalibrationError(f"{source}: camera_T_marker: {exc}") from None
        if data["size_m"] <= 0 or data["frames_used"] < 1:
            raise CalibrationError(f"{source}: size_m must be > 0 and frames_used >= 1")
        return Calibration(pose, float(data["reprojection_error_px"]), data["frames_used"], data["frames_rejected"],
                           data["marker_id"], data["dictionary"], float(data["size_m"]), data["created"])

    @staticmethod
    def load(path: str | Path) -> Calibration:
        """Read a calibration YAML file written by :meth:`save`.

        Raises:
            CalibrationError: The file is missing, unreadable or malformed (the message names it).
        """
        p = Path(path)
        try:
            text = p.read_text()
        except FileNotFoundError:
            raise CalibrationError(f"calibration file not found: {p}; run `camteleop calibrate --out {p}`") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise CalibrationError(f"cannot read calibration file {p}: {exc}") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise CalibrationError(f"calibration file {p} is not valid YAML: {exc}") from None
        return Calibration.from_dict(data, source=f"calibration file {p}")


@dataclass(frozen=True)
class CalibrationCheck:
    """A re-check of a calibration against a new image.

    Attributes:
        shift_m: How far the marker appears to have moved in the camera frame, metres.
        angle_deg: Rotation between the calibrated and the current marker orientation, degrees.
        moved: Whether either exceeds the configured threshold (re-calibrate).
        observation: The new detection.
    """

    shift_m: float
    angle_deg: float
    moved: bool
    observation: MarkerObservation


class ArucoCalibrator:
    """Finds the configured ArUco marker and estimates, averages and re-checks ``camera_T_marker``.

    Args:
        marker: Marker settings (dictionary, id, size, thresholds).
        intrinsics: Camera model of the images given to :meth:`detect` and :meth:`calibrate`.
    """

    def __init__(self, marker: MarkerConfig, intrinsics: Intrinsics) -> None:
        self.marker = marker
        self.intrinsics = intrinsics
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementMinAccuracy = 0.01
        params.cornerRefinementMaxIterations = 50
        self._detector = cv2.aruco.ArucoDetector(aruco_dictionary(marker.dictionary), params)
        self._corners_m = marker_corners_m(marker.size_m)
        self._cells = int(self._detector.getDictionary().markerSize) + 2 * int(params.markerBorderBits)

    def detect(self, color_rgb: NDArray[np.uint8]) -> MarkerObservation:
        """Find the configured marker in one RGB image and estimate its pose.

        Raises:
            MarkerNotFoundError: The configured id is not in the image (the message lists ids that were).
            CalibrationError: The id appears more than once, or no valid pose could be computed.
            InvalidInputError: The image is not HxWx3 uint8 of the intrinsics' size.
        """
        return self._detect(color_rgb, self.intrinsics)

    def _detect(self, color_rgb: NDArray[np.uint8], intrinsics: Intrinsics) -> MarkerObservation:
        gray = _check_image(color_rgb, intrinsics)
        corners, ids, _ = self._detector.detectMarkers(gray)
        m = self.marker
        seen = [] if ids is None else [int(i) for i in np.asarray(ids).reshape(-1)]
        if not seen:
            raise MarkerNotFoundError(
                f"no ArUco marker found in the image (looking for id {m.marker_id} of {m.dictionary}); check the "
                "lighting (no glare), that the whole marker with its white border is in view and at least ~40 px "
                "wide, and that it was printed from the configured dictionary (marker.dictionary)")
        hits = [i for i, marker_id in enumerate(seen) if marker_id == m.marker_id]
        if not hits:
            raise MarkerNotFoundError(
                f"marker id {m.marker_id} ({m.dictionary}) not found; the image shows id(s) {sorted(set(seen))}. "
                "Set marker.marker_id (or --marker-id) to the marker you use")
        if len(hits) > 1:
            raise CalibrationError(f"marker id {m.marker_id} appears {len(hits)} times in the image; "
                                   "keep exactly one copy of the calibration marker in view")
        corners_px = np.asarray(corners[hits[0]], dtype=np.float64).reshape(4, 2)
        refined = _refine_on_edges(gray, corners_px, self._cells, intrinsics)
        side_px = float(np.mean(np.linalg.norm(corners_px - np.roll(corners_px, -1, axis=0), axis=1)))
        if refined is not None and np.max(np.linalg.norm(refined - corners_px, axis=1)) <= max(
                1.5, 0.25 * side_px / self._cells):
            corners_px = refined
        else:
            log.debug("edge refinement of marker %d failed; keeping the detector's corners", m.marker_id)
        border_px = max(3.0, side_px / self._cells)  # a cut-off marker gives a wrong quad: keep its margin in view
        if np.any(corners_px < border_px) or np.any(corners_px > [intrinsics.width - 1 - border_px,
                                                                  intrinsics.height - 1 - border_px]):
            raise CalibrationError(f"marker id {m.marker_id} touches the image border; move it (with its white "
                                   "margin) fully into view")
        pose = self._solve_pose(corners_px, intrinsics)
        if pose is None:
            raise CalibrationError(f"marker id {m.marker_id} was found but its pose could not be computed; "
                                   "check the intrinsics and marker.size_m")
        camera_T_marker, error_px = pose
        return MarkerObservation(camera_T_marker, corners_px, error_px)

    def _solve_pose(self, corners_px: FloatArray, intrinsics: Intrinsics) -> tuple[Pose, float] | None:
        """Best of IPPE-square and SQPnP, each polished by Levenberg-Marquardt, by reprojection error.

        IPPE-square alone returns a wrong pose for an exactly fronto-parallel, centred square (degenerate
        homography), hence the second solver.
        """
        best: tuple[Pose, float] | None = None
        for flags in (cv2.SOLVEPNP_IPPE_SQUARE, cv2.SOLVEPNP_SQPNP):
            ok, rvec, tvec = cv2.solvePnP(self._corners_m, corners_px, intrinsics.K, intrinsics.dist_array,
                                          flags=flags)
            if not ok:
                continue
            rvec, tvec = cv2.solvePnPRefineLM(self._corners_m, corners_px, intrinsics.K, intrinsics.dist_array,
                                              rvec, tvec)
            if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))) or float(tvec[2, 0]) <= 0:
                continue
            pose = Pose.from_rvec_tvec(rvec, tvec)
            error_px = _rms_px(_project(self._corners_m, pose, intrinsics), corners_px)
            if best is None or error_px < best[1]:
                best = (pose, error_px)
        return best

    def calibrate(self, images: Iterable[NDArray[np.uint8]]) -> Calibration:
        """Detect the marker in each image and average the consistent poses.

        Frames without the marker, with a reprojection error above ``marker.max_reprojection_px``, or whose
        pose is further than ``marker.outlier_shift_m`` / ``marker.outlier_angle_deg`` from the consensus
        (median position, medoid rotation) are dropped; the rest give the mean translation and the chordal
        mean rotation.

        Raises:
            MarkerNotFoundError: No image shows the marker.
            CalibrationError: No usable frame remains (the message says why), or no images were given.
        """
        return self._aggregate([self._try_detect(img, self.intrinsics) for img in images])

    def calibrate_from_source(self, source: FrameReader, n_frames: int | None = None,
                              max_attempts: int | None = None) -> Calibration:
        """Read frames from a frame source and calibrate on them.

        Each frame is measured with the intrinsics it carries. A :class:`CameraTimeoutError` from
        ``read()`` counts as a missing frame, the end of a recording ends the reading (the frames read so
        far are used), other camera errors propagate.

        Args:
            source: Object with ``read() -> RGBDFrame``.
            n_frames: Frames to use; defaults to ``marker.frames``.
            max_attempts: Most ``read()`` calls; defaults to ``2 * n_frames + 5``.
        """
        from camteleop.cameras.base import EndOfStream  # here: the cameras package imports heavier modules

        n = self.marker.frames if n_frames is None else int(n_frames)
        if n < 1:
            raise CalibrationError(f"need at least one frame to calibrate, got n_frames={n}")
        attempts = 2 * n + 5 if max_attempts is None else max(1, int(max_attempts))
        results: list[MarkerObservation | str] = []
        timeouts = 0
        ended = False
        while len(results) < n and len(results) + timeouts < attempts:
            try:
                frame = source.read()
            except EndOfStream:
                ended = True
                log.info("calibration: the recording ended after %d frame(s)", len(results))
                break
            except CameraTimeoutError as exc:
                timeouts += 1
                log.warning("calibration: no frame from the camera (%s)", exc)
                continue
            results.append(self._try_detect(frame.color, frame.intrinsics))
        if not results:
            why = "the recording ended" if ended else "check that it is connected and streaming"
            raise CalibrationError(f"the camera delivered no frame ({timeouts} timeout(s) in "
                                   f"{timeouts + int(ended)} read(s)); {why}")
        return self._aggregate(results)

    def recheck(self, calibration: Calibration, color_rgb: NDArray[np.uint8]) -> CalibrationCheck:
        """Compare a calibration with the marker pose in a new image.

        Logs a warning when the camera (or the marker) moved beyond ``marker.moved_threshold_m`` or
        ``marker.moved_threshold_deg``.

        Raises:
            CalibrationError: The calibration is for a different marker, or the marker is not found.
        """
        m = self.marker
        if (calibration.marker_id, calibration.dictionary) != (m.marker_id, m.dictionary) or \
                not math.isclose(calibration.size_m, m.size_m, rel_tol=1e-6):
            raise CalibrationError(
                f"the calibration is for marker id {calibration.marker_id} ({calibration.dictionary}, "
                f"{calibration.size_m} m) but the configured marker is id {m.marker_id} ({m.dictionary}, "
                f"{m.size_m} m); re-calibrate or fix the marker settings")
        obs = self.detect(color_rgb)
        shift_m = float(np.linalg.norm(obs.camera_T_marker.translation - calibration.camera_T_marker.translation))
        angle_deg = math.degrees(rotation_angle_rad(calibration.camera_T_marker.rotation,
                                                    obs.camera_T_marker.rotation))
        moved = shift_m > m.moved_threshold_m or angle_deg > m.moved_threshold_deg
        if moved:
            log.warning("the camera or the marker moved since calibration (%s): shift %.3f m (limit %.3f), "
                        "rotation %.1f deg (limit %.1f); re-calibrate with `camteleop calibrate`",
                        calibration.created, shift_m, m.moved_threshold_m, angle_deg, m.moved_threshold_deg)
        return CalibrationCheck(shift_m, angle_deg, moved, obs)

    def _try_detect(self, color_rgb: NDArray[np.uint8], intrinsics: Intrinsics) -> MarkerObservation | str:
        """Detect, or return why the frame has no usable marker (bad input still raises)."""
        try:
            return self._detect(color_rgb, intrinsics)
        except MarkerNotFoundError as exc:
            return f"not found: {exc}"
        except CalibrationError as exc:
            return f"unusable: {exc}"

    def _aggregate(self, results: list[MarkerObservation | str]) -> Calibration:
        m = self.marker
        total = len(results)
        if total == 0:
            raise CalibrationError("no images given to calibrate on")
        found = [r for r in results if isinstance(r, MarkerObservation)]
        missing = [r for r in results if isinstance(r, str)]
        for i, r in enumerate(results):
            if isinstance(r, str):
                log.info("calibration frame %d dropped: %s", i, r)
        if not found:
            reason = missing[-1].split(": ", 1)[1]
            if all(r.startswith("not found") for r in missing):
                raise MarkerNotFoundError(f"in all {total} frame(s): {reason}")
            raise CalibrationError(f"no usable frame among {total}: {reason}")

        precise = [o for o in found if o.reprojection_error_px <= m.max_reprojection_px]
        if not precise:
            best = min(o.reprojection_error_px for o in found)
            raise CalibrationError(
                f"all {len(found)} frame(s) with the marker have a reprojection error above "
                f"marker.max_reprojection_px={m.max_reprojection_px} px (best {best:.2f} px); check the "
                "intrinsics (distortion), focus and motion blur, or that the marker is printed flat")

        translations = np.array([o.camera_T_marker.translation for o in precise])
        rotations = np.array([o.camera_T_marker.rotation for o in precise])
        angles = np.array([[rotation_angle_rad(a, b) for b in rotations] for a in rotations])
        rotation_ref = rotations[int(np.argmin(np.median(angles, axis=1)))]  # medoid: robust to < half outliers
        shift = np.linalg.norm(translations - np.median(translations, axis=0), axis=1)
        turn_deg = np.degrees([rotation_angle_rad(rotation_ref, r) for r in rotations])
        keep = (shift <= m.outlier_shift_m) & (turn_deg <= m.outlier_angle_deg)
        if not np.any(keep):
            raise CalibrationError(
                f"the {len(precise)} usable frame(s) disagree (no pose within {m.outlier_shift_m} m / "
                f"{m.outlier_angle_deg} deg of the consensus); keep the camera and the marker still while calibrating")
        used = [o for o, k in zip(precise, keep, strict=True) if k]
        n_outliers = len(precise) - len(used)
        log.info("calibration: %d of %d frame(s) used (%d without the marker, %d above %.2f px, %d pose outliers)",
                 len(used), total, len(missing), len(found) - len(precise), m.max_reprojection_px, n_outliers)
        camera_T_marker = Pose(mean_rotation([o.camera_T_marker.rotation for o in used]),
                               np.mean([o.camera_T_marker.translation for o in used], axis=0))
        return Calibration(camera_T_marker=camera_T_marker,
                           reprojection_error_px=float(np.mean([o.reprojection_error_px for o in used])),
                           frames_used=len(used), frames_rejected=total - len(used), marker_id=m.marker_id,
                           dictionary=m.dictionary, size_m=m.size_m,
                           created=datetime.now(UTC).isoformat(timespec="seconds"))


__all__ = [
    "ArucoCalibrator",
    "Calibration",
    "CalibrationCheck",
    "FrameReader",
    "MarkerObservation",
    "aruco_dictionary",
    "marker_corners_m",
    "render_marker",
]
