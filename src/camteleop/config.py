"""One configuration tree for the whole system, loadable from YAML or TOML and overridable from the CLI.

Each section is a frozen dataclass. Constraints live in the field metadata (``choices``, ``min``, ``max``)
and are checked at construction, so a bad value fails at load time with the dotted field name, the bad
value and what is allowed::

    cfg = load_config("my.yaml", overrides=["tracking.ema_alpha=0.3"])
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

from camteleop.errors import ConfigError

T = TypeVar("T")


def _opt(default: Any, *, choices: Sequence[Any] | None = None, min: float | None = None,
         max: float | None = None, doc: str = "") -> Any:
    meta: dict[str, Any] = {"doc": doc}
    if choices is not None:
        meta["choices"] = tuple(choices)
    if min is not None:
        meta["min"] = min
    if max is not None:
        meta["max"] = max
    return field(default=default, metadata=meta)


class _Section:
    """Base of every config section: type and constraint checks at construction."""

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            value = _coerce(value, hints[f.name], f.name)
            object.__setattr__(self, f.name, value)
            _check_constraints(f, value, f.name)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, name: str) -> Any:
    """Check ``value`` against the annotation ``tp``; convert lossless cases (int -> float, list -> tuple)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, name)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{name}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{name}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{name}: expected {len(args)} values, got {len(value)}: {value!r}")
        return tuple(_coerce(v, a, f"{name}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if isinstance(value, Mapping):
            return _build(tp, value, name)
        raise ConfigError(f"{name}: expected a section (mapping), got {value!r}")
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{name}: expected true or false, got {value!r}")
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{name}: expected a number, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{name}: expected an integer, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{name}: expected a string, got {value!r}")
    if isinstance(value, tp):
        return value
    raise ConfigError(f"{name}: expected {_type_name(tp)}, got {value!r}")


def _check_constraints(f: dataclasses.Field[Any], value: Any, name: str) -> None:
    meta = f.metadata
    if value is None:
        return
    if "choices" in meta and value not in meta["choices"]:
        allowed = ", ".join(repr(c) for c in meta["choices"])
        raise ConfigError(f"{name}: {value!r} is not allowed; choose one of {allowed}")
    if "min" in meta and value < meta["min"]:
        raise ConfigError(f"{name}: {value!r} is below the minimum {meta['min']}")
    if "max" in meta and value > meta["max"]:
        raise ConfigError(f"{name}: {value!r} is above the maximum {meta['max']}")


def _build(cls: type[T], data: Mapping[str, Any], prefix: str) -> T:
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        where = prefix or "config"
        raise ConfigError(f"{where}: unknown field(s) {unknown}; allowed: {sorted(names)}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for key, value in data.items():
        full = f"{prefix}.{key}" if prefix else key
        kwargs[key] = _coerce(value, hints[key], full)
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        msg = str(exc)
        raise ConfigError(f"{prefix}.{msg}" if prefix else msg) from None


@dataclass(frozen=True)
class CameraConfig(_Section):
    """Where frames come from."""

    source: str = _opt("synthetic", choices=("synthetic", "recorded", "realsense", "webcam"),
                       doc="frame source kind")
    path: str | None = _opt(None, doc="recording folder/video for 'recorded', .db3/.bag file for 'realsense' "
                                      "playback, video device/file/URL for 'webcam' (instead of device)")
    intrinsics_file: str | None = _opt(None, doc="intrinsics JSON for recorded/webcam sources")
    width: int = _opt(640, min=16, max=4096)
    height: int = _opt(480, min=16, max=4096)
    fps: int = _opt(30, min=1, max=300)
    device: int = _opt(0, min=0, doc="webcam index")
    serial: str | None = _opt(None, doc="RealSense serial number (None: first device)")
    realtime: bool = _opt(True, doc="play recordings at their recorded rate (False: as fast as possible)")
    loop: bool = _opt(False, doc="restart recordings at the end")
    timeout_s: float = _opt(1.0, min=0.01, max=60.0, doc="no frame for this long -> CameraTimeoutError")
    depth_scale_m: float = _opt(0.001, min=1e-6, max=1.0, doc="metres per unit of 16-bit depth PNGs")


@dataclass(frozen=True)
class MarkerConfig(_Section):
    """The ArUco marker that defines the operator frame."""

    dictionary: str = _opt("DICT_4X4_50", choices=(
        "DICT_4X4_50", "DICT_4X4_100", "DICT_4X4_250", "DICT_4X4_1000", "DICT_5X5_50", "DICT_5X5_100",
        "DICT_5X5_250", "DICT_5X5_1000", "DICT_6X6_50", "DICT_6X6_100", "DICT_6X6_250", "DICT_6X6_1000",
        "DICT_7X7_50", "DICT_7X7_100", "DICT_7X7_250", "DICT_7X7_1000", "DICT_ARUCO_ORIGINAL"))
    marker_id: int = _opt(0, min=0, max=1023)
    size_m: float = _opt(0.20, min=0.005, max=5.0, doc="marker side length, metres")
    frames: int = _opt(10, min=1, max=1000, doc="frames averaged for a calibration")
    max_reprojection_px: float = _opt(2.0, min=0.01, max=50.0, doc="per-frame outlier threshold")
    outlier_shift_m: float = _opt(0.03, min=0.0001, max=1.0, doc="drop frames this far from the median position")
    outlier_angle_deg: float = _opt(5.0, min=0.01, max=90.0, doc="drop frames rotated this far from the consensus")
    moved_threshold_m: float = _opt(0.02, min=0.0001, max=1.0, doc="re-check: warn above this shift")
    moved_threshold_deg: float = _opt(2.0, min=0.01, max=90.0, doc="re-check: warn above this rotation")
    calibration_file: str | None = _opt(None, doc="load camera_T_marker from this file instead")


@dataclass(frozen=True)
class TrackingConfig(_Section):
    """Wrist and hand tracking."""

    wrist_source: str = _opt("pose", choices=("pose", "hand"), doc="MediaPipe Pose wrist or hand landmark 0")
    side: str = _opt("right", choices=("right", "left"), doc="which of the operator's arms drives the robot")
    mirrored: bool = _opt(False, doc="the image is mirrored (selfie view): swap handedness")
    run_hands: bool = _opt(True, doc="run MediaPipe Hands for gestures and roll")
    max_hands: int = _opt(1, choices=(1, 2), doc="hands MediaPipe tracks in video; 2 picks the right one among "
                          "two but costs twice as much")
    visibility_min: float = _opt(0.5, min=0.0, max=1.0)
    hand_score_min: float = _opt(0.5, min=0.0, max=1.0)
    depth_window_px: int = _opt(5, min=1, max=51, doc="odd side of the depth median window")
    depth_min_m: float = _opt(0.2, min=0.0, max=20.0)
    depth_max_m: float = _opt(6.0, min=0.1, max=50.0)
    wrist_surface_offset_m: float = _opt(0.025, min=0.0, max=0.1,
                                         doc="skin-to-joint depth added to the wrist reading (half a wrist)")
    jump_max_m: float = _opt(0.25, min=0.001, max=10.0, doc="reject updates jumping further than this")
    marker_range_max_m: float = _opt(3.0, min=0.01, max=50.0, doc="reject points further from the marker")
    ema_alpha: float = _opt(0.5, min=0.01, max=1.0, doc="weight of the new sample (1 = no smoothing)")
    lost_after_frames: int = _opt(5, min=1, max=1000, doc="rejected/missing frames until the track is lost")
    roll_min_sin: float = _opt(0.35, min=0.0, max=1.0,
                               doc="palm normal's sideways share below which the roll is ill-conditioned")
    concurrent: bool = _opt(True, doc="run pose and hands in two threads")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.depth_window_px % 2 == 0:
            raise ConfigError(f"depth_window_px: {self.depth_window_px} must be odd (the window is centred on the "
                              "wrist pixel); use e.g. 3, 5 or 7")
        if self.depth_min_m >= self.depth_max_m:
            raise ConfigError(f"depth_min_m: {self.depth_min_m} must be below depth_max_m ({self.depth_max_m})")


@dataclass(frozen=True)
class GestureConfig(_Section):
    """Gesture classification and debouncing."""

    stable_frames: int = _opt(3, min=1, max=300, doc="frames a gesture must persist to count")
    min_confidence: float = _opt(0.5, min=0.0, max=1.0, doc="below this a reading counts as 'unknown'")


@dataclass(frozen=True)
class SimConfig(_Section):
    """The simulated robot (MuJoCo)."""

    scene: str = _opt("tabletop", doc="scene name from camteleop.robots.scenes (tabletop, cluttered, empty)")
    timestep_s: float = _opt(0.002, min=0.0005, max=0.005, doc="physics step, seconds")
    camera_width: int = _opt(640, min=16, max=4096, doc="rendered image width (hand and scene cameras)")
    camera_height: int = _opt(480, min=16, max=4096, doc="rendered image height (4:3 matches the hand camera)")
    initial_pose: str = _opt("stow", choices=("stow", "ready"), doc="arm pose after connect/reset")
    viewer: bool = _opt(False, doc="open the passive MuJoCo viewer (needs a display)")


@dataclass(frozen=True)
class DetectionConfig(_Section):
    """Object detection and grasp-target selection (semi-autonomous mode)."""

    detector: str = _opt("segmentation", choices=("segmentation", "yolo"),
                         doc="segmentation: simulator labels; yolo: a YOLO11 ONNX export")
    model_path: str | None = _opt(None, doc="YOLO ONNX file (yolo export model=yolo11n.pt format=onnx)")
    input_size: int = _opt(640, min=32, max=4096, doc="YOLO input side (the export's imgsz, multiple of 32)")
    conf_threshold: float = _opt(0.25, min=0.0, max=1.0, doc="YOLO: keep detections at least this confident")
    iou_threshold: float = _opt(0.45, min=0.0, max=1.0, doc="YOLO: per-class NMS overlap threshold")
    allowed_classes: tuple[str, ...] = _opt(("bottle", "cup", "cell phone", "chips_can", "block"),
                                            doc="classes that may be grasped (COCO and simulation labels)")
    min_confidence: float = _opt(0.4, min=0.0, max=1.0, doc="selection: drop less confident detections")
    distance_scale_m: float = _opt(0.5, min=0.01, max=100.0,
                                   doc="selection score = confidence * exp(-distance / distance_scale_m)")
    max_distance_m: float = _opt(2.0, min=0.01, max=20.0, doc="selection: drop objects further from the gripper")
    min_depth_m: float = _opt(0.05, min=0.0, max=20.0, doc="smallest valid depth reading")
    max_depth_m: float = _opt(6.0, min=0.1, max=50.0, doc="largest valid depth reading")
    box_keep_fraction: float = _opt(0.5, min=0.01, max=1.0, doc="central share of a mask-less box sampled for depth")
    min_depth_pixels: int = _opt(10, min=1, max=100000, doc="fewest valid depth pixels for an object position")
    min_pixels: int = _opt(50, min=1, max=10000000, doc="segmentation: fewest visible pixels to detect an object")
    confidence_base: float = _opt(0.9, min=0.0, max=1.0, doc="segmentation: mean confidence of true detections")
    confidence_noise: float = _opt(0.05, min=0.0, max=1.0, doc="segmentation: confidence noise std")
    miss_probability: float = _opt(0.0, min=0.0, max=1.0, doc="segmentation: chance to miss an object per frame")
    false_positive_probability: float = _opt(0.0, min=0.0, max=1.0,
                                             doc="segmentation: chance of one false detection per frame")
    seed: int | None = _opt(0, doc="segmentation: random seed (None: nondeterministic)")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.min_depth_m >= self.max_depth_m:
            raise ConfigError(f"min_depth_m: {self.min_depth_m} must be below max_depth_m ({self.max_depth_m})")


@dataclass(frozen=True)
class ControlConfig(_Section):
    """Operator-to-robot mapping, the shared-control state machine and the manual assist (camteleop.control)."""

    mapping: str = _opt("absolute", choices=("absolute", "clutch"),
                        doc="absolute: the paper's fixed map; clutch: relative to where hand and wrist engage")
    axis_map: tuple[str, str, str] = _opt(("z", "x", "y"),
                                          doc="signed marker axis driving body x, y, z (board facing the camera; "
                                              "marker flat on a table: [y, -x, z])")
    scale: float = _opt(984.0 / 650.0, min=0.01, max=10.0, doc="robot metres per operator metre")
    offset_m: tuple[float, float, float] = _opt((0.292, 0.0, 0.188),
                                                doc="absolute: body position of the marker origin (Spot shoulder)")
    nominal_rpy_deg: tuple[float, float, float] = _opt((0.0, 0.0, 0.0),
                                                       doc="nominal gripper roll, pitch (+ = down), yaw in body")
    track_orientation: str = _opt("position_roll", choices=("position", "position_roll", "full"),
                                  doc="what of the target orientation the IK tracks: position_roll is the paper's "
                                      "(pitch and yaw only preferred); full holds the nominal pointing direction")
    roll_gain: float = _opt(1.0, min=0.0, max=3.0, doc="operator roll multiplier (0 ignores the roll)")
    roll_limit_deg: float = _opt(180.0, min=0.0, max=180.0, doc="commanded roll clipped to +-this")
    select_hold_s: float = _opt(0.5, min=0.0, max=10.0, doc="hold ONE (manual) / TWO (semi) this long to switch")
    abort_hold_s: float = _opt(0.5, min=0.0, max=10.0, doc="hold OPEN_PALM this long to abort the grasp routine")
    abort_wait_s: float = _opt(2.0, min=0.0, max=60.0, doc="routine ignoring an abort this long: take control")
    auto_timeout_s: float = _opt(30.0, min=0.1, max=600.0, doc="grasp routine not done after this: failed")
    replan_distance_m: float = _opt(0.15, min=0.0, max=5.0, doc="(re)engage further than this: planned move")
    replan_angle_deg: float = _opt(45.0, min=0.0, max=180.0, doc="(re)engage rotated more than this: planned")
    assist_enabled: bool = _opt(False, doc="manual mode: pull the target towards the nearest graspable object")
    assist_radius_m: float = _opt(0.40, min=0.0, max=5.0, doc="assist: pull only within this distance")
    assist_gain: float = _opt(0.2, min=0.0, max=1.0, doc="assist: attraction gain")
    assist_taper_m: float = _opt(0.10, min=0.0, max=5.0, doc="assist: fade-in band inside the radius (0: hard)")

    def __post_init__(self) -> None:
        super().__post_init__()
        from camteleop.control.mapping import axis_matrix  # lazy: control imports this module

        axis_matrix(self.axis_map, "axis_map")
        if self.assist_taper_m > self.assist_radius_m:
            raise ConfigError(f"assist_taper_m: {self.assist_taper_m} must not exceed assist_radius_m "
                              f"({self.assist_radius_m})")


@dataclass(frozen=True)
class GraspConfig(_Section):
    """The semi-autonomous grasp routine (camteleop.autonomy.grasp)."""

    approach_height_m: float = _opt(0.15, min=0.02, max=0.5, doc="pre-grasp height above the grasp pose")
    lift_m: float = _opt(0.15, min=0.0, max=0.5, doc="lift after a successful grasp")
    jaw_clearance_m: float = _opt(0.008, min=0.0, max=0.05, doc="gap between the fixed jaw and the object")
    approach_tolerance_m: float = _opt(0.02, min=0.001, max=0.2, doc="pre-grasp/lift reached within this")
    position_tolerance_m: float = _opt(0.008, min=0.001, max=0.1, doc="grasp pose reached within this")
    angle_tolerance_deg: float = _opt(6.0, min=0.1, max=45.0, doc="orientation reached within this")
    close_s: float = _opt(0.8, min=0.05, max=10.0, doc="time given to the jaw to close")
    closed_fraction_max: float = _opt(0.02, min=0.0, max=0.5, doc="jaw below this open fraction: closed on air")
    approach_timeout_s: float = _opt(10.0, min=0.1, max=120.0, doc="planned approach must finish within this")
    move_timeout_s: float = _opt(5.0, min=0.1, max=60.0, doc="descend/lift must finish within this")
    over_object_radius_m: float = _opt(0.10, min=0.01, max=1.0,
                                       doc="an object counts as under the hand within this horizontal distance")


@dataclass(frozen=True)
class SpotConfig(_Section):
    """The real Spot over bosdyn-client (camteleop.robots.spot); credentials come from the environment or a prompt."""

    hostname: str | None = _opt(None, doc="robot address (e.g. 192.168.80.3); required for --robot spot")
    port: int = _opt(443, min=1, max=65535, doc="secure gRPC port (a simulated Spot prints its own)")
    ca_cert: str | None = _opt(None, doc="CA certificate file for the robot (None: Boston Dynamics' bundled CA)")
    frame: str = _opt("body", choices=("body", "flat_body", "odom"), doc="frame the arm pose commands are sent in")
    trajectory_duration_s: float = _opt(0.1, min=0.02, max=5.0, doc="duration of each streamed arm trajectory (the "
                                        "arm lags the stream by about this plus the link's delay)")
    command_rate_hz: float = _opt(20.0, min=0.5, max=500.0, doc="most arm commands sent per second (latest wins)")
    state_rate_hz: float = _opt(50.0, min=1.0, max=500.0, doc="robot state polls per second")
    use_joint_commands: bool = _opt(False, doc="send the safety layer's verified joints (arm_joint_command) "
                                               "instead of the hand pose")
    take_lease: bool = _opt(False, doc="take the lease from another client (never done unless set)")
    power_off_on_exit: bool = _opt(False, doc="power the motors off (safely) on disconnect")
    stand: bool = _opt(True, doc="stand up after power-on")
    stow_on_exit: bool = _opt(True, doc="stow the arm on disconnect")
    rpc_timeout_s: float = _opt(1.0, min=0.01, max=60.0, doc="timeout of each RPC")
    time_sync_timeout_s: float = _opt(5.0, min=0.1, max=60.0, doc="wait this long for time sync at start-up")
    power_on_timeout_s: float = _opt(20.0, min=0.1, max=120.0, doc="motors not on after this: fail")
    stand_timeout_s: float = _opt(10.0, min=0.1, max=120.0, doc="not standing after this: fail")
    arm_move_timeout_s: float = _opt(10.0, min=0.1, max=120.0, doc="unstow/stow not done after this: fail")
    grasp_timeout_s: float = _opt(30.0, min=0.5, max=600.0, doc="Manipulation API grasp not done after this: stop")
    state_timeout_s: float = _opt(0.5, min=0.01, max=60.0, doc="no fresh robot state for this long: disconnected")
    retry_backoff_s: tuple[float, float] = _opt((0.1, 2.0), doc="first and largest wait between reconnection tries")
    lease_keepalive_s: float = _opt(1.0, min=0.05, max=30.0, doc="lease retain interval")

    def __post_init__(self) -> None:
        super().__post_init__()
        first, largest = self.retry_backoff_s
        if not 0.001 <= first <= largest <= 60.0:
            raise ConfigError(f"retry_backoff_s: {list(self.retry_backoff_s)} must be [first, largest] seconds with "
                              "0.001 <= first <= largest <= 60")


@dataclass(frozen=True)
class SafetyConfig(_Section):
    """The safety layer between the controller and any robot: IK, collision checks, limits (camteleop.safety)."""

    rate_hz: float = _opt(100.0, min=10.0, max=1000.0, doc="safety loop rate; each IK step covers 1/rate_hz")
    stale_after_s: float = _opt(0.3, min=0.01, max=10.0, doc="a command older than this is stale: hold")
    lost_after_s: float = _opt(1.0, min=0.0, max=60.0, doc="no fresh command for this long: re-engage carefully")
    reengage_stable_ticks: int = _opt(10, min=1, max=10000, doc="re-engage after this many fresh, steady commands")
    reengage_jump_m: float = _opt(0.05, min=0.001, max=2.0, doc="re-engaging: a target jump above this restarts")
    reengage_speed_m_s: float = _opt(0.25, min=0.01, max=2.0, doc="re-engaging: hand speed until on target")
    reengage_ramp_s: float = _opt(1.0, min=0.0, max=30.0, doc="re-engaging: seconds to ramp up to the full speed")
    reengage_plan_distance_m: float = _opt(0.3, min=0.0, max=5.0, doc="re-engaging further away: planned move")
    max_linear_speed_m_s: float = _opt(0.5, min=0.01, max=2.0, doc="hand linear speed limit")
    max_angular_speed_rad_s: float = _opt(1.5, min=0.05, max=10.0, doc="hand angular speed limit")
    joint_speed_limits_rad_s: tuple[float, float, float, float, float, float] = _opt(
        (1.0, 1.0, 1.0, 1.5, 1.5, 1.5), doc="sh0..wr1 speed limits (below the servos' 1.5-2 rad/s)")
    joint_accel_limits_rad_s2: tuple[float, float, float, float, float, float] = _opt(
        (8.0, 8.0, 8.0, 15.0, 15.0, 15.0), doc="sh0..wr1 acceleration limits")
    collision_margin_m: float = _opt(0.02, min=0.0, max=0.2, doc="clearance the IK keeps from body, legs, scene")
    self_collision_margin_m: float = _opt(0.015, min=0.0, max=0.2,
                                          doc="clearance the IK keeps between arm links (stow has 15.7 mm)")
    check_margin_m: float = _opt(0.01, min=0.0, max=0.2, doc="a command closer than this to anything is rejected")
    detection_distance_m: float = _opt(0.06, min=0.005, max=0.5,
                                       doc="IK constrains pairs closer than this (> margin + one tick of motion)")
    collision_gain: float = _opt(0.5, min=0.01, max=1.0, doc="share of the gap above the margin one IK step may close")
    slowdown_distance_m: float = _opt(0.03, min=0.0, max=0.5, doc="slow down within this of the margin (0: never)")
    slowdown_min_scale: float = _opt(0.25, min=0.01, max=1.0, doc="share of full speed left at the margin")
    reach_m: float = _opt(0.984, min=0.1, max=2.0, doc="workspace sphere radius around the shoulder")
    shoulder_m: tuple[float, float, float] = _opt((0.292, 0.0, 0.188), doc="workspace sphere centre (body frame)")
    min_floor_height_m: float = _opt(0.08, min=0.0, max=1.0, doc="hand targets at least this high above the floor")
    min_table_height_m: float = _opt(0.03, min=0.0, max=1.0, doc="hand targets this high above a table they are over")
    body_keepout_m: float = _opt(0.06, min=0.0, max=1.0, doc="keep-out box = body collision box grown by this")
    position_cost: float = _opt(1.0, min=0.0, max=100.0, doc="IK weight of the hand position (per metre)")
    roll_cost: float = _opt(0.3, min=0.0, max=100.0, doc="IK weight of the roll about the hand's x axis (per rad)")
    pitch_yaw_cost: float = _opt(0.05, min=0.0, max=100.0,
                                 doc="IK weight of pitch and yaw in position_roll mode (per rad; full: roll_cost)")
    posture_cost: float = _opt(0.01, min=0.0, max=10.0, doc="IK pull towards the ready posture (per rad)")
    ik_damping: float = _opt(1e-3, min=0.0, max=1.0, doc="IK Levenberg-Marquardt damping (slows near singularities)")
    plan_timeout_s: float = _opt(1.0, min=0.01, max=60.0, doc="OMPL RRTConnect time budget per planned move")
    plan_resolution: float = _opt(0.001, min=1e-5, max=0.1, doc="validity checking resolution, share of the extent")
    plan_retry_s: float = _opt(1.0, min=0.0, max=60.0, doc="after a failed plan, wait this long before replanning")
    log_interval_s: float = _opt(1.0, min=0.0, max=60.0, doc="repeat a decision's log line at most this often")

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("joint_speed_limits_rad_s", "joint_accel_limits_rad_s2"):
            if min(getattr(self, name)) <= 0:
                raise ConfigError(f"{name}: every limit must be positive, got {getattr(self, name)}")
        for name in ("collision_margin_m", "self_collision_margin_m"):
            if getattr(self, name) <= self.check_margin_m:
                raise ConfigError(f"{name}: {getattr(self, name)} must exceed check_margin_m ({self.check_margin_m}) "
                                  "or the IK's own commands would be rejected")
        if self.detection_distance_m <= max(self.collision_margin_m, self.self_collision_margin_m):
            raise ConfigError(f"detection_distance_m: {self.detection_distance_m} must exceed the collision margins")


@dataclass(frozen=True)
class Config(_Section):
    """The root of the configuration tree."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    marker: MarkerConfig = field(default_factory=MarkerConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    gestures: GestureConfig = field(default_factory=GestureConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    spot: SpotConfig = field(default_factory=SpotConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    log_level: str = _opt("INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))


def _read_file(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc}") from None
    try:
        if path.suffix.lower() == ".toml":
            data: Any = tomllib.loads(text)
        elif path.suffix.lower() in (".yaml", ".yml"):
            data = yaml.safe_load(text) or {}
        else:
            raise ConfigError(f"config file {path}: unknown extension; use .yaml, .yml or .toml")
    except (yaml.YAMLError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"config file {path} is malformed: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping at the top level, got {type(data).__name__}")
    return data


def _apply_override(data: dict[str, Any], override: str) -> None:
    if "=" not in override:
        raise ConfigError(f"override {override!r} must look like section.field=value")
    key, raw = override.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"override {override!r} has an empty field name")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as exc:
        raise ConfigError(f"override {override!r}: cannot parse value ({exc})") from None
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"override {override!r}: {part} is not a section")
        node = child
    node[parts[-1]] = value


def load_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> Config:
    """Load the configuration.

    Args:
        path: YAML (.yaml/.yml) or TOML (.toml) file; None for the defaults.
        overrides: ``section.field=value`` strings (values parsed as YAML scalars) applied after the file.

    Returns:
        The validated configuration.

    Raises:
        ConfigError: The file is missing or malformed, or a value is invalid (the message names the field).
    """
    data: dict[str, Any] = _read_file(Path(path)) if path is not None else {}
    for override in overrides:
        _apply_override(data, override)
    return _build(Config, data, "")


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Return a config section as plain nested dicts (for saving or printing)."""
    return dataclasses.asdict(cfg)
