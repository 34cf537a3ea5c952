"""Rigid transforms and rotations.

Conventions: ``a_T_b`` maps points in frame ``b`` to frame ``a``. Quaternions cross APIs only through
functions whose names state the order (``_xyzw`` or ``_wxyz``). Units: metres, radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from camteleop.errors import InvalidInputError

FloatArray = NDArray[np.float64]


def _as_vec3(value: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be 3 finite numbers, got {value!r}")
    return arr


def project_to_so3(matrix: ArrayLike) -> FloatArray:
    """Return the rotation matrix nearest (Frobenius) to a 3x3 matrix."""
    m = np.asarray(matrix, dtype=np.float64)
    u, _, vt = np.linalg.svd(m)
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    return r


def quat_xyzw_from_matrix(rotation: ArrayLike) -> FloatArray:
    """Convert a rotation matrix to a unit quaternion (x, y, z, w) with w >= 0."""
    r = np.asarray(rotation, dtype=np.float64)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s])
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = np.array([0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s])
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = np.array([(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = np.array([(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def matrix_from_quat_xyzw(quat_xyzw: ArrayLike) -> FloatArray:
    """Convert a quaternion (x, y, z, w), normalised here, to a rotation matrix."""
    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(-1)
    norm = np.linalg.norm(q)
    if q.shape != (4,) or not np.isfinite(norm) or norm < 1e-12:
        raise InvalidInputError(f"quaternion must be 4 finite numbers with non-zero norm, got {quat_xyzw!r}")
    x, y, z, w = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_wxyz_from_xyzw(quat_xyzw: ArrayLike) -> FloatArray:
    """Reorder a quaternion from (x, y, z, w) to (w, x, y, z) (the Spot SDK and MuJoCo order)."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    return np.array([q[3], q[0], q[1], q[2]])


def rotation_angle_rad(a_R_b: ArrayLike, a_R_c: ArrayLike) -> float:
    """Return the angle (radians) of the relative rotation between two rotation matrices."""
    rel = np.asarray(a_R_b, dtype=np.float64).T @ np.asarray(a_R_c, dtype=np.float64)
    cos = (np.trace(rel) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def rotation_from_rotvec(rotvec: ArrayLike) -> FloatArray:
    """Rodrigues: axis-angle vector (radians) to rotation matrix."""
    v = _as_vec3(rotvec, "rotvec")
    theta = float(np.linalg.norm(v))
    if theta < 1e-12:
        return np.eye(3)
    k = v / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * (kx @ kx)


def rotvec_from_rotation(rotation: ArrayLike) -> FloatArray:
    """Inverse Rodrigues: rotation matrix to axis-angle vector (radians)."""
    q = quat_xyzw_from_matrix(rotation)
    s = float(np.linalg.norm(q[:3]))
    if s < 1e-12:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(s, q[3])
    return q[:3] / s * angle


def mean_rotation(rotations: ArrayLike) -> FloatArray:
    """Chordal L2 mean of rotation matrices (N x 3 x 3): the SO(3) projection of their average."""
    stack = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    return project_to_so3(stack.mean(axis=0))


@dataclass(frozen=True)
class Pose:
    """A rigid transform ``a_T_b``: rotation (3x3) and translation (metres).

    Use names like ``camera_T_marker = Pose(...)``; ``camera_T_marker.apply(p_marker)`` gives ``p_camera``,
    and ``camera_T_marker @ marker_T_x`` gives ``camera_T_x``.
    """

    rotation: FloatArray = field(default_factory=lambda: np.eye(3))
    translation: FloatArray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64).reshape(-1)
        if r.shape != (3, 3) or not np.all(np.isfinite(r)):
            raise InvalidInputError(f"Pose.rotation must be a finite 3x3 matrix, got shape {r.shape}")
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise InvalidInputError("Pose.rotation must be orthonormal with determinant +1")
        t = _as_vec3(t, "Pose.translation")
        r.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @staticmethod
    def identity() -> Pose:
        """Return the identity transform."""
        return Pose()

    @staticmethod
    def from_matrix(matrix: ArrayLike) -> Pose:
        """Build from a 4x4 homogeneous matrix (rotation re-orthonormalised)."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise InvalidInputError(f"expected a finite 4x4 matrix, got shape {m.shape}")
        if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
            raise InvalidInputError("the last row of a homogeneous transform must be [0, 0, 0, 1]")
        return Pose(project_to_so3(m[:3, :3]), m[:3, 3].copy())

    @staticmethod
    def from_rvec_tvec(rvec: ArrayLike, tvec: ArrayLike) -> Pose:
        """Build from an OpenCV Rodrigues vector and translation (as ``solvePnP`` returns them)."""
        return Pose(rotation_from_rotvec(np.asarray(rvec).reshape(3)), np.asarray(tvec, float).reshape(3))

    @staticmethod
    def from_quat_xyzw(quat_xyzw: ArrayLike, translation: ArrayLike) -> Pose:
        """Build from a quaternion in (x, y, z, w) order and a translation."""
        return Pose(matrix_from_quat_xyzw(quat_xyzw), np.asarray(translation, float).reshape(3))

    @property
    def matrix(self) -> FloatArray:
        """The 4x4 homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    @property
    def quat_xyzw(self) -> FloatArray:
        """The rotation as a unit quaternion (x, y, z, w)."""
        return quat_xyzw_from_matrix(self.rotation)

    def inverse(self) -> Pose:
        """Return ``b_T_a`` for this ``a_T_b``."""
        r_t = self.rotation.T
        return Pose(r_t, -r_t @ self.translation)

    def apply(self, points: ArrayLike) -> FloatArray:
        """Map point(s) (3,) or (N, 3) from frame b to frame a."""
        p = np.asarray(points, dtype=np.float64)
        return p @ self.rotation.T + self.translation

    def __matmul__(self, other: Pose) -> Pose:
        return Pose(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)

    def to_list(self) -> list[list[float]]:
        """The 4x4 matrix as nested lists (for JSON/YAML)."""
        return [[float(v) for v in row] for row in self.matrix]


def trusted_pose(rotation: ArrayLike, translation: ArrayLike) -> Pose:
    """A :class:`Pose` (copies, read-only) of a known rotation, without :class:`Pose`'s orthonormality test.

    For rotations that are rotations by construction: MuJoCo's frame matrices (built from normalised
    quaternions) and the rotation of an already validated :class:`Pose`. The test (``allclose`` and a
    determinant) costs more than the rest of a tick's pose handling. Non-finite values and wrong shapes still
    raise.

    Raises:
        InvalidInputError: Not a 3x3 rotation and a 3-vector, or not finite.
    """
    r = np.array(rotation, dtype=np.float64)
    t = np.array(translation, dtype=np.float64).reshape(-1)
    if r.shape != (3, 3) or t.shape != (3,) or not all(map(math.isfinite, r.ravel().tolist() + t.tolist())):
        raise InvalidInputError(f"a kinematic pose needs a finite 3x3 rotation and 3-vector, got {r!r}, {t!r}")
    r.setflags(write=False)
    t.setflags(write=False)
    pose = object.__new__(Pose)
    object.__setattr__(pose, "rotation", r)  # Pose is frozen: the way its own __post_init__ sets fields
    object.__setattr__(pose, "translation", t)
    return pose
