"""Simulated scenes as data: static obstacles (table, storage box, post, shelf) and graspable objects.

Positions are in the world frame (z up, floor at z = 0, origin under the robot's body centre; the Spot body
frame is 0.52 m above it, see ``spot_model.WORLD_T_BODY``). Each object is a free body named
``obj_<name>`` with geoms ``obj_<name>`` or ``obj_<name>_<part>`` and a class label for detectors;
each obstacle is a static body ``env_<name>`` with geoms ``env_<name>_<part>``.

Add a scene with :func:`register_scene`; build one with :func:`build_model` (or :func:`build_xml` for the
MJCF text).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from camteleop.errors import ConfigError, DependencyError, InvalidInputError
from camteleop.robots.spot_model import document_xml, fmt, geom_xml

_SIZE_COUNT = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1}


@dataclass(frozen=True)
class Shape:
    """One primitive of an object or obstacle.

    Attributes:
        kind: "box", "cylinder", "capsule" or "sphere".
        size: MuJoCo sizes, metres: box half-extents (3); cylinder/capsule radius and half-length (2);
            sphere radius (1).
        pos_m: Centre in the owner's frame (for objects: origin at the centre of the base, z up).
        quat_wxyz: Orientation in the owner's frame (w, x, y, z).
        part: Geom name suffix ("" for a single-shape thing).
        rgba: Colour.
    """

    kind: str
    size: tuple[float, ...]
    pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    part: str = ""
    rgba: tuple[float, float, float, float] = (0.7, 0.7, 0.7, 1.0)

    def __post_init__(self) -> None:
        if self.kind not in _SIZE_COUNT:
            raise InvalidInputError(f"shape kind {self.kind!r} unknown; choose one of {sorted(_SIZE_COUNT)}")
        size = tuple(float(s) for s in self.size)
        if len(size) != _SIZE_COUNT[self.kind] or not all(math.isfinite(s) and s > 0 for s in size):
            raise InvalidInputError(f"{self.kind} needs {_SIZE_COUNT[self.kind]} positive sizes, got {self.size}")
        object.__setattr__(self, "size", size)

    @property
    def volume_m3(self) -> float:
        """Volume of the primitive, cubic metres."""
        s = self.size
        if self.kind == "box":
            return 8.0 * s[0] * s[1] * s[2]
        if self.kind == "cylinder":
            return math.pi * s[0] ** 2 * 2.0 * s[1]
        if self.kind == "capsule":
            return math.pi * s[0] ** 2 * 2.0 * s[1] + 4.0 / 3.0 * math.pi * s[0] ** 3
        return 4.0 / 3.0 * math.pi * s[0] ** 3


@dataclass(frozen=True)
class SceneObject:
    """A graspable free body.

    Attributes:
        name: Unique name; the body is ``obj_<name>``.
        label: Class label for detection ("chips_can", "bottle", "cup", "block").
        shapes: Its primitives, in the object frame (origin at the base centre, z up).
        mass_kg: Total mass, split over the shapes by volume.
        pos_m: World position of the base centre.
        yaw_rad: Rotation about world z.
        grasp_height_m: Height above the base where a top-down grasp puts the hand frame.
        grasp_width_m: Width the jaws close on at that height.
        friction: Sliding friction coefficient.
    """

    name: str
    label: str
    shapes: tuple[Shape, ...]
    mass_kg: float
    pos_m: tuple[float, float, float]
    yaw_rad: float = 0.0
    grasp_height_m: float = 0.05
    grasp_width_m: float = 0.05
    friction: float = 1.0

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise InvalidInputError(f"object name must be an identifier, got {self.name!r}")
        if not self.shapes:
            raise InvalidInputError(f"object {self.name!r} needs at least one shape")
        if not (math.isfinite(self.mass_kg) and self.mass_kg > 0):
            raise InvalidInputError(f"object {self.name!r}: mass_kg must be positive, got {self.mass_kg}")

    @property
    def body_name(self) -> str:
        """The MuJoCo body name, ``obj_<name>``."""
        return f"obj_{self.name}"

    @property
    def height_m(self) -> float:
        """Approximate height (top of the highest shape above the base), metres."""
        tops = []
        for s in self.shapes:
            half = s.size[2] if s.kind == "box" else s.size[0] if s.kind == "sphere" else s.size[1]
            if s.kind == "capsule":
                half += s.size[0]
            tops.append(s.pos_m[2] + half)
        return max(tops)


@dataclass(frozen=True)
class Obstacle:
    """A static thing (table, box, post, shelf).

    Attributes:
        name: Unique name; the body is ``env_<name>``.
        kind: What it is ("table", "storage_box", "post", "shelf").
        shapes: Its primitives in its own frame.
        pos_m: World position of its frame.
        yaw_rad: Rotation about world z.
    """

    name: str
    kind: str
    shapes: tuple[Shape, ...]
    pos_m: tuple[float, float, float]
    yaw_rad: float = 0.0

    @property
    def body_name(self) -> str:
        """The MuJoCo body name, ``env_<name>``."""
        return f"env_{self.name}"


@dataclass(frozen=True)
class SceneSpec:
    """A named scene.

    Attributes:
        name: Registry key.
        description: One line for listings.
        obstacles: Static things.
        objects: Graspable free bodies.
        camera_pos_m: Position of the ``scene`` camera (world).
        camera_target_m: Point the ``scene`` camera looks at (world).
    """

    name: str
    description: str
    obstacles: tuple[Obstacle, ...] = ()
    objects: tuple[SceneObject, ...] = ()
    camera_pos_m: tuple[float, float, float] = (1.9, -1.25, 1.45)
    camera_target_m: tuple[float, float, float] = (0.55, -0.05, 0.45)

    def __post_init__(self) -> None:
        names = [o.body_name for o in self.objects] + [o.body_name for o in self.obstacles]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise InvalidInputError(f"scene {self.name!r}: duplicate names {dup}")

    def object(self, name: str) -> SceneObject:
        """Look up an object by name or body name."""
        for o in self.objects:
            if name in (o.name, o.body_name):
                return o
        raise InvalidInputError(f"scene {self.name!r} has no object {name!r}; "
                                f"objects: {[o.name for o in self.objects]}")


# ---- building blocks --------------------------------------------------------------------------------------

TABLE_TOP_Z_M = 0.40
_WOOD = (0.55, 0.38, 0.22, 1.0)
_GREY = (0.45, 0.47, 0.5, 1.0)


def table(name: str = "table", centre_xy_m: tuple[float, float] = (0.80, 0.0),
          size_xy_m: tuple[float, float] = (0.50, 0.80), top_z_m: float = TABLE_TOP_Z_M) -> Obstacle:
    """A table: a 3 cm top at ``top_z_m`` on four legs."""
    hx, hy = size_xy_m[0] / 2, size_xy_m[1] / 2
    shapes = [Shape("box", (hx, hy, 0.015), (0.0, 0.0, top_z_m - 0.015), part="top", rgba=_WOOD)]
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        shapes.append(Shape("cylinder", (0.02, (top_z_m - 0.03) / 2),
                            (sx * (hx - 0.03), sy * (hy - 0.03), (top_z_m - 0.03) / 2), part=f"leg{i}", rgba=_WOOD))
    return Obstacle(name, "table", tuple(shapes), (centre_xy_m[0], centre_xy_m[1], 0.0))


def storage_box(name: str = "storage_box", centre_m: tuple[float, float, float] = (0.40, -0.60, 0.0),
                size_m: tuple[float, float, float] = (0.36, 0.30, 0.25), wall_m: float = 0.015) -> Obstacle:
    """An open box: floor and four walls, base at ``centre_m``."""
    hx, hy, h = size_m[0] / 2, size_m[1] / 2, size_m[2]
    w = wall_m / 2
    c = (0.2, 0.35, 0.6, 1.0)
    shapes = (
        Shape("box", (hx, hy, w), (0, 0, w), part="floor", rgba=c),
        Shape("box", (w, hy, h / 2), (hx - w, 0, h / 2), part="wall_front", rgba=c),
        Shape("box", (w, hy, h / 2), (-hx + w, 0, h / 2), part="wall_back", rgba=c),
        Shape("box", (hx, w, h / 2), (0, hy - w, h / 2), part="wall_left", rgba=c),
        Shape("box", (hx, w, h / 2), (0, -hy + w, h / 2), part="wall_right", rgba=c),
    )
    return Obstacle(name, "storage_box", shapes, centre_m)


def post(name: str = "post", base_m: tuple[float, float, float] = (0.45, 0.55, 0.0), height_m: float = 1.3,
         radius_m: float = 0.035) -> Obstacle:
    """A vertical post standing on ``base_m``."""
    return Obstacle(name, "post", (Shape("cylinder", (radius_m, height_m / 2), (0, 0, height_m / 2), rgba=_GREY),),
                    base_m)


def shelf(name: str = "shelf", base_m: tuple[float, float, float] = (0.95, 0.62, 0.0),
          size_m: tuple[float, float] = (0.40, 0.25), boards_z_m: tuple[float, ...] = (0.45, 0.85)) -> Obstacle:
    """A shelf: two side boards and horizontal boards at ``boards_z_m``."""
    hx, hy = size_m[0] / 2, size_m[1] / 2
    top = max(boards_z_m) + 0.02
    shapes = [Shape("box", (0.01, hy, top / 2), (sx * (hx - 0.01), 0, top / 2), part=f"side{i}", rgba=_WOOD)
              for i, sx in enumerate((1, -1))]
    shapes += [Shape("box", (hx, hy, 0.01), (0, 0, z), part=f"board{i}", rgba=_WOOD) for i, z in enumerate(boards_z_m)]
    return Obstacle(name, "shelf", tuple(shapes), base_m)


def chips_can(name: str, pos_m: tuple[float, float, float]) -> SceneObject:
    """A 7.5 cm x 23 cm cylindrical chips can, 0.2 kg; grasped at its top from above."""
    return SceneObject(name, "chips_can", (Shape("cylinder", (0.0375, 0.115), (0, 0, 0.115),
                                                 rgba=(0.85, 0.1, 0.1, 1.0)),),
                       0.2, pos_m, grasp_height_m=0.185, grasp_width_m=0.075)


def bottle(name: str, pos_m: tuple[float, float, float], yaw_rad: float = 0.0) -> SceneObject:
    """A cleaning-product bottle, 0.5 kg: a 9 x 5.5 x 16 cm body and a 3.4 cm neck; grasped by the neck."""
    return SceneObject(name, "bottle", (
        Shape("box", (0.045, 0.0275, 0.08), (0, 0, 0.08), part="body", rgba=(0.2, 0.7, 0.3, 1.0)),
        Shape("cylinder", (0.017, 0.035), (0, 0, 0.195), part="neck", rgba=(0.95, 0.95, 0.95, 1.0)),
    ), 0.5, pos_m, yaw_rad=yaw_rad, grasp_height_m=0.20, grasp_width_m=0.034)


def cup(name: str, pos_m: tuple[float, float, float]) -> SceneObject:
    """A cup (solid proxy), 8 cm x 10 cm, 0.15 kg."""
    return SceneObject(name, "cup", (Shape("cylinder", (0.04, 0.05), (0, 0, 0.05), rgba=(0.9, 0.9, 0.3, 1.0)),),
                       0.15, pos_m, grasp_height_m=0.06, grasp_width_m=0.08)


def block(name: str, pos_m: tuple[float, float, float], yaw_rad: float = 0.0) -> SceneObject:
    """A 5 cm cube, 0.1 kg."""
    return SceneObject(name, "block", (Shape("box", (0.025, 0.025, 0.025), (0, 0, 0.025),
                                             rgba=(0.3, 0.4, 0.9, 1.0)),),
                       0.1, pos_m, yaw_rad=yaw_rad, grasp_height_m=0.04, grasp_width_m=0.05)


# ---- registry ---------------------------------------------------------------------------------------------

_REGISTRY: dict[str, SceneSpec] = {}


def register_scene(spec: SceneSpec, *, replace: bool = False) -> SceneSpec:
    """Add a scene to the registry (``replace=True`` to overwrite one of the same name)."""
    if spec.name in _REGISTRY and not replace:
        raise ConfigError(f"scene {spec.name!r} is already registered; pass replace=True to overwrite it")
    _REGISTRY[spec.name] = spec
    return spec


def scene_names() -> tuple[str, ...]:
    """Names of the registered scenes."""
    return tuple(_REGISTRY)


def get_scene(name: str) -> SceneSpec:
    """Look up a registered scene.

    Raises:
        ConfigError: Unknown name (the message lists the registered scenes).
    """
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ConfigError(f"unknown scene {name!r}; choose one of {list(_REGISTRY)}") from None


_Z = TABLE_TOP_Z_M
DEFAULT_SCENE = "tabletop"

register_scene(SceneSpec("empty", "the robot on a floor, nothing else"))
register_scene(SceneSpec(
    "tabletop", "a table in front with a chips can, a bottle, a cup and a block; a storage box to the right; "
    "a post and a shelf to the left",
    obstacles=(table(), storage_box(), post(), shelf()),
    objects=(chips_can("chips_can", (0.72, 0.16, _Z)), bottle("bottle", (0.74, -0.14, _Z)),
             cup("cup", (0.68, 0.0, _Z)), block("block", (0.84, 0.02, _Z), yaw_rad=0.3)),
))
register_scene(SceneSpec(
    "cluttered", "objects close together on the table, a post standing on it and a small shelf on its back edge",
    obstacles=(table(), storage_box(),
               post("post", (0.98, -0.22, _Z), height_m=0.6),
               shelf("shelf", (0.97, 0.20, _Z), size_m=(0.16, 0.36), boards_z_m=(0.45,)),
               post("floor_post", (0.45, 0.55, 0.0))),
    objects=(chips_can("chips_can", (0.70, 0.14, _Z)), bottle("bottle", (0.76, -0.06, _Z), yaw_rad=0.5),
             cup("cup", (0.66, -0.19, _Z)), block("block", (0.84, 0.11, _Z), yaw_rad=-0.4),
             cup("cup2", (0.84, -0.20, _Z))),
))


# ---- MJCF -------------------------------------------------------------------------------------------------

def _yaw_quat(yaw_rad: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2))


def _camera_xyaxes(pos: tuple[float, float, float], target: tuple[float, float, float]) -> str:
    """MuJoCo camera axes (x right, y up, looking along -z) for a camera at ``pos`` looking at ``target``."""
    forward = np.asarray(target, float) - np.asarray(pos, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return fmt(*right, *up)


def _shape_geoms(prefix: str, cls: str, shapes: tuple[Shape, ...], masses: list[float] | None = None,
                 extra: str = "") -> str:
    out = []
    for i, s in enumerate(shapes):
        name = f"{prefix}_{s.part}" if s.part else prefix
        mass = f' mass="{masses[i]:.6g}"' if masses is not None else ""
        out.append(geom_xml(name, cls, s.kind, size=s.size, pos=s.pos_m, quat_wxyz=s.quat_wxyz,
                            rgba=fmt(*s.rgba), extra=(extra + mass).strip()))
    return "".join(out)


def scene_world_xml(spec: SceneSpec) -> str:
    """The scene's ``<worldbody>`` content: camera, obstacles and objects."""
    parts = [f'<camera name="scene" pos="{fmt(*spec.camera_pos_m)}" '
             f'xyaxes="{_camera_xyaxes(spec.camera_pos_m, spec.camera_target_m)}" fovy="50"/>']
    for ob in spec.obstacles:
        parts.append(f'<body name="{ob.body_name}" pos="{fmt(*ob.pos_m)}" quat="{fmt(*_yaw_quat(ob.yaw_rad))}">'
                     + _shape_geoms(ob.body_name, "env", ob.shapes) + "</body>")
    for obj in spec.objects:
        volumes = [s.volume_m3 for s in obj.shapes]
        masses = [obj.mass_kg * v / sum(volumes) for v in volumes]
        friction = f'friction="{fmt(obj.friction, 0.01, 0.0005)}"'
        parts.append(f'<body name="{obj.body_name}" pos="{fmt(*obj.pos_m)}" quat="{fmt(*_yaw_quat(obj.yaw_rad))}">'
                     f'<freejoint name="{obj.body_name}_free"/>'
                     + _shape_geoms(obj.body_name, "obj", obj.shapes, masses, friction) + "</body>")
    return "".join(parts)


def build_xml(scene: str | SceneSpec = DEFAULT_SCENE, *, camera_width: int = 640, camera_height: int = 480,
              timestep_s: float = 0.002) -> str:
    """The complete MJCF text (robot + scene).

    Args:
        scene: A registered scene name or a :class:`SceneSpec`.
        camera_width: Largest image width to render, pixels.
        camera_height: Largest image height to render, pixels.
        timestep_s: Physics step, seconds.
    """
    spec = get_scene(scene) if isinstance(scene, str) else scene
    return document_xml(f"camteleop_spot_{spec.name}", scene_world_xml(spec), camera_width=camera_width,
                        camera_height=camera_height, timestep_s=timestep_s)


def build_model(scene: str | SceneSpec = DEFAULT_SCENE, *, camera_width: int = 640, camera_height: int = 480,
                timestep_s: float = 0.002) -> Any:
    """Compile the scene into a ``mujoco.MjModel`` (arguments as :func:`build_xml`).

    Raises:
        ConfigError: Unknown scene.
        DependencyError: MuJoCo is not installed.
        InvalidInputError: The generated MJCF does not compile (a bad custom scene).
    """
    xml = build_xml(scene, camera_width=camera_width, camera_height=camera_height, timestep_s=timestep_s)
    try:
        import mujoco
    except ImportError as exc:
        raise DependencyError(f"mujoco is not available ({exc}); install it with: pip install 'camteleop[sim]'") \
            from exc
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as exc:
        raise InvalidInputError(f"the scene's MJCF does not compile: {exc}") from exc


__all__ = [
    "DEFAULT_SCENE",
    "TABLE_TOP_Z_M",
    "Obstacle",
    "SceneObject",
    "SceneSpec",
    "Shape",
    "block",
    "bottle",
    "build_model",
    "build_xml",
    "chips_can",
    "cup",
    "get_scene",
    "post",
    "register_scene",
    "scene_names",
    "scene_world_xml",
    "shelf",
    "storage_box",
    "table",
]
