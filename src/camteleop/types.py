"""Frozen dataclasses passed between pipeline stages (DESIGN.md section 2).

Arrays inside them are made read-only at construction so a stage cannot change what another stage sees.
Frames and units are in the names: ``p_camera`` is a point in the camera's optical frame, in metres.
"""

from __future__ import annotations

import enum
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from camteleop.errors import InvalidInputError
from camteleop.geometry import FloatArray, Pose

NUM_HAND_LANDMARKS = 21
DIGIT_NAMES = ("thumb", "index", "middle", "ring", "pinky")


def _frozen_array(value: Any, dtype: Any, name: str) -> NDArray[Any]:
    arr = np.array(value, dtype=dtype, copy=True)
    arr.setflags(write=False)
    return arr


def check_rgb_image(color_rgb: Any, name: str = "color_rgb") -> NDArray[np.uint8]:
    """Return the image as a C-contiguous H x W x 3 uint8 array, or raise InvalidInputError."""
    if not isinstance(color_rgb, np.ndarray):
        raise InvalidInputError(f"{name} must be a numpy array (H x W x 3 uint8 RGB), got {type(color_rgb).__name__}")
    if color_rgb.ndim != 3 or color_rgb.shape[2] != 3 or color_rgb.dtype != np.uint8:
        raise InvalidInputError(f"{name} must be H x W x 3 uint8 RGB, got shape {color_rgb.shape} "
                                f"dtype {color_rgb.dtype}; convert BGR/gray/float images first")
    if color_rgb.shape[0] == 0 or color_rgb.shape[1] == 0:
        raise InvalidInputError(f"{name} is empty (shape {color_rgb.shape})")
    return np.ascontiguousarray(color_rgb)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera model of the color image (depth is aligned to it).

    Attributes:
        width: Image width in pixels.
        height: Image height in pixels.
        fx: Focal length along x, pixels.
        fy: Focal length along y, pixels.
        cx: Principal point x, pixels.
        cy: Principal point y, pixels.
        dist: OpenCV distortion coefficients (k1, k2, p1, p2, k3).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise InvalidInputError(f"intrinsics width/height must be positive, got {self.width}x{self.height}")
        values = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        for name, value in values.items():
            if not np.isfinite(value):
                raise InvalidInputError(f"intrinsics {name} must be finite, got {value}")
        if self.fx <= 0 or self.fy <= 0:
            raise InvalidInputError(f"intrinsics fx, fy must be positive, got fx={self.fx} fy={self.fy}")
        dist = tuple(float(d) for d in self.dist)
        if len(dist) not in (4, 5, 8, 12, 14) or not all(np.isfinite(dist)):
            raise InvalidInputError(f"intrinsics dist must be 4, 5, 8, 12 or 14 finite numbers, got {self.dist}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "dist", dist)

    @property
    def K(self) -> FloatArray:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_array(self) -> FloatArray:
        """Distortion coefficients as a float array (OpenCV order)."""
        return np.asarray(self.dist, dtype=np.float64)

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square-pixel intrinsics from a horizontal field of view, principal point at the centre."""
        fx = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
        return Intrinsics(width, height, fx, fx, (width - 1) / 2.0, (height - 1) / 2.0)

    def deproject(self, u_px: float, v_px: float, depth_m: float) -> FloatArray:
        """Back-project a pixel with its depth (metres along the optical axis) to ``p_camera``.

        Distortion is ignored: depth is aligned to a rectified color stream (as RealSense delivers it).
        """
        return np.array([(u_px - self.cx) / self.fx * depth_m, (v_px - self.cy) / self.fy * depth_m, depth_m])

    def project(self, p_camera: Any) -> FloatArray:
        """Project camera-frame point(s) (3,) or (N, 3) to pixels (2,) or (N, 2), no distortion."""
        p = np.asarray(p_camera, dtype=np.float64)
        uv = np.stack([self.fx * p[..., 0] / p[..., 2] + self.cx, self.fy * p[..., 1] / p[..., 2] + self.cy], -1)
        return uv

    def to_dict(self) -> dict[str, Any]:
        """The intrinsics JSON form: ``{"width","height","fx","fy","cx","cy","dist"}``."""
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "dist": list(self.dist)}

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str = "intrinsics") -> Intrinsics:
        """Parse the intrinsics JSON form, with errors naming the missing or bad field."""
        required = ("width", "height", "fx", "fy", "cx", "cy")
        missing = [k for k in required if k not in data]
        if missing:
            raise InvalidInputError(f"{source}: missing field(s) {missing}; required: {list(required)} (+ dist)")
        try:
            return Intrinsics(int(data["width"]), int(data["height"]), float(data["fx"]), float(data["fy"]),
                              float(data["cx"]), float(data["cy"]),
                              tuple(float(d) for d in data.get("dist", (0.0,) * 5)))
        except (TypeError, ValueError) as exc:
            if isinstance(exc, InvalidInputError):
                raise InvalidInputError(f"{source}: {exc}") from None
            raise InvalidInputError(f"{source}: fields must be numbers ({exc})") from None

    @staticmethod
    def load(path: str | Path) -> Intrinsics:
        """Load an intrinsics JSON file."""
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise InvalidInputError(f"intrinsics file not found: {p}") from None
        except json.JSONDecodeError as exc:
            raise InvalidInputError(f"intrinsics file {p} is not valid JSON: {exc}") from None
        if not isinstance(data, dict):
            raise InvalidInputError(f"intrinsics file {p} must hold a JSON object")
        return Intrinsics.from_dict(data, source=str(p))

    def save(self, path: str | Path) -> None:
        """Write the intrinsics JSON file."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


@dataclass(frozen=True, eq=False)
class RGBDFrame:
    """One camera frame: color and (optionally) depth aligned to it.

    Attributes:
        color: H x W x 3 uint8, RGB order.
        depth_m: H x W float32 metres, NaN where the sensor has no data; None for color-only sources.
        intrinsics: The color camera model (depth shares it).
        t_s: Capture time in seconds (source clock, monotonic within a source).
        seq: Frame sequence number from the source.
    """

    color: NDArray[np.uint8]
    depth_m: NDArray[np.float32] | None
    intrinsics: Intrinsics
    t_s: float
    seq: int

    def __post_init__(self) -> None:
        color = np.asarray(self.color)
        if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
            raise InvalidInputError(
                f"RGBDFrame.color must be HxWx3 uint8 RGB, got shape {color.shape} dtype {color.dtype}")
        h, w = color.shape[:2]
        if (w, h) != (self.intrinsics.width, self.intrinsics.height):
            raise InvalidInputError(f"RGBDFrame.color is {w}x{h} but the intrinsics are "
                                    f"{self.intrinsics.width}x{self.intrinsics.height}")
        if not np.isfinite(self.t_s):
            raise InvalidInputError(f"RGBDFrame.t_s must be finite, got {self.t_s}")
        object.__setattr__(self, "color", _frozen_array(color, np.uint8, "color"))
        if self.depth_m is not None:
            depth = np.asarray(self.depth_m)
            if depth.shape != (h, w):
                raise InvalidInputError(f"RGBDFrame.depth_m must be {h}x{w} like the color image, "
                                        f"got shape {depth.shape}")
            depth = depth.astype(np.float32, copy=True)
            # Zero, negative and infinite readings are the sensor's "no data": store them as NaN.
            depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
            depth.setflags(write=False)
            object.__setattr__(self, "depth_m", depth)

    @property
    def has_depth(self) -> bool:
        """Whether a depth image is present."""
        return self.depth_m is not None


class Gesture(enum.StrEnum):
    """Hand gestures recognised by the classifier. ``NONE`` means no hand, never a command."""

    OPEN_PALM = "open_palm"
    FIST = "fist"
    ONE = "one"
    TWO = "two"
    UNKNOWN = "unknown"
    NONE = "none"


@dataclass(frozen=True, eq=False)
class HandLandmarks:
    """The 21 MediaPipe hand landmarks of one hand.

    Attributes:
        image_xyz: 21 x 3: x, y normalised to [0, 1] by image width/height, z relative depth (MediaPipe).
        world_m: 21 x 3 metric landmarks (metres, origin near the hand's centre), or None.
        handedness: The operator's anatomical hand, "Right" or "Left" (already corrected for MediaPipe's
            selfie-view convention and for mirrored sources), or None if unknown.
        score: Handedness/detection score in [0, 1].
        image_size: (width, height) in pixels of the image the landmarks came from, or None.
    """

    image_xyz: NDArray[np.float64]
    world_m: NDArray[np.float64] | None = None
    handedness: str | None = None
    score: float = 1.0
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        img = np.asarray(self.image_xyz, dtype=np.float64)
        if img.shape == (NUM_HAND_LANDMARKS, 2):
            img = np.concatenate([img, np.zeros((NUM_HAND_LANDMARKS, 1))], axis=1)
        if img.shape != (NUM_HAND_LANDMARKS, 3) or not np.all(np.isfinite(img)):
            raise InvalidInputError(f"hand landmarks must be 21 finite [x, y, z] points, got shape {img.shape}")
        object.__setattr__(self, "image_xyz", _frozen_array(img, np.float64, "image_xyz"))
        if self.world_m is not None:
            world = np.asarray(self.world_m, dtype=np.float64)
            if world.shape != (NUM_HAND_LANDMARKS, 3) or not np.all(np.isfinite(world)):
                raise InvalidInputError(f"world landmarks must be 21 finite [x, y, z] points, "
                                        f"got shape {world.shape}")
            object.__setattr__(self, "world_m", _frozen_array(world, np.float64, "world_m"))
        if self.handedness is not None and self.handedness not in ("Left", "Right"):
            raise InvalidInputError(f"handedness must be 'Left', 'Right' or None, got {self.handedness!r}")

    def pixels(self) -> NDArray[np.float64]:
        """Landmarks in pixels (21 x 2); needs ``image_size``."""
        if self.image_size is None:
            raise InvalidInputError("HandLandmarks.image_size is unknown; cannot convert to pixels")
        w, h = self.image_size
        return self.image_xyz[:, :2] * np.array([w, h], dtype=np.float64)


@dataclass(frozen=True)
class WristMeasurement:
    """The wrist as seen in one frame, before filtering.

    Attributes:
        t_s: Frame time, seconds.
        uv_px: Wrist pixel (u, v) in the color image.
        visibility: Tracker confidence that the wrist is visible, [0, 1].
        source: "pose" (MediaPipe Pose wrist) or "hand" (hand landmark 0).
        depth_m: Robust depth at the pixel, metres, or None if no valid depth there.
        p_camera: Back-projected wrist point in the camera frame (metres), or None without depth.
        hidden_by_hand: The hand hid the wrist from the camera; ``p_camera`` comes from the knuckles' depth.
    """

    t_s: float
    uv_px: tuple[float, float]
    visibility: float
    source: str
    depth_m: float | None = None
    p_camera: tuple[float, float, float] | None = None
    hidden_by_hand: bool = False


@dataclass(frozen=True)
class GestureEstimate:
    """The classifier's reading of one hand.

    Attributes:
        gesture: The recognised gesture (``Gesture.NONE`` when there is no hand).
        digits: Extension of (thumb, index, middle, ring, pinky); True = extended.
        count: Number of extended digits, thumb included.
        confidence: Confidence in [0, 1] of the gesture label.
    """

    gesture: Gesture
    digits: tuple[bool, bool, bool, bool, bool] = (False, False, False, False, False)
    count: int = 0
    confidence: float = 0.0

    @staticmethod
    def none() -> GestureEstimate:
        """The estimate for 'no hand'."""
        return GestureEstimate(Gesture.NONE, (False, False, False, False, False), 0, 1.0)


@dataclass(frozen=True)
class HandOrientation:
    """Orientation of the palm.

    Attributes:
        normal_camera: Unit palm normal in the camera frame.
        roll_rad: The paper's roll angle phi = atan2(n_y, n_x), radians.
        roll_quat_xyzw: The paper's roll quaternion (-sin(phi/2), 0, 0, cos(phi/2)), order (x, y, z, w).
        camera_R_palm: Full palm rotation (x: wrist->middle MCP, z: palm normal) in the camera frame.
        well_conditioned: False when the palm faces the camera and the roll is ill-defined.
    """

    normal_camera: tuple[float, float, float]
    roll_rad: float
    roll_quat_xyzw: tuple[float, float, float, float]
    camera_R_palm: tuple[tuple[float, float, float], ...]
    well_conditioned: bool


@dataclass(frozen=True)
class ObservationFlags:
    """Why parts of an observation are missing; all True means everything is valid."""

    frame_ok: bool = True
    calibrated: bool = True
    wrist_detected: bool = False
    depth_valid: bool = False
    wrist_accepted: bool = False
    track_lost: bool = True
    hand_detected: bool = False
    roll_valid: bool = False


@dataclass(frozen=True)
class OperatorObservation:
    """Everything the controller needs from one camera frame.

    Attributes:
        t_s: Frame time, seconds.
        seq: Frame sequence number.
        p_wrist_camera: Filtered wrist in the camera frame (metres), or None.
        p_wrist_marker: Filtered wrist in the marker frame (metres), or None (lost, no depth, uncalibrated).
        roll_quat_xyzw: Roll quaternion (x, y, z, w) held from the last well-conditioned estimate, or None.
        orientation: This frame's hand orientation, or None.
        gesture: Debounced gesture; ``Gesture.NONE`` when no hand.
        finger_count: Debounced finger count (thumb included); 0 without a hand.
        raw_gesture: This frame's classifier output (before debouncing).
        flags: Validity of each part.
        stage_ms: Wall time per stage for this frame, milliseconds.
    """

    t_s: float
    seq: int
    p_wrist_camera: tuple[float, float, float] | None
    p_wrist_marker: tuple[float, float, float] | None
    roll_quat_xyzw: tuple[float, float, float, float] | None
    orientation: HandOrientation | None
    gesture: Gesture
    finger_count: int
    raw_gesture: GestureEstimate
    flags: ObservationFlags
    wrist: WristMeasurement | None = None
    hand: HandLandmarks | None = None
    stage_ms: Mapping[str, float] = field(default_factory=dict)


class ControlMode(enum.StrEnum):
    """The shared controller's mode."""

    SELECT = "select"  # waiting for the operator to choose a mode (one finger: manual, two: semi-autonomous)
    MANUAL = "manual"  # the hand follows the wrist; fist closes, open palm opens the gripper
    SEMI = "semi"  # the hand follows the wrist; a fist over an object starts the autonomous grasp
    AUTO = "auto"  # the grasp routine has control (the operator can abort)


class CommandSource(enum.StrEnum):
    """Who produced an arm command."""

    MANUAL = "manual"
    ASSIST = "assist"  # manual target pulled towards an object by the potential field
    AUTO = "auto"  # the autonomous grasp routine
    HOLD = "hold"  # nothing to do: hold the arm and keep the gripper


@dataclass(frozen=True)
class ArmCommand:
    """What the controller wants; the safety layer turns it into a :class:`~camteleop.robots.base.SafeCommand`.

    Attributes:
        t_s: Time of the observation it was computed from, seconds (the safety layer's staleness check).
        body_T_hand_target: Target of the Spot ``hand`` frame in the ``body`` frame; None = hold the arm.
        gripper_open_fraction: Target jaw opening in [0, 1] (0 closed, 1 open); None = keep the gripper as is.
        source: Who produced it.
        mode: The controller's mode when it was produced.
        track_orientation: "position" (orientation free), "position_roll" (roll about the hand's x axis
            from the target, as the paper), or "full" (the whole target orientation).
        planned: Ask for a planned, collision-free joint-space move (large displacements: grasp routine,
            re-engagement) instead of a differential-IK step.
        reason: Free text for the log and the report.
    """

    t_s: float
    body_T_hand_target: Pose | None
    gripper_open_fraction: float | None
    source: CommandSource
    mode: ControlMode
    track_orientation: str = "position_roll"
    planned: bool = False
    reason: str = ""

    def __post_init__(self) -> None:
        if not np.isfinite(self.t_s):
            raise InvalidInputError(f"ArmCommand.t_s must be finite, got {self.t_s}")
        f = self.gripper_open_fraction
        if f is not None and not (np.isfinite(f) and 0.0 <= f <= 1.0):
            raise InvalidInputError(f"ArmCommand.gripper_open_fraction must be in [0, 1] or None, got {f}")
        if self.track_orientation not in ("position", "position_roll", "full"):
            raise InvalidInputError(f"ArmCommand.track_orientation must be 'position', 'position_roll' or 'full', "
                                    f"got {self.track_orientation!r}")

    @staticmethod
    def hold(t_s: float, mode: ControlMode, reason: str) -> ArmCommand:
        """Hold the arm and keep the gripper."""
        return ArmCommand(t_s, None, None, CommandSource.HOLD, mode, reason=reason)


__all__ = [
    "DIGIT_NAMES",
    "NUM_HAND_LANDMARKS",
    "ArmCommand",
    "CommandSource",
    "ControlMode",
    "Gesture",
    "GestureEstimate",
    "HandLandmarks",
    "HandOrientation",
    "Intrinsics",
    "ObservationFlags",
    "OperatorObservation",
    "Pose",
    "RGBDFrame",
    "WristMeasurement",
    "check_rgb_image",
]
