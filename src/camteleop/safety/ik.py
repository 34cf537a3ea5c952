"""Collision-aware differential inverse kinematics of the Spot arm (mink + daqp), one step per safety tick.

Each :meth:`CollisionAwareIK.step` solves one quadratic program for the joint displacement ``dq`` that moves
the ``hand`` site towards a target pose, subject to the joint position limits, per-joint speed and acceleration
limits, and collision avoidance against every relevant pair of its own :class:`CollisionModel` (built from the
scene, so it works beside a real robot fed with measured joints).

Why our own collision limit: mink 1.3's ``CollisionAvoidanceLimit`` bounds the approach of a pair by
``gain * (d - d_min) / dt``, but the QP variable is the displacement ``dq`` (``v = dq / dt``), so at 100 Hz the
bound is 100 times too loose: a pair may close far more than its gap in one step, and only once it is inside
``d_min`` does the bound become 0. Measured in ``tests/test_ik.py``. :class:`CollisionLimit` bounds the
displacement, ``-d'(q) dq <= gain * (d - d_min)``, so the gap above the margin shrinks by at most ``gain`` per
step whatever the rate; it also keeps every contact MuJoCo reports (several per box pair, plus the capsule-end
sphere proxies, so flat contacts do not rock and sink in), uses separate margins for the arm's own links, and
never moves the jaw.

Tracking modes (``ArmCommand.track_orientation``): "position" (orientation free, posture-regularised),
"position_roll" (position and the roll about the hand's x axis; pitch and yaw are a soft preference, as the
paper controls position and roll), "full" (the whole pose). Unreachable targets converge to the closest
reachable pose (least squares, no oscillation); Levenberg-Marquardt damping and the speed limits make motion
slow down near singularities instead of jumping.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from camteleop.config import SafetyConfig
from camteleop.errors import DependencyError, InvalidInputError
from camteleop.geometry import Pose, rotation_angle_rad
from camteleop.robots.base import ARM_LOWER_RAD, ARM_UPPER_RAD, JAW_OPEN_RAD, NUM_ARM_JOINTS
from camteleop.robots.scenes import DEFAULT_SCENE, SceneSpec
from camteleop.robots.sim import READY_Q_RAD
from camteleop.robots.spot_model import WORLD_T_BODY
from camteleop.safety.collision import CollisionModel, arm_vector

log = logging.getLogger(__name__)

#: Gain of the joint position limit: a step closes at most this share of the distance to a joint limit.
POSITION_LIMIT_GAIN = 0.95
#: DAQP reads bounds of this magnitude as infinite.
_QP_INF = 1e30

#: A pose as (rotation 3x3, position 3) arrays: the per-tick path avoids building validated :class:`Pose` objects.
RT = tuple[NDArray[np.float64], NDArray[np.float64]]
TRACKING_MODES = ("position", "position_roll", "full")
_NO_KEYS = np.zeros(0, np.int64)
_NO_FLOATS = np.zeros(0)
_NO_INDEX = np.zeros(0, np.intp)
_NO_GEOMS = np.zeros((0, 2), np.int32)
#: Row ``3 i + j``: ``e_i x e_j`` (Levi-Civita), so that ``(p x n) . a = vec(p n^T) . (_LEVI_CIVITA @ a)``.
_LEVI_CIVITA = np.array([np.cross(np.eye(3)[i], np.eye(3)[j]) for i in range(3) for j in range(3)])
for _empty in (_NO_KEYS, _NO_FLOATS, _NO_INDEX, _NO_GEOMS):
    _empty.setflags(write=False)


def _import_mink() -> Any:
    try:
        import mink
    except ImportError as exc:
        raise DependencyError(f"mink is not available ({exc}); install it with: pip install 'camteleop[sim]'") \
            from exc
    return mink


@dataclass(frozen=True, eq=False)
class IKStep:
    """One differential IK step.

    Attributes:
        q_arm_rad: New joint targets (sh0 ... wr1), radians.
        dq_arm_rad: The step taken, radians.
        min_distance_m: Smallest distance among the constrained pairs at the start configuration (capped at
            the detection distance), metres.
        closest: Geom names of that pair, or None.
        constrained_pairs: Contacts that entered the QP as collision constraints.
        solved: False when no step satisfied the constraints (``dq`` is zero: hold).
        accel_relaxed: The acceleration limit was dropped to stay collision-free (emergency braking).
    """

    q_arm_rad: NDArray[np.float64]
    dq_arm_rad: NDArray[np.float64]
    min_distance_m: float
    closest: tuple[str, str] | None
    constrained_pairs: int
    solved: bool
    accel_relaxed: bool = False


@dataclass(frozen=True, eq=False)
class IKSolution:
    """Result of iterating the IK to convergence (:meth:`CollisionAwareIK.solve`).

    Attributes:
        q_arm_rad: Final joints.
        converged: Both tolerances met for the tracked components.
        position_error_m: Remaining position error, metres.
        rotation_error_rad: Remaining error of the tracked orientation (roll only in "position_roll";
            0 in "position"), radians.
        iterations: Steps used.
        min_distance_m: Smallest constrained distance at the end (capped at the detection distance).
    """

    q_arm_rad: NDArray[np.float64]
    converged: bool
    position_error_m: float
    rotation_error_rad: float
    iterations: int
    min_distance_m: float


def _other_wrist_branch(q: NDArray[np.float64], lower: NDArray[np.float64],
                        upper: NDArray[np.float64]) -> NDArray[np.float64]:
    """The same hand orientation on the wrist's other branch: (el1, wr0, wr1) -> (el1 + pi, -wr0, wr1 + pi)."""
    out = q.copy()
    out[3] = (q[3] + 2.0 * math.pi) % (2.0 * math.pi) - math.pi
    out[4] = -q[4]
    out[5] = (q[5] + 2.0 * math.pi) % (2.0 * math.pi) - math.pi
    return np.clip(out, lower, upper)


def tracking_error(body_T_hand: Pose, body_T_target: Pose, mode: str) -> tuple[float, float]:
    """Position error (m) and the error of the orientation components ``mode`` tracks (rad).

    "position_roll" compares the roll about the hand's x axis: the angle between the hand's and the target's
    y axes seen along the hand's x axis.
    """
    e_p = float(np.linalg.norm(body_T_target.translation - body_T_hand.translation))
    if mode == "position":
        return e_p, 0.0
    if mode == "full":
        return e_p, rotation_angle_rad(body_T_hand.rotation, body_T_target.rotation)
    r_hand, r_target = body_T_hand.rotation, body_T_target.rotation
    y_target_in_hand = r_hand.T @ r_target[:, 1]
    return e_p, abs(math.atan2(y_target_in_hand[2], y_target_in_hand[1]))


class CollisionLimit:
    """Collision avoidance as displacement bounds ``-d'(q) dq <= gain * (d - d_min)`` (see the module docstring).

    A mink :class:`~mink.Limit` (registered as a virtual subclass, so mink stays a lazy import). Call
    :meth:`prepare` after the configuration is updated; the QP then reuses its rows.

    Args:
        collision: The IK's collision model (its contact distance is the detection distance).
        margin_m: ``d_min`` for arm and gripper against everything else.
        self_margin_m: ``d_min`` between the arm's own links.
        gain: Share of the gap above ``d_min`` one step may close, in (0, 1].
        max_lag_offset_m: Cap of the tracking-lag correction per pair, metres.
        max_push_m: Inside its margin, a pair must move apart by at most this per step, metres.
    """

    def __init__(self, collision: CollisionModel, margin_m: float, self_margin_m: float, gain: float,
                 max_lag_offset_m: float = 0.03, max_push_m: float = 0.002) -> None:
        if not 0.0 < gain <= 1.0:
            raise InvalidInputError(f"collision gain must be in (0, 1], got {gain}")
        self.collision = collision
        self.margin_m = float(margin_m)
        self.self_margin_m = float(self_margin_m)
        self.gain = float(gain)
        self.max_lag_offset_m = float(max_lag_offset_m)
        self.max_push_m = float(max_push_m)
        model = collision.model
        self._nv = int(model.nv)
        dof_joint = np.asarray(model.dof_jntid, dtype=np.intp)
        hinge = int(collision._mujoco.mjtJoint.mjJNT_HINGE)
        self._dof_hinge = (np.asarray(model.jnt_type)[dof_joint] == hinge)[:, None]
        #: The joint of each dof, or None where they are the joints in order (no indexing needed).
        self._dof_joint: NDArray[np.intp] | None = (
            None if np.array_equal(dof_joint, np.arange(model.njnt)) else dof_joint)
        # Per geom, per dof: 1 where the dof moves the geom's body (one of its ancestors' or its own), jaw excluded.
        moves = np.zeros((int(model.nbody), self._nv))
        for dof, body in enumerate(np.asarray(model.dof_bodyid).tolist()):
            for b in range(int(model.nbody)):
                a = b
                while a > 0 and a != body:
                    a = int(model.body_parentid[a])
                moves[b, dof] = float(a == body and body > 0)
        moves[:, collision.jaw_dofadr] = 0.0  # the jaw is not an IK variable
        geom_moves = moves[collision.geom_body]
        #: Per geom pair, per dof: +1 / -1 where the dof moves only the first / second geom's body.
        self._pair_dof_moves = geom_moves[:, None, :] - geom_moves[None, :, :]
        self._all_hinge = bool(self._dof_hinge.all())
        self._geoms = _NO_GEOMS
        self._mujoco = collision._mujoco
        #: Whether pairs inside their margin must move apart (True), or merely not get closer (False).
        self.push = True
        self._ngeom = int(collision.model.ngeom)
        self._pair_key = collision.pair_key
        self._pair_margin = np.where(collision.pair_self, self.self_margin_m, self.margin_m)
        # Per pair key: the smallest distance at the measured joints (inf: none within the detection distance),
        # the keys measured (None: no measurement), and a scratch array for the command's minima.
        self._measured_min = np.full(self._ngeom * self._ngeom, math.inf)
        self._measured_keys: NDArray[np.int64] | None = None
        self._command_min = np.full(self._ngeom * self._ngeom, math.inf)
        self._lag: tuple[NDArray[np.int64], NDArray[np.float64]] = (_NO_KEYS, _NO_FLOATS)
        self._measured_above = math.inf
        self.min_distance_m = math.inf
        self.closest: tuple[str, str] | None = None
        #: Smallest ``d - d_min`` (lag offsets included) over the command's and the measured pairs, metres.
        self.clearance_above_margin_m = math.inf
        self._G = np.zeros((0, self._nv))
        self._gap = np.zeros(0)

    @property
    def rows(self) -> int:
        """Constraint rows of the last :meth:`prepare`."""
        return int(self._gap.shape[0])

    @property
    def measured_minima(self) -> dict[int, float] | None:
        """Per geom pair key, the distance at the measured joints (None: no measurement).

        Where the measured arm is closer than the command (servos lag and cut corners), the difference is added
        to that pair's margin, so that the arm itself, not only its command, keeps the margin.
        """
        keys = self._measured_keys
        if keys is None:
            return None
        return {key: float(self._measured_min[key]) for key in keys.tolist()}

    @measured_minima.setter
    def measured_minima(self, minima: dict[int, float] | None) -> None:
        if self._measured_keys is not None:
            self._measured_min[self._measured_keys] = math.inf
        if minima is None:
            self._measured_keys = None
            return
        keys = np.fromiter(minima, dtype=np.int64, count=len(minima))
        self._measured_min[keys] = np.fromiter(minima.values(), dtype=np.float64, count=len(minima))
        self._measured_keys = keys

    @property
    def lag_offsets(self) -> dict[int, float]:
        """Per geom pair key, the extra margin of the last :meth:`prepare` (the measured arm is closer), metres."""
        keys, offsets = self._lag
        return dict(zip(keys.tolist(), offsets.tolist(), strict=True))

    def _contacts(self, data: Any, collide: bool = True) -> tuple[NDArray[np.int64], NDArray[np.float64],
                                                                 NDArray[np.float64], NDArray[np.intp]]:
        """Collide ``data``; return the contacts within the detection distance.

        Returns:
            Pair keys, distances, margins, and the contacts' indices in ``data.contact`` (their geoms are left in
            ``self._geoms``).
        """
        col = self.collision
        n = col.collide(data) if collide else int(data.ncon)
        if n == 0:
            self._geoms = _NO_GEOMS
            return _NO_KEYS, _NO_FLOATS, _NO_FLOATS, _NO_INDEX
        contacts = data.contact
        dist = contacts.dist[:n]
        idx = (dist < col.contact_distance_m).nonzero()[0]
        self._geoms = g = contacts.geom[idx]
        g1, g2 = g[:, 0], g[:, 1]
        # dist[idx] is a copy: the next collide overwrites data.contact.
        return self._pair_key[g1, g2], dist[idx], self._pair_margin[g1, g2], idx

    def measure(self, data: Any) -> None:
        """Record the per-pair distances of the measured arm (``data`` holds the measured joints' kinematics)."""
        keys, dist, margins, _ = self._contacts(data)
        self.measured_minima = None
        np.minimum.at(self._measured_min, keys, dist)  # per pair, its closest contact
        self._measured_keys = keys
        self._measured_above = float((dist - margins).min()) if len(dist) else math.inf

    def prepare(self, data: Any, collide: bool = True) -> None:
        """Collide ``data`` (kinematics current) and build one row per contact closer than the detection distance.

        Args:
            data: The configuration's MuJoCo data (kinematics and centres of mass current).
            collide: False: ``data`` already holds this configuration's contacts (see
                :meth:`CollisionAwareIK.evaluate`).
        """
        col = self.collision
        keys, dist, margins, idx = self._contacts(data, collide)
        measured = self._measured_keys
        above = self._measured_above if measured is not None else math.inf
        self.min_distance_m, self.closest = col.contact_distance_m, None
        self._lag = (_NO_KEYS, _NO_FLOATS)
        n = len(dist)
        if n == 0:
            self._G, self._gap = np.zeros((0, self._nv)), _NO_FLOATS
            self.clearance_above_margin_m = above
            return
        if measured is not None and len(measured):
            # Per pair: the command's closest contact against the measured arm's (inf where not measured).
            np.minimum.at(self._command_min, keys, dist)
            command = self._command_min[keys]
            self._command_min[keys] = math.inf
            meas = self._measured_min[keys]
            closer = meas < command
            if closer.any():
                offsets = np.where(closer, np.minimum(command - meas, self.max_lag_offset_m), 0.0)
                margins = margins + offsets
                self._lag = (keys[closer], offsets[closer])
        gap = dist - margins
        contacts = data.contact
        geoms = self._geoms
        G = self._rows(data, geoms, contacts.frame[idx, :3], contacts.pos[idx])
        self._G, self._gap = G, gap
        i_min = int(np.argmin(dist))
        self.min_distance_m = float(dist[i_min])
        self.closest = col.pair_name(int(geoms[i_min, 0]), int(geoms[i_min, 1]))
        self.clearance_above_margin_m = min(above, float(gap.min()))

    def _rows(self, data: Any, geoms: NDArray[np.int32], normals: NDArray[np.float64],
              points_world: NDArray[np.float64]) -> NDArray[np.float64]:
        """The rows ``-d'(q)`` of contacts between ``geoms[:, 0]`` and ``geoms[:, 1]`` (normals from the first).

        ``d'(q) = n . (J2(p2) - J1(p1))``, with ``p1``, ``p2`` the witness points on either side of the contact
        point ``p``, both on its normal line. A hinge dof with world axis ``a`` through ``x`` moves a point ``p``
        of a body below it with ``a x (p - x)``, so ``n . J(p) = (p x n) . a + n . (x x a)``: the same for every
        point on the normal line (a slide dof: ``n . a``). One product with the dofs' Plücker coordinates
        ``[a; x x a]`` gives ``n . J`` for both sides; a side counts where the dof moves its geom's body.
        """
        dof_joint = self._dof_joint
        if dof_joint is None:  # one dof per joint, in order
            axis, anchor = data.xaxis, data.xanchor
        else:
            axis, anchor = data.xaxis[dof_joint], data.xanchor[dof_joint]
        moment = (anchor[:, :, None] * axis[:, None, :]).reshape(-1, 9) @ _LEVI_CIVITA  # x x a, per dof
        plucker = np.empty((12, self._nv))
        if self._all_hinge:
            plucker[:9] = _LEVI_CIVITA @ axis.T  # (p x n) . a = sum_ij p_i n_j (e_i x e_j) . a
            plucker[9:] = moment.T
        else:
            plucker[:9] = _LEVI_CIVITA @ np.where(self._dof_hinge, axis, 0.0).T
            plucker[9:] = np.where(self._dof_hinge, moment, axis).T
        coeff = np.empty((len(geoms), 12))
        np.multiply(points_world[:, :, None], normals[:, None, :], out=coeff[:, :9].reshape(-1, 3, 3))
        coeff[:, 9:] = normals
        return np.asarray((coeff @ plucker) * self._pair_dof_moves[geoms[:, 0], geoms[:, 1]])

    def inequalities(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The prepared rows as ``(G, h)`` with ``G dq <= h``."""
        h = self.gain * self._gap
        # Inside the margin the bound turns negative: move apart by a share of the deficit (at most max_push_m
        # per step), unless pushing is off (the retry when the pushes conflict).
        h = np.maximum(h, -self.max_push_m) if self.push else np.maximum(h, 0.0)
        return self._G, h

    def compute_qp_inequalities(self, configuration: Any, dt: float) -> Any:
        """The prepared rows as a mink constraint (``dt`` unused: the bounds are displacements, whatever the rate)."""
        del configuration, dt
        mink = _import_mink()
        if self.rows == 0:
            return mink.Constraint()
        G, h = self.inequalities()
        return mink.Constraint(G=G, h=h)


class SpeedLimit:
    """Per-joint speed limits as displacement bounds ``|dq| <= scale * v_max * dt`` (jaw frozen).

    Args:
        nv: Degrees of freedom of the IK model.
        dofs: The arm joints' dof indices.
        speed_rad_s: Limits per arm joint, rad/s.
    """

    def __init__(self, nv: int, dofs: NDArray[np.int64], speed_rad_s: ArrayLike) -> None:
        self._select = np.zeros((len(dofs), nv))
        self._select[np.arange(len(dofs)), dofs] = 1.0
        self._G = np.vstack([self._select, -self._select])
        self.speed_rad_s = np.asarray(speed_rad_s, dtype=np.float64)
        #: Share of the speed limits allowed now (the IK slows down near obstacles).
        self.scale = 1.0

    def bounds(self, dt: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The box on the arm joints' displacement, (lower, upper)."""
        band = self.scale * self.speed_rad_s * dt
        return -band, band

    def compute_qp_inequalities(self, configuration: Any, dt: float) -> Any:
        """Symmetric box."""
        mink = _import_mink()
        lower, upper = self.bounds(dt)
        return mink.Constraint(G=self._G, h=np.concatenate([upper, -lower]))


class AccelerationLimit:
    """Bounds the change of the per-step displacement: ``|dq - dq_prev| <= a_max * dt**2`` on the arm joints.

    Args:
        nv: Degrees of freedom of the IK model.
        dofs: The arm joints' dof indices.
        accel_rad_s2: Limits per arm joint, rad/s^2.
    """

    def __init__(self, nv: int, dofs: NDArray[np.int64], accel_rad_s2: ArrayLike) -> None:
        self._select = np.zeros((len(dofs), nv))
        self._select[np.arange(len(dofs)), dofs] = 1.0
        self._G = np.vstack([self._select, -self._select])
        self.accel_rad_s2 = np.asarray(accel_rad_s2, dtype=np.float64)
        self.dq_prev = np.zeros(len(dofs))

    def bounds(self, dt: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The box on the arm joints' displacement, (lower, upper)."""
        band = self.accel_rad_s2 * dt * dt
        return self.dq_prev - band, self.dq_prev + band

    def compute_qp_inequalities(self, configuration: Any, dt: float) -> Any:
        """Box around the previous step."""
        mink = _import_mink()
        lower, upper = self.bounds(dt)
        return mink.Constraint(G=self._G, h=np.concatenate([upper, -lower]))


def _register_limits() -> None:
    mink = _import_mink()
    mink.Limit.register(CollisionLimit)
    mink.Limit.register(AccelerationLimit)
    mink.Limit.register(SpeedLimit)


class CollisionAwareIK:
    """Differential IK of the Spot hand with collision avoidance, on its own model of the robot and scene.

    Args:
        scene: A registered scene name or a :class:`SceneSpec` (the same as the simulation's).
        config: Safety settings (rate, speed and acceleration limits, margins, weights).

    Raises:
        DependencyError: mink, qpsolvers/daqp or MuJoCo are missing.
    """

    def __init__(self, scene: str | SceneSpec = DEFAULT_SCENE, config: SafetyConfig | None = None) -> None:
        mink = _import_mink()
        _register_limits()
        try:
            import daqp
        except ImportError as exc:
            raise DependencyError(f"the daqp QP solver is not available ({exc}); install it with: "
                                  "pip install 'qpsolvers[daqp]'") from exc
        self._mink = mink
        self._daqp_solve = daqp.solve
        self.config = config if config is not None else SafetyConfig()
        cfg = self.config
        self.dt_s = 1.0 / cfg.rate_hz
        self.collision = CollisionModel(scene, contact_distance_m=cfg.detection_distance_m, proxies=True)
        col = self.collision
        model = col.model
        self.configuration = mink.Configuration(model)
        self._q = self.configuration.data.qpos.copy()
        self._measured_data = col._mujoco.MjData(model)
        self.frame_task = mink.FrameTask("hand", "site", position_cost=cfg.position_cost, orientation_cost=0.0,
                                         gain=1.0, lm_damping=1e-3)
        self.posture_task = mink.PostureTask(model, cost=cfg.posture_cost)
        self._posture_q = self._q.copy()
        self._posture_q[col.arm_qadr] = READY_Q_RAD
        self.collision_limit = CollisionLimit(col, cfg.collision_margin_m, cfg.self_collision_margin_m,
                                              cfg.collision_gain)
        self.accel_limit = AccelerationLimit(int(model.nv), col.arm_dofadr, cfg.joint_accel_limits_rad_s2)
        #: mink's joint position limit, the reference of the box the QP below builds itself (tests compare them).
        self._position_limit = mink.ConfigurationLimit(model, gain=POSITION_LIMIT_GAIN)
        self._init_box(model)
        self._speed_limit = SpeedLimit(int(model.nv), col.arm_dofadr, cfg.joint_speed_limits_rad_s)
        #: Share of full speed of the last step (slower near obstacles, see :meth:`speed_scale`).
        self.last_speed_scale = 1.0
        self._se3 = mink.SE3
        self._world_from_body = np.asarray(WORLD_T_BODY.translation, dtype=np.float64)
        self.speed_limits_rad_s = np.asarray(cfg.joint_speed_limits_rad_s, dtype=np.float64)

    # ---- helpers ---------------------------------------------------------------------------------------

    def _init_box(self, model: Any) -> None:
        """Index arrays of the joint position box (mink's ConfigurationLimit for hinge and slide joints)."""
        mujoco = self.collision._mujoco
        scalar = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        for j in range(model.njnt):
            if int(model.jnt_type[j]) not in scalar:
                raise InvalidInputError(f"the IK's QP supports hinge and slide joints only, joint {j} is of type "
                                        f"{int(model.jnt_type[j])}")
        if model.nq != model.nv:
            raise InvalidInputError(f"the IK's QP needs nq == nv, got {model.nq} and {model.nv}")
        limited = [j for j in range(model.njnt) if model.jnt_limited[j]]
        self._box_qadr = np.asarray(model.jnt_qposadr[limited], dtype=np.intp)
        self._box_dof = np.asarray(model.jnt_dofadr[limited], dtype=np.intp)
        self._box_lower = np.asarray(model.jnt_range[limited, 0], dtype=np.float64)
        self._box_upper = np.asarray(model.jnt_range[limited, 1], dtype=np.float64)
        nv = int(model.nv)
        self._free_lb, self._free_ub = np.full(nv, -_QP_INF), np.full(nv, _QP_INF)
        self._box_all = bool(np.array_equal(self._box_qadr, np.arange(nv))
                             and np.array_equal(self._box_dof, self._box_qadr))
        arm = np.asarray(self.collision.arm_dofadr)
        first = int(arm[0])  # a slice where the arm's dofs are contiguous (cheaper than an index array)
        self._arm_dofs: Any = (slice(first, first + len(arm)) if np.array_equal(arm, np.arange(first, first + len(arm)))
                               else arm)
        self._no_lower = np.full(64, -_QP_INF)  # the collision rows' lower bounds (grown on demand)
        self._no_rows = np.zeros((0, nv))
        self._senses = [np.zeros(nv, dtype=np.intc)]  # by constraint count, grown on demand
        self._target_wxyz_xyz = np.zeros(7)
        #: What evaluate() collided last: (qpos bytes, scene version, contact distances); None: nothing reusable.
        self._evaluated: tuple[bytes, int, NDArray[np.float64]] | None = None
        self._loaded: tuple[bytes, int] = (b"", -1)  # joints and scene version _load ran the kinematics for
        self._cost_mode: str | None = None  # the tracking mode the frame task's costs are set for

    def _load(self, q_arm: NDArray[np.float64], jaw_open_fraction: float) -> None:
        col = self.collision
        self._q[col.arm_q] = q_arm
        self._q[col.jaw_qadr] = JAW_OPEN_RAD * min(max(jaw_open_fraction, 0.0), 1.0)
        q_bytes = self._q.tobytes()
        if self._evaluated is not None and self._evaluated[0] != q_bytes:
            self._evaluated = None  # another configuration: the contacts evaluate() left are not its
        loaded = (q_bytes, col.version)  # object poses move static bodies: their kinematics count too
        if loaded == self._loaded and q_bytes == self.configuration.data.qpos.tobytes():
            return  # loaded last (by us, and nothing changed since): the kinematics are current
        self.configuration.update(self._q)
        self._loaded = loaded

    def evaluate(self, q_arm_rad: ArrayLike, jaw_open_fraction: float) -> tuple[CollisionModel, Any]:
        """Load and collide a configuration on the IK's own model; return the model and its data.

        For the safety layer's check of the joints it sends (:meth:`CollisionChecker.check` with ``evaluate``):
        the next :meth:`step` from the same joints and jaw then builds its rows from these contacts instead of
        colliding again.
        """
        self._load(arm_vector(q_arm_rad), jaw_open_fraction)
        data = self.configuration.data
        n = self.collision.collide(data)
        self._evaluated = (self._q.tobytes(), self.collision.version, data.contact.dist[:n].copy())
        return self.collision, data

    def _contacts_current(self) -> bool:
        """Whether the IK data holds evaluate()'s contacts of the configuration loaded now (scene unchanged)."""
        ev = self._evaluated
        if ev is None or ev[0] != self._q.tobytes() or ev[1] != self.collision.version:
            return False
        data = self.configuration.data
        # The contacts themselves, in case anything collided this data since (a cheap fingerprint).
        return int(data.ncon) == len(ev[2]) and bool((data.contact.dist[:len(ev[2])] == ev[2]).all())

    def hand_pose(self, q_arm_rad: ArrayLike, jaw_open_fraction: float = 0.0) -> Pose:
        """Forward kinematics: ``body_T_hand`` for joint angles."""
        rot, p = self.hand_rt(q_arm_rad, jaw_open_fraction)
        return Pose(rot, p)

    def hand_rt(self, q_arm_rad: ArrayLike, jaw_open_fraction: float = 0.0) -> RT:
        """Forward kinematics as (rotation 3x3, position), body frame, without building a :class:`Pose`."""
        self._load(arm_vector(q_arm_rad), jaw_open_fraction)
        return self.collision.hand_rt(self.configuration.data)

    def _set_target(self, target: Pose | RT, mode: str) -> None:
        cfg = self.config
        rot, p_body = (target.rotation, target.translation) if isinstance(target, Pose) else target
        if mode not in TRACKING_MODES:
            raise InvalidInputError(f"unknown tracking mode {mode!r}; choose one of {list(TRACKING_MODES)}")
        if mode == "position":
            # Orientation free: the target keeps the current orientation so the SE(3) error is pure translation.
            rot = self.configuration.data.site_xmat[self.collision.hand_site]
        if mode != self._cost_mode:
            self.frame_task.set_orientation_cost(
                0.0 if mode == "position" else
                [cfg.roll_cost, cfg.pitch_yaw_cost, cfg.pitch_yaw_cost] if mode == "position_roll" else cfg.roll_cost)
            self._cost_mode = mode
        # What SE3.from_rotation_and_translation(SO3.from_matrix(rot), p) builds, without the two objects.
        wxyz_xyz = self._target_wxyz_xyz
        self.collision._mujoco.mju_mat2Quat(wxyz_xyz[:4], np.ascontiguousarray(rot, dtype=np.float64).reshape(9))
        np.add(p_body, self._world_from_body, out=wxyz_xyz[4:])
        self.frame_task.set_target(self._se3(wxyz_xyz=wxyz_xyz))

    def _objective(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The QP's ``(H, c)``: mink's frame-task residual, and the posture task's in closed form.

        mink's ``solve_ik`` stacks the weighted residuals ``W = [W_frame; W_posture]`` and takes ``H = W^T W``,
        ``c = -e^T W``, plus the damping and the Levenberg-Marquardt terms on the diagonal. The posture task's
        Jacobian is the identity (hinge and slide joints, checked at construction) and its error ``q - q*``, so
        its share is ``diag(cost^2)`` and ``-cost * e_posture``.
        """
        w_frame, e_frame, mu_frame = self.frame_task.compute_qp_residual(self.configuration)
        posture = self.posture_task
        cost = posture.cost
        e_posture = cost * (-posture.gain * (self.configuration.data.qpos - posture.target_q))
        mu_posture = posture.lm_damping * float(e_posture @ e_posture)
        H = w_frame.T @ w_frame
        H.flat[:: H.shape[0] + 1] += cost * cost + (self.config.ik_damping + mu_frame + mu_posture)
        return H, -(e_frame @ w_frame) - e_posture * cost

    def _box(self, dt: float, accel: bool) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Lower and upper displacement bounds per dof: the position, speed and (optionally) acceleration boxes."""
        if self._box_all:  # every dof limited, in order: the box is the position limit itself
            q = self.configuration.data.qpos
            lb, ub = POSITION_LIMIT_GAIN * (self._box_lower - q), POSITION_LIMIT_GAIN * (self._box_upper - q)
        else:
            lb, ub = self._free_lb.copy(), self._free_ub.copy()
            q = self.configuration.data.qpos[self._box_qadr]
            lb[self._box_dof] = POSITION_LIMIT_GAIN * (self._box_lower - q)
            ub[self._box_dof] = POSITION_LIMIT_GAIN * (self._box_upper - q)
        arm = self._arm_dofs
        lo, hi = self._speed_limit.bounds(dt)
        if accel:
            lo_a, hi_a = self.accel_limit.bounds(dt)
            lo, hi = np.maximum(lo, lo_a), np.minimum(hi, hi_a)
        lb[arm], ub[arm] = np.maximum(lb[arm], lo), np.minimum(ub[arm], hi)
        return lb, ub

    def _solve(self, objective: tuple[NDArray[np.float64], NDArray[np.float64]], dt: float, *, accel: bool,
               collisions: bool) -> NDArray[np.float64] | None:
        """One QP in the displacement ``dq`` (all dofs); None when infeasible or not finite.

        The boxes go to DAQP as simple bounds, the prepared collision rows (if ``collisions``) as general rows: the
        same problem mink's ``solve_ik`` hands to DAQP through qpsolvers (the boxes there are rows of G; the
        intersection of boxes is the same set), without rebuilding it per limit in Python.
        """
        H, c = objective
        lb, ub = self._box(dt, accel)
        if collisions and self.collision_limit.rows:
            A, h = self.collision_limit.inequalities()
            if len(h) > len(self._no_lower):
                self._no_lower = np.full(2 * len(h), -_QP_INF)
            upper, lower = np.concatenate((ub, h)), np.concatenate((lb, self._no_lower[:len(h)]))
        else:
            A, upper, lower = self._no_rows, ub, lb
        senses = self._senses
        while len(senses) <= len(upper) - len(ub):
            senses.append(np.zeros(len(ub) + len(senses), dtype=np.intc))
        x, _, exitflag, _ = self._daqp_solve(H, c, A, upper, lower, senses[len(upper) - len(ub)])
        if exitflag <= 0:
            return None
        dq = np.asarray(x, dtype=np.float64)
        if not np.isfinite(dq).all():
            return None
        return dq

    def speed_scale(self, clearance_above_margin_m: float) -> float:
        """Share of full speed allowed at this clearance above the margin.

        ``slowdown_min_scale`` at the margin, rising linearly to 1 at ``slowdown_distance_m`` above it: servos lag
        less behind a slow command, so the arm itself, not only its command, stays out of the margin while it
        slides along an obstacle.
        """
        cfg = self.config
        lo = cfg.slowdown_min_scale
        if cfg.slowdown_distance_m <= 0.0:
            return 1.0
        return float(min(1.0, max(lo, lo + (1.0 - lo) * clearance_above_margin_m / cfg.slowdown_distance_m)))

    # ---- API -------------------------------------------------------------------------------------------

    def step(self, q_arm_rad: ArrayLike, jaw_open_fraction: float, body_T_target: Pose | RT,
             mode: str = "position_roll", dq_prev_rad: ArrayLike | None = None, *,
             q_measured_rad: ArrayLike | None = None, jaw_measured_fraction: float | None = None) -> IKStep:
        """One IK step of ``1 / rate_hz`` from ``q_arm_rad`` towards ``body_T_target`` (body frame).

        Args:
            q_arm_rad: Start joints (the last command sent, or the measured joints after a resync).
            jaw_open_fraction: Jaw opening used for the gripper's collision geometry.
            body_T_target: Where the hand should go (already clamped to the workspace and rate-limited): a
                :class:`Pose` or a (rotation 3x3, position) pair in the body frame.
            mode: "position", "position_roll" or "full".
            dq_prev_rad: The previous step (for the acceleration limit); None = at rest.
            q_measured_rad: The robot's measured joints: pairs where the arm is closer than its command get
                the difference as extra margin (servo lag); None = trust the command.
            jaw_measured_fraction: The measured jaw opening (default ``jaw_open_fraction``).

        Raises:
            InvalidInputError: Non-finite joints, a bad mode.
        """
        q = arm_vector(q_arm_rad)
        if not np.isfinite(q).all():
            raise InvalidInputError(f"IK start joints must be finite, got {q.tolist()}")
        col = self.collision
        lim = self.collision_limit
        lim.measured_minima = None
        if q_measured_rad is not None:
            q_meas = arm_vector(q_measured_rad, "q_measured_rad")
            if np.isfinite(q_meas).all():
                jaw = jaw_open_fraction if jaw_measured_fraction is None else jaw_measured_fraction
                col.set_configuration(q_meas, jaw, self._measured_data)
                lim.measure(self._measured_data)
        self._load(q, jaw_open_fraction)
        lim.prepare(self.configuration.data, collide=not self._contacts_current())
        self._speed_limit.scale = self.last_speed_scale = self.speed_scale(lim.clearance_above_margin_m)
        self._set_target(body_T_target, mode)
        self._posture_q[col.jaw_qadr] = self._q[col.jaw_qadr]
        self.posture_task.set_target(self._posture_q)
        self.accel_limit.dq_prev = (np.zeros(NUM_ARM_JOINTS) if dq_prev_rad is None
                                    else np.asarray(dq_prev_rad, dtype=np.float64).reshape(NUM_ARM_JOINTS))
        objective = self._objective()
        relaxed = False
        lim.push = True
        dq = self._solve(objective, self.dt_s, accel=True, collisions=True)
        if dq is None:  # emergency: brake harder than the acceleration limit, then stop pushing apart
            relaxed = True
            dq = self._solve(objective, self.dt_s, accel=False, collisions=True)
            if dq is None:
                lim.push = False
                dq = self._solve(objective, self.dt_s, accel=False, collisions=True)
        if dq is None:
            log.debug("IK: no feasible step (closest %s at %.4f m)", lim.closest, lim.min_distance_m)
            zero = np.zeros(NUM_ARM_JOINTS)
            return IKStep(q.copy(), zero, lim.min_distance_m, lim.closest, lim.rows, False, relaxed)
        # The QP meets its boxes only to the solver's tolerance (about 0.1 % seen): clip onto them exactly
        # (np.minimum(np.maximum()) is what clip computes, without its Python-level dispatch).
        lo, hi = self._speed_limit.bounds(self.dt_s)
        dq_arm = np.minimum(np.maximum(dq[col.arm_dofadr], lo), hi)
        if not relaxed:
            lo, hi = self.accel_limit.bounds(self.dt_s)
            dq_arm = np.minimum(np.maximum(dq_arm, lo), hi)
        return IKStep(q + dq_arm, dq_arm, lim.min_distance_m, lim.closest, lim.rows, True, relaxed)

    def solve(self, body_T_target: Pose, q_init_rad: ArrayLike, jaw_open_fraction: float = 0.0,
              mode: str = "full", *, max_iterations: int = 400, tol_m: float = 1e-3, tol_rad: float = 0.01,
              step_scale: float = 10.0, avoid_collisions: bool = True) -> IKSolution:
        """Iterate the IK to convergence (goals of planned moves, tests); speed limits scaled by ``step_scale``.

        Args:
            body_T_target: Goal hand pose (body frame).
            q_init_rad: Seed joints.
            jaw_open_fraction: Jaw opening for the gripper geometry.
            mode: Tracking mode.
            max_iterations: Iteration cap.
            tol_m: Position tolerance.
            tol_rad: Tolerance of the tracked orientation.
            step_scale: Larger steps than one tick allows (the iterations are not executed motion).
            avoid_collisions: Keep the collision constraints (False: kinematics only; check the result!).

        The wrist (el1 roll, wr0 pitch, wr1 roll) reaches every orientation twice, (a, b, c) and
        (a + pi, -b, c + pi); a descent that a joint limit stops on one branch (wr1 at its limit is the usual
        case) restarts on the other, then from the ready pose. The best result wins.
        """
        q0 = arm_vector(q_init_rad, "q_init_rad").copy()
        if not np.all(np.isfinite(q0)):
            raise InvalidInputError(f"IK seed must be finite, got {q0.tolist()}")
        def descend(seed: NDArray[np.float64]) -> IKSolution:
            return self._descend(body_T_target, seed.copy(), jaw_open_fraction, mode, max_iterations, tol_m,
                                 tol_rad, step_scale, avoid_collisions)

        best = descend(q0)
        if best.converged:
            return best
        for seed in (_other_wrist_branch(np.asarray(best.q_arm_rad), ARM_LOWER_RAD, ARM_UPPER_RAD),
                     np.asarray(READY_Q_RAD, dtype=np.float64)):
            sol = descend(seed)
            if sol.converged:
                return sol
            if sol.position_error_m + 0.1 * sol.rotation_error_rad < \
                    best.position_error_m + 0.1 * best.rotation_error_rad:
                best = sol
        return best

    def _descend(self, body_T_target: Pose, q: NDArray[np.float64], jaw_open_fraction: float, mode: str,
                 max_iterations: int, tol_m: float, tol_rad: float, step_scale: float,
                 avoid_collisions: bool) -> IKSolution:
        col = self.collision
        dt = self.dt_s * step_scale
        err_p = err_r = math.inf
        it = 0
        self.collision_limit.min_distance_m = col.contact_distance_m
        self.collision_limit.measured_minima = None
        self.collision_limit.push = True
        self._speed_limit.scale = 1.0
        for it in range(1, max_iterations + 1):  # noqa: B007 (the count is reported)
            self._load(q, jaw_open_fraction)
            err_p, err_r = tracking_error(col.hand_pose(self.configuration.data), body_T_target, mode)
            if err_p < tol_m and err_r < tol_rad:
                break
            self._set_target(body_T_target, mode)
            self._posture_q[col.jaw_qadr] = self._q[col.jaw_qadr]
            self.posture_task.set_target(self._posture_q)
            if avoid_collisions:
                self.collision_limit.prepare(self.configuration.data)
            dq = self._solve(self._objective(), dt, accel=False, collisions=avoid_collisions)
            if dq is None or float(np.max(np.abs(dq))) < 1e-7:
                break
            q = q + dq[col.arm_dofadr]
        q.setflags(write=False)
        return IKSolution(q, bool(err_p < tol_m and err_r < tol_rad), err_p, err_r, it,
                          self.collision_limit.min_distance_m)

    def set_object_pose(self, name: str, body_T_object: Pose) -> None:
        """Move an object in the IK's model (body frame)."""
        self.collision.set_object_pose(name, body_T_object)

    def set_excluded_objects(self, names: tuple[str, ...]) -> None:
        """Objects the arm may touch (grasp target, held object)."""
        self.collision.set_excluded_objects(names)


__all__ = [
    "RT",
    "TRACKING_MODES",
    "AccelerationLimit",
    "CollisionAwareIK",
    "CollisionLimit",
    "IKSolution",
    "IKStep",
    "tracking_error",
]
