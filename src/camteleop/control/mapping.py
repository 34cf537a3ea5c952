"""Operator wrist (marker frame) -> target pose of the Spot ``hand`` frame in the ``body`` frame.

Pure geometry: no workspace clamp here (the safety layer clamps), no clock.

Position. A signed axis map ``A`` names, for each body axis (x forward, y left, z up), the marker axis that
drives it: ``("z", "x", "y")`` means body x = marker z, body y = marker x, body z = marker y. Each marker axis
is used exactly once, with an optional sign; a map with determinant -1 mirrors the operator's motion (wanted
when the operator faces the robot, say). :class:`AbsoluteMapping` gives ``p_body = scale * A @ p_marker +
offset`` (the paper: scale 984/650 = Spot reach / human arm length, offset = the Spot shoulder in ``body``, so
the marker origin stands for the operator's shoulder). :class:`ClutchMapping` is engage-relative:
``p_body = p_hand_at_engage + scale * A @ (p_marker - p_marker_at_engage)``, re-anchored on every engage.

Default axis map ``("z", "x", "y")``: the marker on a board facing the camera, which faces the operator (as in
the paper's set-up and :mod:`camteleop.virtual`). The ArUco marker frame has x to the right in the image, y up
and z out of the board towards the camera; the operator faces the camera, so reaching towards it (marker +z)
is the robot's forward, the operator's left appears on the image's right (marker +x, the robot's left), and
marker +y is up. For a marker lying flat on a table with its top edge pointing away from the operator use
``("y", "-x", "z")`` (:data:`TABLE_AXIS_MAP`).

Orientation. The target rotation is a nominal gripper orientation composed with the operator's roll about
the hand's own x axis: ``body_R_target = body_R_nominal @ Rx(-phi)``, where the paper's roll quaternion
``(x, y, z, w) = (-sin(phi/2), 0, 0, cos(phi/2))`` is exactly ``Rx(-phi)``. So roll never moves the gripper's
pointing direction (the hand x axis), and the rotation from the nominal has angle ``|phi|`` (after the
optional gain and limit). The nominal is ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` from ``nominal_rpy_deg``;
the default (0, 0, 0) points the gripper straight forward and level, which is what the paper commands (its
roll quaternion is sent as the hand orientation in the body frame); tabletop grasps from above may prefer
a pitch of 30-45 degrees (positive pitch tips the gripper down). A ``None`` roll (no well-conditioned
estimate yet) keeps the last roll used since :meth:`OperatorMapping.reset` (0 at first), so the wrist does
not snap back to nominal when the estimate drops out.
"""

from __future__ import annotations

import abc
import logging
import math

import numpy as np
from numpy.typing import ArrayLike

from camteleop.config import ControlConfig
from camteleop.errors import CamTeleopError, ConfigError, InvalidInputError
from camteleop.geometry import FloatArray, Pose, rotation_from_rotvec

log = logging.getLogger(__name__)

#: Spot reach / human arm length (DESIGN.md section 4).
DEFAULT_SCALE = 984.0 / 650.0
#: The Spot shoulder (sh0) in the body frame, metres.
DEFAULT_OFFSET_M: tuple[float, float, float] = (0.292, 0.0, 0.188)
#: Marker on a board facing the camera (and the operator): see the module docstring.
BOARD_AXIS_MAP: tuple[str, str, str] = ("z", "x", "y")
#: Marker lying flat on a table, its top edge pointing away from the operator.
TABLE_AXIS_MAP: tuple[str, str, str] = ("y", "-x", "z")
DEFAULT_AXIS_MAP = BOARD_AXIS_MAP

_AXES = {"x": 0, "y": 1, "z": 2}


class MappingNotEngagedError(CamTeleopError):
    """A relative mapping was asked for a target before :meth:`OperatorMapping.engage` anchored it."""


def axis_matrix(axis_map: tuple[str, ...] | list[str], field: str = "axis_map") -> FloatArray:
    """Parse a signed axis map into the 3x3 matrix ``A`` with ``p_body = A @ p_marker``.

    Args:
        axis_map: Three entries, one per body axis (x, y, z), each a marker axis ``"x"``, ``"y"``, ``"z"``
            with an optional ``"+"``/``"-"`` sign; each marker axis exactly once.
        field: The config field name used in error messages.

    Returns:
        A signed permutation matrix (determinant +1 or -1).

    Raises:
        ConfigError: The map is not a signed permutation (the message names ``field``).
    """
    entries = list(axis_map) if isinstance(axis_map, list | tuple) else None
    if entries is None or len(entries) != 3:
        raise ConfigError(f"{field}: expected 3 signed marker axes for body x, y, z (e.g. ['z', 'x', 'y']), "
                          f"got {axis_map!r}")
    matrix = np.zeros((3, 3))
    used: list[int] = []
    for row, entry in enumerate(entries):
        text = entry.strip().lower() if isinstance(entry, str) else ""
        sign = -1.0 if text.startswith("-") else 1.0
        name = text.lstrip("+-")
        if name not in _AXES or len(text) - len(name) > 1:
            raise ConfigError(f"{field}[{row}]: {entry!r} is not a marker axis; use one of x, y, z, -x, -y, -z")
        col = _AXES[name]
        if col in used:
            raise ConfigError(f"{field}: marker axis {name!r} is used twice in {list(entries)!r}; "
                              "each of x, y, z must appear exactly once (a signed permutation)")
        used.append(col)
        matrix[row, col] = sign
    return matrix


def roll_from_quat_xyzw(roll_quat_xyzw: ArrayLike) -> float:
    """The paper's roll angle phi (radians, in (-pi, pi]) from its quaternion ``(-sin(phi/2), 0, 0, cos(phi/2))``.

    A quaternion with y/z parts is reduced to its twist about x (swing-twist decomposition).

    Raises:
        InvalidInputError: Not 4 finite numbers with a non-zero norm.
    """
    q = np.asarray(roll_quat_xyzw, dtype=np.float64).reshape(-1)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or float(np.linalg.norm(q)) < 1e-12:
        raise InvalidInputError(f"roll_quat_xyzw must be 4 finite numbers (x, y, z, w) with non-zero norm, "
                                f"got {roll_quat_xyzw!r}")
    phi = -2.0 * math.atan2(float(q[0]), float(q[3]))
    return math.remainder(phi, 2.0 * math.pi)


def _vec3(value: ArrayLike, name: str) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be 3 finite numbers (metres), got {value!r}") from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be 3 finite numbers (metres), got {value!r}")
    return arr


def _finite(value: float, name: str, minimum: float | None = None, maximum: float | None = None) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v) or (minimum is not None and v < minimum) or (maximum is not None and v > maximum):
        raise ConfigError(f"{name}: {value!r} must be finite and within [{minimum}, {maximum}]")
    return v


class OperatorMapping(abc.ABC):
    """Marker-frame wrist -> ``body_T_hand`` target. Subclasses define the position part.

    Args:
        axis_map: Signed marker axis driving body x, y, z (see :func:`axis_matrix`).
        scale: Robot metres per operator metre, > 0.
        nominal_rpy_deg: Nominal gripper orientation in the body frame, (roll, pitch, yaw) degrees,
            ``body_R_nominal = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
        roll_gain: Multiplies the operator's roll (1 = as the paper; 0 = ignore the roll).
        roll_limit_deg: The commanded roll is clipped to +-this, degrees in [0, 180].
    """

    def __init__(self, axis_map: tuple[str, ...] | list[str] = DEFAULT_AXIS_MAP, scale: float = DEFAULT_SCALE,
                 nominal_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0), roll_gain: float = 1.0,
                 roll_limit_deg: float = 180.0) -> None:
        self.A = axis_matrix(axis_map)
        self.A.setflags(write=False)
        self.scale = _finite(scale, "scale", 1e-6)
        if len(nominal_rpy_deg) != 3:
            raise ConfigError(f"nominal_rpy_deg: expected (roll, pitch, yaw) degrees, got {nominal_rpy_deg!r}")
        r, p, y = (math.radians(_finite(v, "nominal_rpy_deg")) for v in nominal_rpy_deg)
        self.body_R_nominal = (rotation_from_rotvec([0.0, 0.0, y]) @ rotation_from_rotvec([0.0, p, 0.0])
                               @ rotation_from_rotvec([r, 0.0, 0.0]))
        self.body_R_nominal.setflags(write=False)
        self.roll_gain = _finite(roll_gain, "roll_gain")
        self.roll_limit_rad = math.radians(_finite(roll_limit_deg, "roll_limit_deg", 0.0, 180.0))
        self._roll_rad = 0.0

    @property
    def roll_rad(self) -> float:
        """The roll (radians, after gain and limit) used by the last target; 0 after :meth:`reset`."""
        return self._roll_rad

    @property
    def engaged(self) -> bool:
        """Whether :meth:`target` can be called (always True for absolute mappings)."""
        return True

    def reset(self) -> None:
        """Forget the held roll (and any anchor)."""
        self._roll_rad = 0.0

    def engage(self, p_wrist_marker: ArrayLike, body_T_hand_now: Pose) -> None:
        """Called when the operator (re)takes control; relative mappings anchor here.

        Args:
            p_wrist_marker: The wrist now, marker frame, metres.
            body_T_hand_now: The robot's hand now, body frame.
        """
        _vec3(p_wrist_marker, "p_wrist_marker")

    def target(self, p_wrist_marker: ArrayLike, roll_quat_xyzw: ArrayLike | None, t_s: float) -> Pose:
        """The target ``body_T_hand`` for a wrist position and roll.

        Args:
            p_wrist_marker: Wrist in the marker frame, metres (3,).
            roll_quat_xyzw: The paper's roll quaternion (x, y, z, w), or None to keep the last roll.
            t_s: Observation time, seconds (the mappings here are static; kept for rate-aware ones).

        Raises:
            InvalidInputError: Non-finite or wrongly shaped inputs.
            MappingNotEngagedError: A relative mapping that was never engaged.
        """
        p_marker = _vec3(p_wrist_marker, "p_wrist_marker")
        if not math.isfinite(float(t_s)):
            raise InvalidInputError(f"t_s must be finite seconds, got {t_s!r}")
        if roll_quat_xyzw is not None:
            phi = self.roll_gain * roll_from_quat_xyzw(roll_quat_xyzw)
            self._roll_rad = float(np.clip(phi, -self.roll_limit_rad, self.roll_limit_rad))
        body_R_target = self.body_R_nominal @ rotation_from_rotvec([-self._roll_rad, 0.0, 0.0])
        return Pose(body_R_target, self._position_body(p_marker))

    @abc.abstractmethod
    def _position_body(self, p_marker: FloatArray) -> FloatArray:
        """Target hand position in the body frame for a (validated) marker-frame wrist."""


class AbsoluteMapping(OperatorMapping):
    """``p_body = scale * A @ p_marker + offset`` (the paper's mapping).

    Args:
        axis_map: See :class:`OperatorMapping`.
        scale: See :class:`OperatorMapping`.
        offset_m: Body-frame position of the marker origin (default: the Spot shoulder), metres.
        nominal_rpy_deg: See :class:`OperatorMapping`.
        roll_gain: See :class:`OperatorMapping`.
        roll_limit_deg: See :class:`OperatorMapping`.
    """

    def __init__(self, axis_map: tuple[str, ...] | list[str] = DEFAULT_AXIS_MAP, scale: float = DEFAULT_SCALE,
                 offset_m: ArrayLike = DEFAULT_OFFSET_M,
                 nominal_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0), roll_gain: float = 1.0,
                 roll_limit_deg: float = 180.0) -> None:
        super().__init__(axis_map, scale, nominal_rpy_deg, roll_gain, roll_limit_deg)
        try:
            self.offset_m = _vec3(offset_m, "offset_m")
        except InvalidInputError as exc:
            raise ConfigError(str(exc)) from None
        self.offset_m.setflags(write=False)

    def _position_body(self, p_marker: FloatArray) -> FloatArray:
        return self.scale * (self.A @ p_marker) + self.offset_m


class ClutchMapping(OperatorMapping):
    """Engage-relative: ``p_body = p_hand_at_engage + scale * A @ (p_marker - p_marker_at_engage)``.

    The orientation follows the nominal and the roll as in :class:`OperatorMapping` (absolute), so the roll
    keeps its meaning across engagements.
    """

    def __init__(self, axis_map: tuple[str, ...] | list[str] = DEFAULT_AXIS_MAP, scale: float = DEFAULT_SCALE,
                 nominal_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0), roll_gain: float = 1.0,
                 roll_limit_deg: float = 180.0) -> None:
        super().__init__(axis_map, scale, nominal_rpy_deg, roll_gain, roll_limit_deg)
        self._anchor: tuple[FloatArray, FloatArray] | None = None

    @property
    def engaged(self) -> bool:
        """Whether an anchor is set."""
        return self._anchor is not None

    def reset(self) -> None:
        """Forget the roll and the anchor (the next target needs an engage)."""
        super().reset()
        self._anchor = None

    def engage(self, p_wrist_marker: ArrayLike, body_T_hand_now: Pose) -> None:
        """Anchor: the wrist here maps to the hand where it is now."""
        p_marker = _vec3(p_wrist_marker, "p_wrist_marker")
        self._anchor = (p_marker, np.array(body_T_hand_now.translation, dtype=np.float64))
        log.debug("clutch engaged: wrist %s (marker) <-> hand %s (body)", np.round(p_marker, 3),
                  np.round(self._anchor[1], 3))

    def _position_body(self, p_marker: FloatArray) -> FloatArray:
        if self._anchor is None:
            raise MappingNotEngagedError("ClutchMapping.target called before engage(); the controller must "
                                         "engage the mapping when the operator takes control")
        p_marker_0, p_body_0 = self._anchor
        return p_body_0 + self.scale * (self.A @ (p_marker - p_marker_0))


def mapping_from_config(cfg: ControlConfig) -> OperatorMapping:
    """Build the mapping named by ``cfg.mapping`` ("absolute" or "clutch")."""
    if cfg.mapping == "clutch":
        return ClutchMapping(cfg.axis_map, cfg.scale, cfg.nominal_rpy_deg, cfg.roll_gain, cfg.roll_limit_deg)
    return AbsoluteMapping(cfg.axis_map, cfg.scale, cfg.offset_m, cfg.nominal_rpy_deg, cfg.roll_gain,
                           cfg.roll_limit_deg)


__all__ = [
    "BOARD_AXIS_MAP",
    "DEFAULT_AXIS_MAP",
    "DEFAULT_OFFSET_M",
    "DEFAULT_SCALE",
    "TABLE_AXIS_MAP",
    "AbsoluteMapping",
    "ClutchMapping",
    "MappingNotEngagedError",
    "OperatorMapping",
    "axis_matrix",
    "mapping_from_config",
    "roll_from_quat_xyzw",
]
