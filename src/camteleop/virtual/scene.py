"""The virtual operator's room, rendered by MuJoCo: an ArUco marker board and the operator's arm and hand.

The MuJoCo world frame *is* the camera's optical frame (x right, y down, z forward), so poses given in the
camera frame place geometry directly. The marker board is a textured mesh whose texture is generated with
OpenCV, so calibration runs on it for real. The arm (shoulder -> elbow -> wrist) and the 20 hand bones are
capsules moved every frame; the depth at the wrist therefore comes from the rendered depth image, to which a
D435-like noise model is applied (standard deviation growing with the square of the distance, whole
millimetres, random holes).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from camteleop.errors import InvalidInputError
from camteleop.geometry import FloatArray, Pose, quat_wxyz_from_xyzw, quat_xyzw_from_matrix, rotation_from_rotvec
from camteleop.mjrender import OffscreenRenderer, import_mujoco
from camteleop.types import Intrinsics

# D435: depth RMS error ~ z^2 * subpixel / (focal_px * baseline_m) with a 50 mm baseline.
_D435_BASELINE_M = 0.050
_D435_FOCAL_PX = 382.0
WRIST_RADIUS_M = 0.025  # half an adult wrist's thickness; matches tracking.wrist_surface_offset_m
UPPER_ARM_M = 0.30
FOREARM_M = 0.27
HAND_BONES = ((0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (9, 10), (10, 11), (11, 12),
              (13, 14), (14, 15), (15, 16), (0, 17), (17, 18), (18, 19), (19, 20), (5, 9), (9, 13), (13, 17),
              (0, 9), (0, 13))
_BONE_RADIUS_M = 0.009
_MARGIN = 0.25  # white quiet zone around the marker, as a fraction of its side


@dataclass(frozen=True)
class SceneConfig:
    """Geometry and sensor model of the operator view.

    Attributes:
        intrinsics: Camera model (default: a D435 colour stream at 640x480).
        camera_T_marker: Pose of the marker board in the camera frame.
        p_shoulder_marker: The operator's shoulder, marker frame, metres.
        wall_depth_m: Distance of the back wall from the camera.
        depth_subpixel: Stereo matching sub-pixel accuracy (0.08 typical); 0 disables depth noise.
        hole_fraction: Fraction of depth pixels randomly missing.
        marker_id: ArUco id drawn on the board.
        marker_size_m: Marker side (the black square), metres.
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

    def __post_init__(self) -> None:
        k = self.intrinsics
        centred = abs(k.cx - (k.width - 1) / 2) <= 0.5 and abs(k.cy - (k.height - 1) / 2) <= 0.5
        if abs(k.fx - k.fy) > 1e-6 * k.fx or not centred:
            raise InvalidInputError("the rendered camera needs square pixels and a centred principal point")
        if not (0.0 <= self.hole_fraction < 1.0 and self.depth_subpixel >= 0.0):
            raise InvalidInputError("hole_fraction must be in [0, 1) and depth_subpixel >= 0")


def _marker_png(cfg: SceneConfig) -> bytes:
    aruco = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, cfg.dictionary))
    side = 512
    margin = round(_MARGIN * side)
    tex = np.full((side + 2 * margin, side + 2 * margin), 255, np.uint8)
    tex[margin:margin + side, margin:margin + side] = cv2.aruco.generateImageMarker(aruco, cfg.marker_id, side)
    ok, png = cv2.imencode(".png", cv2.cvtColor(tex, cv2.COLOR_GRAY2BGR))
    if not ok:
        raise InvalidInputError("could not encode the marker texture")
    return bytes(png.tobytes())


def _board_mesh(cfg: SceneConfig) -> str:
    half = cfg.marker_size_m * (0.5 + _MARGIN)
    corners = np.array([[-half, half], [half, half], [half, -half], [-half, -half]])  # marker frame, y up
    front = np.column_stack([corners, np.zeros(4)])
    back = np.column_stack([corners, np.full(4, -0.01)])
    verts = cfg.camera_T_marker.apply(np.vstack([front, back]))
    # Texture row 0 is the marker's top (+y); MuJoCo's v runs from the image's first row.
    uv = np.column_stack([(corners[:, 0] + half) / (2 * half), (half - corners[:, 1]) / (2 * half)])
    uv = np.vstack([uv, uv])
    faces = [0, 2, 1, 0, 3, 2, 4, 5, 6, 4, 6, 7, 0, 1, 5, 0, 5, 4, 1, 2, 6, 1, 6, 5, 2, 3, 7, 2, 7, 6, 3, 0, 4, 3, 4, 7]
    fmt = " ".join
    return (f'<mesh name="board" vertex="{fmt(f"{v:.6f}" for v in verts.ravel())}" '
            f'texcoord="{fmt(f"{v:.6f}" for v in uv.ravel())}" face="{fmt(str(f) for f in faces)}"/>')


def _scene_xml(cfg: SceneConfig, n_segments: int) -> str:
    k = cfg.intrinsics
    fovy = float(np.degrees(2 * np.arctan((k.height / 2) / k.fy)))
    segments = "\n".join(
        f'<body name="seg{i}" mocap="true"><geom name="seg{i}" type="capsule" size="0.01 0.01" '
        f'material="skin" contype="0" conaffinity="0"/></body>' for i in range(n_segments))
    p_shoulder = cfg.camera_T_marker.apply(np.array(cfg.p_shoulder_marker))
    # The operator faces the camera, so the body lies on the image's right of their right shoulder.
    torso = p_shoulder + np.array([0.19, 0.24, 0.06])
    head = p_shoulder + np.array([0.19, -0.16, 0.04])
    w = cfg.wall_depth_m
    return f"""<mujoco model="operator_room">
  <visual><global offwidth="{k.width}" offheight="{k.height}"/><quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.55 0.55 0.55"/><map znear="0.005" zfar="3"/></visual>
  <asset>
    <texture name="marker" type="2d" file="marker.png"/>
    <material name="marker" texture="marker" emission="0.15"/>
    <material name="skin" rgba="0.80 0.62 0.50 1"/>
    <material name="wall" rgba="0.45 0.50 0.58 1"/>
    <material name="shirt" rgba="0.20 0.32 0.45 1"/>
    {_board_mesh(cfg)}
  </asset>
  <worldbody>
    <camera name="operator_cam" pos="0 0 0" xyaxes="1 0 0 0 -1 0" fovy="{fovy:.6f}"/>
    <light pos="0 -1.5 0.5" dir="0 1 1" diffuse="0.4 0.4 0.4" castshadow="false"/>
    <geom name="wall" type="box" pos="0 0 {w + 0.05:.3f}" size="3 3 0.05" material="wall"/>
    <geom name="floor" type="box" pos="0 1.3 {w / 2:.3f}" size="3 0.02 {w / 2 + 0.1:.3f}" rgba="0.35 0.33 0.30 1"/>
    <geom name="board" type="mesh" mesh="board" material="marker"/>
    <geom name="torso" type="box" pos="{torso[0]:.3f} {torso[1]:.3f} {torso[2]:.3f}" size="0.18 0.27 0.10"
          material="shirt"/>
    <geom name="head" type="sphere" pos="{head[0]:.3f} {head[1]:.3f} {head[2]:.3f}" size="0.10" material="skin"/>
    {segments}
  </worldbody>
</mujoco>"""


def _segment_pose(pa: FloatArray, pb: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """Mocap pose (position, quaternion w x y z) and half-length of a capsule from pa to pb."""
    d = pb - pa
    length = float(np.linalg.norm(d))
    z = d / length if length > 1e-9 else np.array([0.0, 0.0, 1.0])
    axis = np.cross([0.0, 0.0, 1.0], z)
    s = float(np.linalg.norm(axis))
    angle = float(np.arctan2(s, z[2]))
    r = rotation_from_rotvec(axis / s * angle) if s > 1e-9 else (np.eye(3) if z[2] > 0 else np.diag([1.0, -1.0, -1.0]))
    return 0.5 * (pa + pb), quat_wxyz_from_xyzw(quat_xyzw_from_matrix(r)), max(length / 2, 1e-4)


def elbow_position(p_shoulder: FloatArray, p_wrist: FloatArray, pole: FloatArray) -> FloatArray:
    """The elbow of a two-link arm (upper arm, forearm), bent towards ``pole``; stretched when out of reach."""
    d = p_wrist - p_shoulder
    dist = float(np.clip(np.linalg.norm(d), 1e-6, UPPER_ARM_M + FOREARM_M - 1e-6))
    u = d / np.linalg.norm(d)
    # Distance along the shoulder->wrist line to the elbow's foot, and the elbow's offset from the line.
    a = (UPPER_ARM_M**2 - FOREARM_M**2 + dist**2) / (2 * dist)
    h = float(np.sqrt(max(UPPER_ARM_M**2 - a * a, 0.0)))
    side = pole - (pole @ u) * u
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-9 else np.array([0.0, 1.0, 0.0])
    return p_shoulder + a * u + h * side


class SceneRenderer:
    """Renders colour and depth of the operator view for a wrist position and a set of hand points."""

    def __init__(self, config: SceneConfig, seed: int = 0) -> None:
        mujoco = import_mujoco()
        self.config = config
        self._rng = np.random.default_rng(seed)
        self._n_segments = 2 + len(HAND_BONES)
        self._model = mujoco.MjModel.from_xml_string(_scene_xml(config, self._n_segments),
                                                     {"marker.png": _marker_png(config)})
        self._data = mujoco.MjData(self._model)
        self._mj_kinematics = mujoco.mj_kinematics
        self._mj_camlight = mujoco.mj_camlight
        names = [f"seg{i}" for i in range(self._n_segments)]
        self._seg_geom = [mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names]
        self._seg_mocap = [self._model.body_mocapid[mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_BODY, n)]
                           for n in names]
        k = config.intrinsics
        self._renderer = OffscreenRenderer(self._model, k.height, k.width)
        self.p_shoulder_camera = config.camera_T_marker.apply(np.array(config.p_shoulder_marker))
        # The elbow hangs down (marker -y) and out to the side.
        self._pole_camera = config.camera_T_marker.rotation @ np.array([0.5, -1.0, 0.0])

    def render(self, p_wrist_camera: FloatArray, p_hand_camera: FloatArray | None) -> tuple[np.ndarray, np.ndarray]:
        """Render one frame.

        Args:
            p_wrist_camera: The wrist, camera frame, metres.
            p_hand_camera: The 21 hand landmarks, camera frame (21 x 3), or None when the hand is hidden.

        Returns:
            (color uint8 HxWx3 RGB, depth_m float32 HxW with NaN holes).
        """
        elbow = elbow_position(self.p_shoulder_camera, p_wrist_camera, self._pole_camera)
        segments: list[tuple[FloatArray, FloatArray, float]] = [
            (self.p_shoulder_camera, elbow, 0.045), (elbow, p_wrist_camera, WRIST_RADIUS_M)]
        if p_hand_camera is not None:
            segments += [(p_hand_camera[i], p_hand_camera[j], _BONE_RADIUS_M) for i, j in HAND_BONES]
        m, d = self._model, self._data
        for i, (geom, mocap) in enumerate(zip(self._seg_geom, self._seg_mocap, strict=True)):
            if i < len(segments):
                pa, pb, radius = segments[i]
                pos, quat, half = _segment_pose(pa, pb)
                m.geom_size[geom, :2] = (radius, half)
            else:
                pos, quat = np.array([0.0, 0.0, -10.0]), np.array([1.0, 0.0, 0.0, 0.0])  # behind the camera
            d.mocap_pos[mocap] = pos
            d.mocap_quat[mocap] = quat
        self._mj_kinematics(m, d)
        self._mj_camlight(m, d)
        color, depth = self._renderer.render(d, "operator_cam", depth=True)
        assert depth is not None
        return color, self._sensor_depth(depth)

    def close(self) -> None:
        """Free the renderer."""
        self._renderer.close()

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
