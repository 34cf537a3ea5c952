"""The collision model of the robot in its scene, and the checker every command passes before it is sent.

:class:`CollisionModel` compiles its own MuJoCo model from the same :class:`~camteleop.robots.scenes.SceneSpec`
as the simulation (so it works the same beside a real Spot, fed with measured joints): the arm, the gripper with
its jaw, the body and legs, the floor, the obstacles, and the objects as static bodies whose poses the caller
updates. Only the pairs that matter generate contacts:

* arm and gripper against body, legs, environment and objects (contype/conaffinity rewritten so that nothing
  else touches: objects resting on the table, feet on the floor are not "collisions");
* the arm's own non-adjacent links (:data:`~camteleop.robots.spot_model.ARM_SELF_COLLISION_PAIRS`, explicit
  MuJoCo pairs: the physics ignores them).

The shoulder housing is a capsule on the sh0 axis, so its distance to anything static never changes; it only
takes part in the self-collision pairs (otherwise its constant 13 mm gap to the body would count as a violation).

Every collision geom gets half the model's contact distance as its MuJoCo margin (MuJoCo adds the margins of a
pair's two geoms), so one ``mj_collision`` call (C broadphase and narrowphase) returns every pair closer than that
distance with its signed distance, points and normal. The IK model adds sphere proxies at both ends of every arm
and gripper capsule: a capsule lying flat against a box has one closest point that jumps between its ends, the end
spheres constrain both.

Frames: poses in and out are in the Spot ``body`` frame; the model's world frame has the floor at z = 0 and the
body frame at :data:`~camteleop.robots.spot_model.WORLD_T_BODY`. Units: metres, radians.
"""

from __future__ import annotations

import logging
import math
import operator
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from camteleop.errors import InvalidInputError
from camteleop.geometry import Pose
from camteleop.mjrender import import_mujoco
from camteleop.robots.base import ARM_JOINT_NAMES, JAW_OPEN_RAD, NUM_ARM_JOINTS, SPOT_JAW_JOINT
from camteleop.robots.scenes import DEFAULT_SCENE, SceneSpec, build_xml, get_scene
from camteleop.robots.spot_model import ARM_SELF_COLLISION_PAIRS, BODY_HEIGHT_M, COLLISION_BITS, WORLD_T_BODY

log = logging.getLogger(__name__)

_ARM_SHAPE = (NUM_ARM_JOINTS,)
_FLOAT64 = np.dtype(np.float64)  # numpy's own descriptor: ``a.dtype is _FLOAT64`` for native float64 arrays
#: Smallest MuJoCo margin of the checker's lean model (it needs a positive one); closer contacts are judged exactly.
_MIN_CONTACT_M = 1e-4
#: A pair already inside its margin may get this much closer in a move that backs away (numerical noise), metres.
BACK_AWAY_TOL_M = 1e-6

_MOVING_BITS = (COLLISION_BITS["arm"], COLLISION_BITS["gripper"])
_MOVING_MASK = COLLISION_BITS["arm"] | COLLISION_BITS["gripper"]
_STATIC_MASK = sum(COLLISION_BITS.values()) & ~_MOVING_MASK
#: Geoms that only take part in self-collision pairs (see the module docstring).
SELF_ONLY_GEOMS = ("arm_sh0_housing",)
PROXY_SUFFIX = "_proxy"


def arm_vector(q_arm_rad: ArrayLike, name: str = "q_arm_rad") -> NDArray[np.float64]:
    """Six joint angles as a float array; NaN and inf are kept (callers reject them), wrong shapes raise."""
    try:
        q = np.asarray(q_arm_rad, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be {NUM_ARM_JOINTS} joint angles (radians), got {q_arm_rad!r}") \
            from None
    if q.shape != (NUM_ARM_JOINTS,):
        raise InvalidInputError(f"{name} must hold {NUM_ARM_JOINTS} joint angles {ARM_JOINT_NAMES}, got {q.size}")
    return q


class CollisionModel:
    """A compiled robot + scene model that reports every relevant pair closer than ``contact_distance_m``.

    Args:
        scene: A registered scene name or a :class:`SceneSpec` (the same one the simulation uses).
        contact_distance_m: Pairs closer than this generate contacts (MuJoCo geom margin), metres.
        proxies: Add sphere proxies at the ends of the arm and gripper capsules (for the IK).
        self_contact_distance_m: The same for the arm's own link pairs (default: ``contact_distance_m``), metres.

    Raises:
        ConfigError: Unknown scene.
        InvalidInputError: Bad contact distance.
        DependencyError: MuJoCo is missing.
    """

    def __init__(self, scene: str | SceneSpec = DEFAULT_SCENE, *, contact_distance_m: float = 0.05,
                 proxies: bool = False, self_contact_distance_m: float | None = None) -> None:
        self_distance = contact_distance_m if self_contact_distance_m is None else self_contact_distance_m
        for name, value in (("contact_distance_m", contact_distance_m), ("self_contact_distance_m", self_distance)):
            if not (math.isfinite(value) and 0.0 < value <= 1.0):
                raise InvalidInputError(f"{name} must be in (0, 1] m, got {value}")
        mujoco = import_mujoco()
        self._mujoco = mujoco
        self.scene: SceneSpec = get_scene(scene) if isinstance(scene, str) else scene
        self.contact_distance_m = float(contact_distance_m)
        self.self_contact_distance_m = float(self_distance)
        self.model: Any = self._compile(mujoco, proxies)
        self.data: Any = mujoco.MjData(self.model)
        m = self.model
        self.arm_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in ARM_JOINT_NAMES])
        #: Index of the arm joints into ``qpos``: a slice when they are contiguous (it writes faster than an index
        #: array; the arm joints come first in the model).
        first = int(self.arm_qadr[0])
        contiguous = bool(np.array_equal(self.arm_qadr, np.arange(first, first + NUM_ARM_JOINTS)))
        self.arm_q: Any = slice(first, first + NUM_ARM_JOINTS) if contiguous else self.arm_qadr
        self.arm_dofadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in ARM_JOINT_NAMES])
        self.jaw_qadr = int(m.jnt_qposadr[m.joint(SPOT_JAW_JOINT.name).id])
        self.jaw_dofadr = int(m.jnt_dofadr[m.joint(SPOT_JAW_JOINT.name).id])
        self.hand_site = int(m.site("hand").id)
        self.geom_names: tuple[str, ...] = tuple(
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}" for g in range(m.ngeom))
        #: Per geom: True for arm and gripper geoms (and their proxies).
        self.geom_moving = np.array([int(c) in _MOVING_BITS or n in SELF_ONLY_GEOMS
                                     for c, n in zip(m.geom_contype, self.geom_names, strict=True)])
        #: Per geom: its body id, and whether that body moves with the arm (has joints above it).
        self.geom_body = np.asarray(m.geom_bodyid, dtype=np.int64)
        self.body_static = np.asarray(m.body_weldid, dtype=np.int64)[self.geom_body] == 0
        self._object_body = {o.name: int(m.body(o.body_name).id) for o in self.scene.objects}
        self._object_geoms = {o.name: np.flatnonzero(self.geom_body == b) for o, b in
                              zip(self.scene.objects, self._object_body.values(), strict=True)}
        self._object_types = {name: (m.geom_contype[g].copy(), m.geom_conaffinity[g].copy())
                              for name, g in self._object_geoms.items()}
        self._excluded: frozenset[str] = frozenset()
        #: Counts changes of the scene (object poses, allowed contacts): contacts computed before are stale.
        self.version = 0
        self._scene_state: tuple[int, tuple[frozenset[str], bytes]] | None = None  # (version, scene_state())
        g = np.arange(m.ngeom)
        #: Per geom pair ``[g1, g2]``: one key for both orders, ``min(g1, g2) * ngeom + max(g1, g2)``.
        self.pair_key = np.minimum.outer(g, g) * int(m.ngeom) + np.maximum.outer(g, g)
        #: Per geom pair: both geoms move with the arm (a self-collision pair).
        self.pair_self = np.logical_and.outer(self.geom_moving, self.geom_moving)
        self.set_configuration(np.zeros(NUM_ARM_JOINTS), 0.0)

    def _compile(self, mujoco: Any, proxies: bool) -> Any:
        spec = mujoco.MjSpec.from_string(build_xml(self.scene, camera_width=16, camera_height=16))
        for joint in list(spec.joints):
            if joint.type == mujoco.mjtJoint.mjJNT_FREE:
                spec.delete(joint)  # objects become static bodies placed by set_object_pose
        for actuator in list(spec.actuators):
            spec.delete(actuator)
        # A pair's margin is the sum of its geoms' (MuJoCo 4.0): half each, or twice the contacts to compute.
        margin = self.contact_distance_m / 2.0
        for geom in list(spec.geoms):
            if geom.contype == 0 and geom.conaffinity == 0:
                spec.delete(geom)  # visual only
                continue
            if geom.name in SELF_ONLY_GEOMS:
                geom.contype = geom.conaffinity = 0
            elif int(geom.contype) in _MOVING_BITS:
                geom.conaffinity = _STATIC_MASK
            else:
                geom.conaffinity = _MOVING_MASK
            geom.margin = margin
            geom.gap = 0.0
        if proxies:
            first = spec.compile()
            for geom in list(spec.geoms):
                if int(geom.contype) not in _MOVING_BITS or geom.type != mujoco.mjtGeom.mjGEOM_CAPSULE:
                    continue
                gid = first.geom(geom.name).id
                rot = np.zeros(9)
                mujoco.mju_quat2Mat(rot, first.geom_quat[gid])
                axis = rot.reshape(3, 3)[:, 2]
                radius, half = float(first.geom_size[gid][0]), float(first.geom_size[gid][1])
                for end, sign in (("a", -1.0), ("b", 1.0)):
                    geom.parent.add_geom(name=f"{geom.name}{PROXY_SUFFIX}_{end}", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                                         size=[radius, 0.0, 0.0], pos=first.geom_pos[gid] + sign * half * axis,
                                         contype=geom.contype, conaffinity=geom.conaffinity, margin=margin,
                                         group=5, density=0.0)
        for name1, name2 in ARM_SELF_COLLISION_PAIRS:
            spec.add_pair(geomname1=name1, geomname2=name2, margin=self.self_contact_distance_m, gap=0.0)
        return spec.compile()

    # ---- scene state -----------------------------------------------------------------------------------

    @property
    def object_names(self) -> tuple[str, ...]:
        """The scene's objects (bodies ``obj_<name>``)."""
        return tuple(self._object_body)

    def _object_key(self, name: str) -> str:
        key = name[4:] if name.startswith("obj_") else name
        if key not in self._object_body:
            raise InvalidInputError(f"no object {name!r} in scene {self.scene.name!r}; objects: "
                                    f"{list(self._object_body)}")
        return key

    def set_object_pose(self, name: str, body_T_object: Pose) -> None:
        """Move an object (``body_T_object``: origin at the centre of its base, body frame)."""
        key = self._object_key(name)
        b = self._object_body[key]
        quat = np.zeros(4)
        self._mujoco.mju_mat2Quat(quat, np.ascontiguousarray(body_T_object.rotation).reshape(9))
        self.model.body_pos[b] = np.add(body_T_object.translation, (0.0, 0.0, BODY_HEIGHT_M))
        self.model.body_quat[b] = quat
        self.version += 1

    def object_pose(self, name: str) -> Pose:
        """``body_T_object`` as this model has it."""
        b = self._object_body[self._object_key(name)]
        rot = np.zeros(9)
        self._mujoco.mju_quat2Mat(rot, self.model.body_quat[b])
        return Pose(rot.reshape(3, 3), self.model.body_pos[b] - (0.0, 0.0, BODY_HEIGHT_M))

    @property
    def excluded_objects(self) -> frozenset[str]:
        """Objects the arm may touch (the grasp target, the held object)."""
        return self._excluded

    def scene_state(self) -> tuple[frozenset[str], bytes]:
        """What can change in the scene: the excluded objects and the objects' poses (to compare two models)."""
        cached = self._scene_state
        if cached is not None and cached[0] == self.version:  # both setters below count the version
            return cached[1]
        bodies = list(self._object_body.values())
        state = self._excluded, self.model.body_pos[bodies].tobytes() + self.model.body_quat[bodies].tobytes()
        self._scene_state = (self.version, state)
        return state

    def set_excluded_objects(self, names: Iterable[str]) -> None:
        """Let the arm touch these objects (their contacts are switched off); all others are obstacles."""
        keys = frozenset(self._object_key(n) for n in names)
        for name, geoms in self._object_geoms.items():
            contype, conaffinity = self._object_types[name]
            off = name in keys
            self.model.geom_contype[geoms] = 0 if off else contype
            self.model.geom_conaffinity[geoms] = 0 if off else conaffinity
        self._excluded = keys
        self.version += 1

    # ---- queries ---------------------------------------------------------------------------------------

    def set_configuration(self, q_arm_rad: NDArray[np.float64], jaw_open_fraction: float,
                          data: Any = None) -> None:
        """Write joints into ``data`` (default: this model's) and run the kinematics (no collision yet)."""
        d = self.data if data is None else data
        d.qpos[self.arm_q] = q_arm_rad
        d.qpos[self.jaw_qadr] = JAW_OPEN_RAD * min(max(jaw_open_fraction, 0.0), 1.0)
        self._mujoco.mj_kinematics(self.model, d)

    def collide(self, data: Any = None) -> int:
        """Run MuJoCo's collision detection on ``data`` (kinematics must be current); return the contact count."""
        d = self.data if data is None else data
        self._mujoco.mj_collision(self.model, d)
        return int(d.ncon)

    def hand_pose(self, data: Any = None) -> Pose:
        """``body_T_hand`` from ``data`` (kinematics must be current)."""
        return Pose(*self.hand_rt(data))

    def hand_rt(self, data: Any = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``body_T_hand`` as (rotation 3x3, position) copies, without building a :class:`Pose`."""
        d = self.data if data is None else data
        return (d.site_xmat[self.hand_site].reshape(3, 3).copy(),
                d.site_xpos[self.hand_site] - WORLD_T_BODY.translation)  # an array: no tuple conversion

    def pair_name(self, geom1: int, geom2: int) -> tuple[str, str]:
        """Geom names of a contact, proxies reported as their capsule."""
        def base(g: int) -> str:
            name = self.geom_names[g]
            cut = name.find(PROXY_SUFFIX)
            return name if cut < 0 else name[:cut]
        return base(geom1), base(geom2)

    def is_self_pair(self, geom1: int, geom2: int) -> bool:
        """Both geoms move with the arm (a self-collision pair)."""
        return bool(self.geom_moving[geom1] and self.geom_moving[geom2])


@dataclass(frozen=True)
class CollisionReport:
    """The verdict on one configuration.

    Attributes:
        ok: Finite, within the joint limits, and every relevant pair at least its margin apart.
        min_distance_m: Smallest signed distance found (negative: penetration), capped at the checker's
            report distance; NaN for a non-finite configuration.
        closest: Geom names of the pair closest to its margin, or None when nothing is within the report distance.
        reason: Why it failed ("" when ok; for ``backing_away``: which pairs are inside their margins).
        backing_away: Accepted although pairs are inside their margins: the configuration moved from was
            already there, and none of them gets closer (see :meth:`CollisionChecker.check_move`).
    """

    ok: bool
    min_distance_m: float
    closest: tuple[str, str] | None = None
    reason: str = ""
    backing_away: bool = False


class CollisionChecker:
    """Checks joint configurations against the scene with a safety margin (MuJoCo contacts with margins).

    Args:
        scene: A registered scene name or a :class:`SceneSpec`.
        margin_m: Configurations with any relevant pair closer than this are rejected, metres.
        report_distance_m: Distances are measured up to this (a clearance beyond it reads as this value).
        self_margin_m: The margin between the arm's own links (default: ``margin_m``), metres.
    """

    def __init__(self, scene: str | SceneSpec = DEFAULT_SCENE, *, margin_m: float = 0.01,
                 report_distance_m: float = 0.05, self_margin_m: float | None = None) -> None:
        self_margin = margin_m if self_margin_m is None else self_margin_m
        for name, value in (("margin_m", margin_m), ("self_margin_m", self_margin)):
            if not (math.isfinite(value) and 0.0 <= value < report_distance_m):
                raise InvalidInputError(f"{name} must be in [0, report_distance_m={report_distance_m}), got {value}")
        self.margin_m = float(margin_m)
        self.self_margin_m = float(self_margin)
        self.report_distance_m = float(report_distance_m)
        self.collision = CollisionModel(scene, contact_distance_m=report_distance_m, proxies=False)
        # A second model whose contacts start at the margins (the environment's on the geoms, the arm's own on
        # its link pairs): the yes/no check skips the narrowphase of every pair that is merely near, and a
        # configuration without a single contact is clear (the planner calls it thousands of times per plan).
        self._fast = CollisionModel(self.collision.scene, contact_distance_m=max(margin_m, _MIN_CONTACT_M),
                                    self_contact_distance_m=max(self_margin, _MIN_CONTACT_M), proxies=False)
        self._fast_data = self._fast.data
        self._lower = self.collision.model.jnt_range[self.collision.arm_qadr, 0].copy()
        self._upper = self.collision.model.jnt_range[self.collision.arm_qadr, 1].copy()
        self._lower_tol, self._upper_tol = self._lower - 1e-9, self._upper + 1e-9
        # Python floats: six comparisons in Python cost less than the numpy calls for a (6,) array.
        self._lower_list, self._upper_list = self._lower_tol.tolist(), self._upper_tol.tolist()
        # The same per joint, interleaved (lower, upper, lower, upper, ...) for is_valid's chained comparisons.
        self._limits_flat = tuple(x for pair in zip(self._lower_list, self._upper_list, strict=True) for x in pair)
        if len(self._limits_flat) != 12:
            raise InvalidInputError(f"the collision checker supports {NUM_ARM_JOINTS} arm joints, got "
                                    f"{len(self._lower_list)}")
        self._model = self.collision.model
        self._fast_model = self._fast.model
        self._fast_qpos_arm = self._fast_data.qpos[self._fast.arm_q]  # a view when the arm joints are contiguous
        if not np.shares_memory(self._fast_qpos_arm, self._fast_data.qpos):
            self._fast_qpos_arm = None
        self._fast_jaw = math.nan  # jaw opening the fast model has (NaN: not set)
        self._mj_collision = self.collision._mujoco.mj_collision
        self._mj_kinematics = self.collision._mujoco.mj_kinematics
        self.checks = 0

    @property
    def scene(self) -> SceneSpec:
        """The scene the checker models."""
        return self.collision.scene

    def _slack(self, contact: Any, n: int, collision: CollisionModel | None = None) -> NDArray[np.float64]:
        """Each contact's distance minus its margin (negative: too close); geoms of ``collision`` (default: ours)."""
        dist = contact.dist[:n]
        if self.self_margin_m == self.margin_m:
            return np.asarray(dist - self.margin_m)
        geom = contact.geom[:n]
        moving = (self.collision if collision is None else collision).geom_moving
        own = moving[geom[:, 0]] & moving[geom[:, 1]]
        return np.asarray(dist - np.where(own, self.self_margin_m, self.margin_m))

    def _worst_contact(self, collision: CollisionModel | None = None, data: Any = None) -> tuple[float, int, bool]:
        """Smallest distance (capped), the index of the contact closest to its margin (-1: none), and the verdict.

        Collides our model's data; or judges the contacts ``data`` of ``collision`` already holds.
        """
        if data is None:
            d = self.collision.data
            self._mj_collision(self._model, d)
        else:
            d = data
        n = d.ncon
        if n == 0:
            return self.report_distance_m, -1, True
        contact = d.contact
        if self.self_margin_m == self.margin_m:  # one margin: the closest contact is the one closest to it
            dist = contact.dist[:n]
            i = int(dist.argmin())
            closest = float(dist[i])
            return min(closest, self.report_distance_m), i, closest >= self.margin_m
        slack = self._slack(contact, n, collision)
        i = int(slack.argmin())
        return min(float(contact.dist[:n].min()), self.report_distance_m), i, bool(slack[i] >= 0.0)

    def _within_limits(self, q: NDArray[np.float64]) -> bool:
        # False for NaN too (comparisons with NaN are False).
        return bool(((q >= self._lower_tol) & (q <= self._upper_tol)).all())

    def distance(self, q_arm_rad: ArrayLike, jaw_open_fraction: float) -> float:
        """Smallest relevant distance (capped at the report distance); NaN for a non-finite input."""
        q = arm_vector(q_arm_rad)
        if not (np.all(np.isfinite(q)) and math.isfinite(jaw_open_fraction)):
            return math.nan
        self.checks += 1
        self.collision.set_configuration(q, jaw_open_fraction)
        return self._worst_contact()[0]

    def is_valid(self, q_arm_rad: ArrayLike, jaw_open_fraction: float) -> bool:
        """Fast verdict (the planner's validity checker): finite, within limits, clear by the margin.

        The same verdict as :meth:`check`'s ``ok``, from the lean model whose contacts start at the margins.
        """
        q = (q_arm_rad if type(q_arm_rad) is np.ndarray and q_arm_rad.dtype is _FLOAT64
             and q_arm_rad.shape == _ARM_SHAPE else arm_vector(q_arm_rad))
        q0, q1, q2, q3, q4, q5 = q.tolist()
        lo0, hi0, lo1, hi1, lo2, hi2, lo3, hi3, lo4, hi4, lo5, hi5 = self._limits_flat
        # False for NaN too (comparisons with NaN are False); unrolled: the planner calls this thousands of times.
        if not (lo0 <= q0 <= hi0 and lo1 <= q1 <= hi1 and lo2 <= q2 <= hi2 and lo3 <= q3 <= hi3
                and lo4 <= q4 <= hi4 and lo5 <= q5 <= hi5 and math.isfinite(jaw_open_fraction)):
            return False
        self.checks += 1
        d = self._fast_data
        if self._fast_qpos_arm is None:
            d.qpos[self._fast.arm_qadr] = q
        else:
            self._fast_qpos_arm[:] = q
        if jaw_open_fraction != self._fast_jaw:
            d.qpos[self._fast.jaw_qadr] = JAW_OPEN_RAD * min(max(jaw_open_fraction, 0.0), 1.0)
            self._fast_jaw = jaw_open_fraction
        model = self._fast_model
        self._mj_kinematics(model, d)
        self._mj_collision(model, d)
        n = d.ncon
        if n == 0:
            return True
        # Every contact of the lean model is within its margin or at it (MuJoCo reports dist <= margin): judge
        # the few there are exactly, like check() does (dist >= margin is dist - margin >= 0 in floating point;
        # the ufunc's reduce propagates NaN as .min() does, without its Python wrapper).
        if self.self_margin_m == self.margin_m:
            return bool(np.minimum.reduce(d.contact.dist[:n]) >= self.margin_m)
        return bool(np.minimum.reduce(self._slack(d.contact, n)) >= 0.0)

    def can_judge(self, collision: CollisionModel) -> bool:
        """Whether :meth:`check` may judge the contacts of ``collision`` instead of colliding its own model.

        True for a model of the same scene (proxies allowed: spheres inside the capsules only add contacts that
        are no closer) whose contacts reach at least the report distance.
        """
        return (collision.scene == self.collision.scene
                and collision.contact_distance_m >= self.report_distance_m
                and collision.self_contact_distance_m >= self.report_distance_m
                and set(self.collision.geom_names) <= set(collision.geom_names))

    def check(self, q_arm_rad: ArrayLike, jaw_open_fraction: float, *,
              evaluate: Callable[[NDArray[np.float64], float], tuple[CollisionModel, Any]] | None = None,
              ) -> CollisionReport:
        """Full verdict with the closest pair and the reason for a rejection.

        Args:
            q_arm_rad: The joints.
            jaw_open_fraction: The jaw opening.
            evaluate: Instead of our own model: loads and collides the configuration on another model that
                :meth:`can_judge` accepts (the IK's, whose next step from this configuration reuses the contacts)
                and returns it and its data. The same margins judge the contacts.
        """
        q = arm_vector(q_arm_rad)
        v = q.tolist()
        if not (all(map(math.isfinite, v)) and math.isfinite(jaw_open_fraction)):
            return CollisionReport(False, math.nan, None, f"non-finite joints {v}")
        if not (all(map(operator.le, self._lower_list, v)) and all(map(operator.le, v, self._upper_list))):
            names = [n for n, v, lo, hi in zip(ARM_JOINT_NAMES, q, self._lower, self._upper, strict=True)
                     if not lo - 1e-9 <= v <= hi + 1e-9]
            return CollisionReport(False, math.nan, None, f"outside the joint limits: {names}")
        self.checks += 1
        if evaluate is None:
            col: CollisionModel = self.collision
            col.set_configuration(q, jaw_open_fraction)
            dist, i, ok = self._worst_contact()
            data = col.data
        else:
            col, data = evaluate(q, jaw_open_fraction)
            if col.scene_state() != self.collision.scene_state():
                # The other model's objects are not ours (moved on one model only): judge on our own.
                log.warning("collision check: the evaluating model's objects differ from the checker's; "
                            "checking on the checker's model")
                col = self.collision
                col.set_configuration(q, jaw_open_fraction)
                dist, i, ok = self._worst_contact()
                data = col.data
            else:
                dist, i, ok = self._worst_contact(col, data)
        if i < 0:
            return CollisionReport(True, dist)
        c = data.contact
        g1, g2 = int(c.geom[i][0]), int(c.geom[i][1])
        pair = col.pair_name(g1, g2)
        if not ok:
            gap = float(c.dist[i])
            margin = self.self_margin_m if col.is_self_pair(g1, g2) else self.margin_m
            what = "penetrates" if gap < 0 else "is too close to"
            return CollisionReport(False, dist, pair, f"{pair[0]} {what} {pair[1]} ({gap * 1000:.1f} mm, "
                                                      f"margin {margin * 1000:.0f} mm)")
        return CollisionReport(True, dist, pair)

    def pair_slack(self, q_arm_rad: ArrayLike, jaw_open_fraction: float) -> dict[int, float]:
        """Per geom pair within the report distance: its distance minus its margin (negative: too close), metres.

        Computed on the checker's own model; keyed by :attr:`CollisionModel.pair_key`, the smallest slack of a
        pair's contacts.
        """
        col = self.collision
        col.set_configuration(arm_vector(q_arm_rad), jaw_open_fraction)
        d = col.data
        self._mj_collision(self._model, d)
        n = d.ncon
        if n == 0:
            return {}
        geom = d.contact.geom[:n]
        out: dict[int, float] = {}
        for key, slack in zip(col.pair_key[geom[:, 0], geom[:, 1]].tolist(), self._slack(d.contact, n).tolist(),
                              strict=True):
            if slack < out.get(key, math.inf):
                out[key] = slack
        return out

    def check_move(self, q_from_rad: ArrayLike, jaw_from: float, report: CollisionReport, q_to_rad: ArrayLike,
                   jaw_to: float) -> CollisionReport:
        """Re-judge a failed ``report`` on ``q_to``: a way out for an arm that is already too close.

        Something can come inside the margin without the arm moving there (an object pushed or dropped against
        the gripper, an arm moved by hand). Refusing every move would freeze the arm in that state, so a move is
        accepted when ``q_from`` (the configuration last sent) was already inside a margin, no pair that is
        inside its margin at ``q_to`` gets closer than it was at ``q_from`` (within 1 um), and no other pair
        comes inside its margin. Non-finite joints and joint limits stay refusals.

        Args:
            q_from_rad: The configuration moved from.
            jaw_from: Its jaw opening.
            report: :meth:`check`'s verdict on ``q_to``.
            q_to_rad: The configuration moved to.
            jaw_to: Its jaw opening.

        Returns:
            ``report`` unchanged, or an accepted report with ``backing_away`` set.
        """
        if report.ok or report.closest is None or not math.isfinite(report.min_distance_m):
            return report
        before = self.pair_slack(q_from_rad, jaw_from)
        if not before or min(before.values()) >= 0.0:
            return report
        after = self.pair_slack(q_to_rad, jaw_to)
        inside = {key: slack for key, slack in after.items() if slack < 0.0}
        for key, slack in inside.items():
            if slack < before.get(key, math.inf) - BACK_AWAY_TOL_M:
                return report
        ngeom = int(self._model.ngeom)
        names = ", ".join("{}-{} {:.1f} mm".format(*self.collision.pair_name(*divmod(key, ngeom)), -slack * 1000)
                          for key, slack in inside.items())
        return CollisionReport(True, report.min_distance_m, report.closest,
                               f"backing away: inside the margin by {names}", backing_away=True)

    def check_segment(self, q_from: ArrayLike, q_to: ArrayLike, jaw_open_fraction: float,
                      max_step_rad: float = 0.01) -> CollisionReport:
        """Check a straight joint-space segment densely (steps of at most ``max_step_rad`` per joint)."""
        a, b = arm_vector(q_from, "q_from"), arm_vector(q_to, "q_to")
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            return CollisionReport(False, math.nan, None, "non-finite joints")
        n = max(1, math.ceil(float(np.max(np.abs(b - a))) / max_step_rad))
        worst = CollisionReport(True, self.report_distance_m)
        for k in range(1, n + 1):
            report = self.check(a + (b - a) * (k / n), jaw_open_fraction)
            if not report.ok:
                return report
            if report.min_distance_m < worst.min_distance_m:
                worst = report
        return worst

    def hand_pose(self) -> Pose:
        """``body_T_hand`` of the configuration checked last."""
        return self.collision.hand_pose()

    def hand_rt(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``body_T_hand`` of the configuration checked last, as (rotation, position) arrays."""
        return self.collision.hand_rt()

    def set_object_pose(self, name: str, body_T_object: Pose) -> None:
        """Move an object (body frame)."""
        self.collision.set_object_pose(name, body_T_object)
        self._fast.set_object_pose(name, body_T_object)

    def set_excluded_objects(self, names: Iterable[str]) -> None:
        """Objects the arm may touch (grasp target, held object)."""
        names = tuple(names)
        self.collision.set_excluded_objects(names)
        self._fast.set_excluded_objects(names)

    @property
    def excluded_objects(self) -> frozenset[str]:
        """Objects the arm may touch."""
        return self.collision.excluded_objects


__all__ = [
    "PROXY_SUFFIX",
    "SELF_ONLY_GEOMS",
    "CollisionChecker",
    "CollisionModel",
    "CollisionReport",
    "arm_vector",
]
