"""MJCF of a Spot with its arm, generated from the joint table (primitives only, no meshes).

World frame: z up, floor at z = 0, origin under the body centre. The Spot ``body`` frame is a static body
0.52 m above the floor (standing height), so ``world_T_body`` is a fixed translation (:data:`WORLD_T_BODY`).

Collision design (for the physics here and for the collision-aware IK later):

* Every collision geom is a capsule or sphere on the arm and gripper (boxes chatter in mink's collision
  limit); the body is one box, the legs capsules.
* Geom names start with their group's prefix (:data:`GROUP_PREFIX`) and every geom's ``contype`` is its
  group's bit (:data:`COLLISION_BITS`): :func:`geom_names` lists a group's geoms from a compiled model.
* Physics contacts: arm and gripper touch body, legs, environment and objects; objects touch everything;
  arm-vs-arm and arm-vs-gripper contacts are off in the physics (the safety layer must check them, see
  :data:`IK_COLLISION_GROUP_PAIRS` and :data:`ARM_SELF_COLLISION_PAIRS`).

Actuators: one position servo per arm joint (gains :data:`ARM_KP`, forces limited to the joint table's
efforts) with gravity compensation (as Spot's arm controller has), and a position servo on the jaw whose
torque is capped at :data:`JAW_GRIP_TORQUE_NM` so it grips without crushing (the jaw joint's own limit is
the table's 15.3 N m).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from camteleop.errors import InvalidInputError
from camteleop.geometry import Pose
from camteleop.robots.base import (
    HAND_OFFSET_FROM_WR1_M,
    SPOT_ARM_JOINTS,
    SPOT_JAW_JOINT,
    JointSpec,
)

#: Height of the body frame above the floor when standing, metres.
BODY_HEIGHT_M = 0.52
#: The (fixed) pose of the Spot body frame in the world frame.
WORLD_T_BODY = Pose(translation=np.array([0.0, 0.0, BODY_HEIGHT_M]))

#: Collision group bits (MuJoCo ``contype``); a geom's group is the bit set in its contype.
COLLISION_BITS: dict[str, int] = {
    "arm": 1, "gripper": 2, "body": 4, "legs": 8, "environment": 16, "objects": 32,
}
#: Geom name prefix of each group.
GROUP_PREFIX: dict[str, str] = {
    "arm": "arm_", "gripper": "gripper_", "body": "body_", "legs": "leg_", "environment": "env_", "objects": "obj_",
}
_B = COLLISION_BITS
# Which groups each group touches in the physics (kept symmetric).
_TOUCHES: dict[str, int] = {
    "arm": _B["body"] | _B["legs"] | _B["environment"] | _B["objects"],
    "gripper": _B["body"] | _B["legs"] | _B["environment"] | _B["objects"],
    "body": _B["arm"] | _B["gripper"] | _B["objects"],
    "legs": _B["arm"] | _B["gripper"] | _B["objects"],
    "environment": _B["arm"] | _B["gripper"] | _B["objects"],
    "objects": sum(_B.values()),
}
#: MJCF default class of each group (geoms take ``class="..."``).
GROUP_CLASS: dict[str, str] = {
    "arm": "arm", "gripper": "gripper", "body": "body", "legs": "legs", "environment": "env", "objects": "obj",
}

#: Group pairs a collision-aware IK should keep apart (the target object is usually excluded from "objects").
IK_COLLISION_GROUP_PAIRS: tuple[tuple[str, str], ...] = (
    ("gripper", "body"), ("gripper", "legs"), ("gripper", "environment"), ("gripper", "objects"),
    ("arm", "body"), ("arm", "legs"), ("arm", "environment"), ("arm", "objects"),
)
#: Arm self-collision geom pairs (non-adjacent links) that the physics does not check.
ARM_SELF_COLLISION_PAIRS: tuple[tuple[str, str], ...] = (
    ("gripper_palm", "arm_upper"), ("gripper_palm", "arm_sh0_housing"),
    ("gripper_fixed_jaw", "arm_upper"), ("gripper_fixed_jaw", "arm_sh0_housing"),
    ("gripper_jaw", "arm_upper"), ("gripper_jaw", "arm_sh0_housing"),
    ("arm_wrist", "arm_upper"), ("arm_wrist", "arm_sh0_housing"),
    ("arm_forearm", "arm_upper"), ("arm_forearm", "arm_sh0_housing"),
)

#: Joint damping, N m s / rad (sh0 ... wr1; near critical or above with the gains and the arm's inertia).
ARM_DAMPING: tuple[float, ...] = (60.0, 80.0, 36.0, 9.0, 9.0, 6.0)
#: How far every arm servo trails a steady ramp, seconds (damping / gain). The same for all six joints, so a
#: lagging arm stays on the joint path it was sent along instead of cutting its corners into the margin (with
#: 0.03-0.1 s per joint it came 4-5 mm closer to obstacles than the checked commands).
ARM_SERVO_LAG_S = 0.06
#: Position gains of the arm servos, N m / rad (damping / lag: 1000, 1333, 600, 150, 150, 100).
ARM_KP: tuple[float, ...] = tuple(d / ARM_SERVO_LAG_S for d in ARM_DAMPING)
#: Reflected rotor inertia, kg m^2 (stabilises the light wrist links at a 2 ms step).
ARM_ARMATURE: tuple[float, ...] = (0.1, 0.1, 0.1, 0.02, 0.02, 0.02)
#: Jaw servo gain, N m / rad, and its torque cap, N m: the grip torque is JAW_KP * closing error, at most
#: JAW_GRIP_TORQUE_NM (about 60-90 N between the jaws; the joint's hardware limit stays 15.3 N m).
JAW_KP = 20.0
JAW_GRIP_TORQUE_NM = 5.5
#: Jaw joint damping, N m s / rad. With the torque cap it sets the jaw's pace: at most JAW_GRIP_TORQUE_NM /
#: JAW_DAMPING = 2.75 rad/s, the whole stroke in about 0.65 s. At 1.0 the jaw slammed shut in 0.3 s (5.5 rad/s, its
#: tip at 0.5 m/s) and knocked a bottle over by its neck, and flew open against what it let go.
JAW_DAMPING = 2.0
JAW_ARMATURE = 0.002

#: Hand camera: vertical field of view (the RGB sensor is 60.2 x 46.4 deg; 4:3 images give about 59.5 deg).
HAND_CAMERA_FOVY_DEG = 46.4
#: Hand camera position in the wr1 frame, metres (at the palm, above the fixed jaw, looking along +x).
HAND_CAMERA_POS_WR1_M = (0.135, 0.0, 0.022)

_PAD_TILT_RAD = math.radians(20.0)
_LEG_LATERAL_M = 0.165  # legs hang this far from the centre line (hip joint at 0.055 plus the hip link)
_FOOT_RADIUS_M = 0.03
_UPPER_LEG_M = 0.32
_LOWER_LEG_M = 0.34

_ROBOT_RGBA = "0.95 0.78 0.1 1"
_DARK_RGBA = "0.15 0.15 0.15 1"


def fmt(*values: float) -> str:
    """Format numbers for an MJCF attribute."""
    return " ".join(f"{v:.6g}" for v in values)


def geom_xml(name: str, cls: str, kind: str, *, size: Sequence[float], pos: Sequence[float] | None = None,
             fromto: Sequence[float] | None = None, quat_wxyz: Sequence[float] | None = None,
             rgba: str | None = None, extra: str = "") -> str:
    """One ``<geom>`` element (a small helper shared with the scene builder)."""
    attrs = [f'name="{name}"', f'class="{cls}"', f'type="{kind}"', f'size="{fmt(*size)}"']
    if pos is not None:
        attrs.append(f'pos="{fmt(*pos)}"')
    if fromto is not None:
        attrs.append(f'fromto="{fmt(*fromto)}"')
    if quat_wxyz is not None:
        attrs.append(f'quat="{fmt(*quat_wxyz)}"')
    if rgba is not None:
        attrs.append(f'rgba="{rgba}"')
    if extra:
        attrs.append(extra)
    return f"<geom {' '.join(attrs)}/>"


def defaults_xml() -> str:
    """The ``<default>`` block: one class per collision group, plus ``pad`` (gripper pads) and ``visual``."""
    classes = []
    for group, cls in GROUP_CLASS.items():
        vis_group = {"environment": 0, "objects": 2}.get(group, 1)
        extra = ""
        if group == "objects":
            extra = ' condim="4" friction="1.0 0.01 0.0005"'
        inner = ""
        if group == "gripper":
            # Grip pads: high friction, torsional + rolling friction, stiffer contact.
            inner = ('<default class="pad"><geom friction="1.5 0.02 0.001" condim="6" '
                     f'solref="0.008 1" solimp="0.95 0.99 0.001" rgba="{_DARK_RGBA}"/></default>')
        classes.append(f'<default class="{cls}"><geom contype="{COLLISION_BITS[group]}" '
                       f'conaffinity="{_TOUCHES[group]}" group="{vis_group}"{extra}/>{inner}</default>')
    visual = '<default class="visual"><geom contype="0" conaffinity="0" group="1" density="0"/></default>'
    return ('<default><geom friction="0.8 0.005 0.0001"/><joint limited="true"/>'
            + "".join(classes) + visual + "</default>")


def _cylinder_inertia(mass: float, radius: float, length: float) -> tuple[float, float, float]:
    """Diagonal inertia of a solid cylinder along x: (Ixx, Iyy, Izz)."""
    ixx = 0.5 * mass * radius**2
    iyy = mass * (3 * radius**2 + length**2) / 12.0
    return ixx, iyy, iyy


def _inertial(mass: float, pos: Sequence[float], radius: float, length: float) -> str:
    inertia = fmt(*_cylinder_inertia(mass, radius, length))
    return f'<inertial pos="{fmt(*pos)}" mass="{mass:.6g}" diaginertia="{inertia}"/>'


def _joint(spec: JointSpec, damping: float, armature: float) -> str:
    e = spec.effort_nm
    return (f'<joint name="{spec.name}" type="hinge" axis="{fmt(*spec.axis)}" '
            f'range="{fmt(spec.lower_rad, spec.upper_rad)}" damping="{damping:.6g}" armature="{armature:.6g}" '
            f'actuatorfrcrange="{fmt(-e, e)}" actuatorgravcomp="true"/>')


def _legs_xml() -> str:
    # Standing pose: foot straight below the hip; knee behind, as Spot stands.
    drop = BODY_HEIGHT_M - _FOOT_RADIUS_M
    cos_a = (_UPPER_LEG_M**2 + drop**2 - _LOWER_LEG_M**2) / (2 * _UPPER_LEG_M * drop)
    alpha = math.acos(cos_a)
    knee_dx, knee_dz = -_UPPER_LEG_M * math.sin(alpha), -_UPPER_LEG_M * math.cos(alpha)
    parts = []
    for label, sx, sy in (("fl", 1, 1), ("fr", 1, -1), ("hl", -1, 1), ("hr", -1, -1)):
        hx, hy, y = sx * 0.298, sy * 0.055, sy * _LEG_LATERAL_M
        parts += [
            geom_xml(f"leg_{label}_hip", "legs", "capsule", size=[0.05], fromto=[hx, hy, 0, hx, y, 0],
                     rgba=_DARK_RGBA),
            geom_xml(f"leg_{label}_upper", "legs", "capsule", size=[0.045],
                     fromto=[hx, y, 0, hx + knee_dx, y, knee_dz], rgba=_ROBOT_RGBA),
            geom_xml(f"leg_{label}_lower", "legs", "capsule", size=[0.025],
                     fromto=[hx + knee_dx, y, knee_dz, hx, y, -drop], rgba=_DARK_RGBA),
            geom_xml(f"leg_{label}_foot", "legs", "sphere", size=[_FOOT_RADIUS_M], pos=[hx, y, -drop],
                     rgba=_DARK_RGBA),
        ]
    return "".join(parts)


def _gripper_xml(camera_fovy_deg: float) -> str:
    """wr1 link contents: palm, fixed (lower) jaw, hand site, camera and the moving (upper) jaw body."""
    jaw = SPOT_JAW_JOINT
    hinge_z = jaw.origin_m[2]
    pad_r = 0.008
    pad_y = 0.012
    # Fixed jaw pads: top surface on the hand frame's x axis (z = 0), tips at x = 0.223.
    fixed = "".join(
        geom_xml(f"gripper_fixed_jaw_pad_{side}", "pad", "capsule", size=[pad_r],
                 fromto=[0.125, sy * pad_y, -pad_r, 0.215, sy * pad_y, -pad_r])
        for side, sy in (("l", 1), ("r", -1)))
    # Moving jaw pads (in the finger frame at the hinge): closed, their tips meet z = 0 of wr1. They slope
    # down toward the tip by _PAD_TILT_RAD so that, opened around a wide object, the contact surface is
    # closer to parallel with the fixed jaw (less wedging out of the grip).
    tip_z = -hinge_z + pad_r
    base_z = tip_z + (0.098 - 0.01) * math.tan(_PAD_TILT_RAD)
    moving = "".join(
        geom_xml(f"gripper_jaw_pad_{side}", "pad", "capsule", size=[pad_r],
                 fromto=[0.01, sy * pad_y, base_z, 0.098, sy * pad_y, tip_z])
        for side, sy in (("l", 1), ("r", -1)))
    cam = HAND_CAMERA_POS_WR1_M
    return (
        _inertial(SPOT_ARM_JOINTS[5].mass_kg, [0.07, 0, 0], 0.04, 0.14)
        + geom_xml("gripper_palm", "gripper", "capsule", size=[0.04], fromto=[0.03, 0, 0, 0.09, 0, 0],
                   rgba=_ROBOT_RGBA)
        + geom_xml("gripper_fixed_jaw", "gripper", "capsule", size=[0.012],
                   fromto=[0.11, 0, -0.024, 0.2, 0, -0.022], rgba=_DARK_RGBA)
        + fixed
        + f'<site name="hand" pos="{fmt(HAND_OFFSET_FROM_WR1_M, 0, 0)}" size="0.006" rgba="1 0 0 1" group="4"/>'
        # MuJoCo cameras look along -z with y up: look along wr1 +x, image up = wr1 +z (the moving jaw).
        + f'<camera name="hand" pos="{fmt(*cam)}" xyaxes="0 -1 0 0 0 1" fovy="{camera_fovy_deg:.6g}"/>'
        + f'<body name="arm_link_fngr" pos="{fmt(*jaw.origin_m)}" gravcomp="1">'
        + _joint(jaw, JAW_DAMPING, JAW_ARMATURE)
        + _inertial(jaw.mass_kg, [0.05, 0, -0.004], 0.015, 0.1)
        + geom_xml("gripper_jaw", "gripper", "capsule", size=[0.012], fromto=[0.0, 0, 0.032, 0.085, 0, 0.006],
                   rgba=_DARK_RGBA)
        + moving
        + "</body>"
    )


def robot_worldbody_xml(camera_fovy_deg: float = HAND_CAMERA_FOVY_DEG) -> str:
    """The robot's bodies (to place inside ``<worldbody>``): static body and legs, the arm chain, the gripper."""
    sh0, sh1, el0, el1, wr0, wr1 = SPOT_ARM_JOINTS
    d, a = ARM_DAMPING, ARM_ARMATURE
    return (
        f'<body name="body" pos="{fmt(0, 0, BODY_HEIGHT_M)}">'
        '<inertial pos="0 0 0" mass="32.9" diaginertia="0.4 1.9 2.1"/>'
        + geom_xml("body_box", "body", "box", size=[0.425, 0.12, 0.09], rgba=_ROBOT_RGBA)
        + _legs_xml()
        + f'<body name="arm_link_sh0" pos="{fmt(*sh0.origin_m)}" gravcomp="1">'
        + _joint(sh0, d[0], a[0])
        + f'<inertial pos="0 0 -0.03" mass="{sh0.mass_kg}" diaginertia="0.006 0.006 0.004"/>'
        # The housing stops 1.3 cm above the body top so arm-vs-body pairs start collision-free;
        # a visual-only pedestal fills the gap.
        + geom_xml("arm_sh0_housing", "arm", "capsule", size=[0.05], fromto=[0, 0, -0.035, 0, 0, 0],
                   rgba=_DARK_RGBA)
        + geom_xml("arm_sh0_pedestal", "visual", "cylinder", size=[0.045], fromto=[0, 0, -0.098, 0, 0, -0.05],
                   rgba=_DARK_RGBA)
        + f'<body name="arm_link_sh1" pos="{fmt(*sh1.origin_m)}" gravcomp="1">'
        + _joint(sh1, d[1], a[1])
        + _inertial(sh1.mass_kg, [0.17, 0, 0], 0.035, 0.3385)
        + geom_xml("arm_upper", "arm", "capsule", size=[0.035], fromto=[0, 0, 0, el0.origin_m[0], 0, 0],
                   rgba=_ROBOT_RGBA)
        + f'<body name="arm_link_el0" pos="{fmt(*el0.origin_m)}" gravcomp="1">'
        + _joint(el0, d[2], a[2])
        + _inertial(el0.mass_kg, [0.05, 0, 0.05], 0.035, 0.12)
        + geom_xml("arm_elbow", "arm", "capsule", size=[0.035], fromto=[0, 0, 0, 0.073, 0, el1.origin_m[2]],
                   rgba=_DARK_RGBA)
        + f'<body name="arm_link_el1" pos="{fmt(*el1.origin_m)}" gravcomp="1">'
        + _joint(el1, d[3], a[3])
        + _inertial(el1.mass_kg, [-0.2, 0, 0], 0.03, 0.27)
        + geom_xml("arm_forearm", "arm", "capsule", size=[0.03], fromto=[-0.33, 0, 0, -0.06, 0, 0],
                   rgba=_ROBOT_RGBA)
        + f'<body name="arm_link_wr0" pos="{fmt(*wr0.origin_m)}" gravcomp="1">'
        + _joint(wr0, d[4], a[4])
        + f'<inertial pos="0 0 0" mass="{wr0.mass_kg}" diaginertia="0.0008 0.0008 0.0008"/>'
        + geom_xml("arm_wrist", "arm", "sphere", size=[0.04], rgba=_DARK_RGBA)
        + f'<body name="arm_link_wr1" pos="{fmt(*wr1.origin_m)}" gravcomp="1">'
        + _joint(wr1, d[5], a[5])
        + _gripper_xml(camera_fovy_deg)
        + "</body></body></body></body></body></body></body>"
    )


def actuators_xml() -> str:
    """The ``<actuator>`` block: a position servo per arm joint (named like the joint) and one on the jaw."""
    lines = []
    for spec, kp in zip(SPOT_ARM_JOINTS, ARM_KP, strict=True):
        e = spec.effort_nm
        lines.append(f'<position name="{spec.name}" joint="{spec.name}" kp="{kp:.6g}" '
                     f'ctrlrange="{fmt(spec.lower_rad, spec.upper_rad)}" forcerange="{fmt(-e, e)}"/>')
    jaw = SPOT_JAW_JOINT
    lines.append(f'<position name="{jaw.name}" joint="{jaw.name}" kp="{JAW_KP:.6g}" '
                 f'ctrlrange="{fmt(jaw.lower_rad, jaw.upper_rad)}" '
                 f'forcerange="{fmt(-JAW_GRIP_TORQUE_NM, JAW_GRIP_TORQUE_NM)}"/>')
    return "<actuator>" + "".join(lines) + "</actuator>"


def robot_only_xml(camera_width: int = 640, camera_height: int = 480) -> str:
    """A complete MJCF document with the robot on a floor and nothing else (see ``scenes`` for scenes)."""
    return document_xml("spot", "", camera_width=camera_width, camera_height=camera_height)


def document_xml(model_name: str, world_xml: str, *, camera_width: int = 640, camera_height: int = 480,
                 timestep_s: float = 0.002, assets_xml: str = "") -> str:
    """Wrap the robot and extra world content (static bodies, objects, cameras) in one MJCF document.

    Args:
        model_name: The model's name.
        world_xml: Extra ``<worldbody>`` content.
        camera_width: Largest image width any camera renders (sets the offscreen buffer).
        camera_height: Largest image height.
        timestep_s: Physics step, seconds (0.002: stiff servos and grasp contacts stay stable).
        assets_xml: Extra ``<asset>`` content.
    """
    if not (0.0001 <= timestep_s <= 0.01):
        raise InvalidInputError(f"timestep_s must be in [0.0001, 0.01] s, got {timestep_s}")
    if camera_width < 1 or camera_height < 1:
        raise InvalidInputError(f"camera size must be positive, got {camera_width}x{camera_height}")
    fovy = HAND_CAMERA_FOVY_DEG
    return (
        f'<mujoco model="{model_name}">'
        '<compiler angle="radian" autolimits="true"/>'
        # implicitfast: joint damping integrated implicitly; elliptic cones + impratio: grasps do not creep.
        # noslip: removes the slow creep of soft contacts, so held objects do not slide out of the jaws.
        f'<option timestep="{timestep_s:.6g}" integrator="implicitfast" cone="elliptic" impratio="10" '
        'noslip_iterations="4"/>'
        '<statistic extent="2" center="0.6 0 0.5"/>'
        f'<visual><global offwidth="{max(camera_width, 640)}" offheight="{max(camera_height, 480)}"/>'
        '<quality shadowsize="0" offsamples="0"/><map znear="0.005" zfar="10"/>'
        '<headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0 0 0"/></visual>'
        '<asset><texture name="sky" type="skybox" builtin="gradient" width="64" height="64" '
        'rgb1="0.75 0.82 0.9" rgb2="0.35 0.4 0.5"/>'
        '<texture name="grid" type="2d" builtin="checker" width="256" height="256" '
        'rgb1="0.55 0.55 0.58" rgb2="0.45 0.45 0.48"/>'
        '<material name="floor" texture="grid" texrepeat="8 8" reflectance="0"/>'
        f"{assets_xml}</asset>"
        + defaults_xml()
        + "<worldbody>"
        '<light name="sun" pos="0.5 0 3" dir="0 0 -1" directional="true" castshadow="false" '
        'diffuse="0.6 0.6 0.6"/>'
        + geom_xml("env_floor", "env", "plane", size=[6, 6, 0.05], extra='material="floor"')
        + robot_worldbody_xml(fovy)
        + world_xml
        + "</worldbody>"
        + actuators_xml()
        + "</mujoco>"
    )


def geom_group(model: Any, geom_id: int) -> str | None:
    """The collision group name of a geom (from its contype), or None for visual-only geoms."""
    contype = int(model.geom_contype[geom_id])
    for group, bit in COLLISION_BITS.items():
        if contype == bit:
            return group
    return None


def geom_names(model: Any, group: str, *, exclude: Iterable[str] = ()) -> tuple[str, ...]:
    """Names of the collision geoms of one group in a compiled model.

    Args:
        model: A ``mujoco.MjModel`` built from this module's MJCF.
        group: One of :data:`COLLISION_BITS` ("arm", "gripper", "body", "legs", "environment", "objects").
        exclude: Geom names, or object body names (``obj_chips_can``), to leave out.

    Raises:
        InvalidInputError: Unknown group.
    """
    import mujoco

    if group not in COLLISION_BITS:
        raise InvalidInputError(f"unknown collision group {group!r}; choose one of {sorted(COLLISION_BITS)}")
    skip = set(exclude)
    names = []
    for gid in range(model.ngeom):
        if geom_group(model, gid) != group:
            continue
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, gid) or ""
        body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.geom_bodyid[gid])) or ""
        if name in skip or body in skip:
            continue
        names.append(name)
    return tuple(names)


__all__ = [
    "ARM_ARMATURE",
    "ARM_DAMPING",
    "ARM_KP",
    "ARM_SELF_COLLISION_PAIRS",
    "ARM_SERVO_LAG_S",
    "BODY_HEIGHT_M",
    "COLLISION_BITS",
    "GROUP_CLASS",
    "GROUP_PREFIX",
    "HAND_CAMERA_FOVY_DEG",
    "IK_COLLISION_GROUP_PAIRS",
    "JAW_GRIP_TORQUE_NM",
    "JAW_KP",
    "WORLD_T_BODY",
    "actuators_xml",
    "defaults_xml",
    "document_xml",
    "geom_group",
    "geom_names",
    "geom_xml",
    "robot_only_xml",
    "robot_worldbody_xml",
]
