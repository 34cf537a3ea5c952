"""The hand's workspace: targets outside it are projected onto its boundary and the clamp is reported.

Three rules, all in the Spot ``body`` frame (metres):

* reach: within ``reach_m`` of the shoulder (the sh0 joint);
* height: at least ``min_floor_height_m`` above the floor, and ``min_table_height_m`` above the top of any
  table the target is over;
* body keep-out: outside the body's collision box grown by ``body_keepout_m`` (pushed out through the nearest
  face other than the bottom one, so a target inside the body goes up or sideways, never under it).

The rules are applied in turn until none moves the point (a few rounds at most); orientation is left alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from camteleop.config import SafetyConfig
from camteleop.geometry import Pose, trusted_pose
from camteleop.robots.scenes import SceneSpec
from camteleop.robots.spot_model import BODY_HEIGHT_M

#: Half extents of the body's collision box (``body_box`` in the model; DESIGN.md section 5), metres.
BODY_BOX_HALF_M = (0.425, 0.12, 0.09)
_ROUNDS = 8


@dataclass(frozen=True)
class TableTop:
    """A horizontal surface the hand must stay above.

    Attributes:
        name: The obstacle's name.
        centre_xy_m: Centre in the body frame (x, y).
        half_xy_m: Half extents along its own axes.
        yaw_rad: Rotation about z (body frame).
        top_z_m: Height of the top surface in the body frame.
    """

    name: str
    centre_xy_m: tuple[float, float]
    half_xy_m: tuple[float, float]
    yaw_rad: float
    top_z_m: float

    def covers(self, p_body: NDArray[np.float64] | tuple[float, float], grow_m: float = 0.0) -> bool:
        """Whether a point is above (or below) the top, grown by ``grow_m`` on every side."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        dx, dy = p_body[0] - self.centre_xy_m[0], p_body[1] - self.centre_xy_m[1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        return abs(lx) <= self.half_xy_m[0] + grow_m and abs(ly) <= self.half_xy_m[1] + grow_m


def table_tops(scene: SceneSpec) -> tuple[TableTop, ...]:
    """The tops of the scene's tables (obstacles of kind "table", shape part "top")."""
    tops = []
    for ob in scene.obstacles:
        if ob.kind != "table":
            continue
        for shape in ob.shapes:
            if shape.part != "top" or shape.kind != "box":
                continue
            c, s = math.cos(ob.yaw_rad), math.sin(ob.yaw_rad)
            x = ob.pos_m[0] + c * shape.pos_m[0] - s * shape.pos_m[1]
            y = ob.pos_m[1] + s * shape.pos_m[0] + c * shape.pos_m[1]
            top = ob.pos_m[2] + shape.pos_m[2] + shape.size[2] - BODY_HEIGHT_M
            tops.append(TableTop(ob.name, (x, y), (shape.size[0], shape.size[1]), ob.yaw_rad, top))
    return tuple(tops)


@dataclass(frozen=True, eq=False)
class WorkspaceResult:
    """A target after the workspace clamp.

    Attributes:
        body_T_hand: The clamped target (orientation unchanged).
        clamped: Rules that moved it: "reach", "floor", "table:<name>", "body".
        shift_m: How far it moved, metres.
    """

    body_T_hand: Pose
    clamped: tuple[str, ...]
    shift_m: float


class Workspace:
    """Reach sphere, floor and table heights, body keep-out box.

    Args:
        config: Safety settings (reach, shoulder, heights, keep-out margin).
        scene: The scene (its tables); None = floor only.
    """

    def __init__(self, config: SafetyConfig | None = None, scene: SceneSpec | None = None) -> None:
        cfg = config if config is not None else SafetyConfig()
        self.shoulder_m = np.asarray(cfg.shoulder_m, dtype=np.float64)
        self.reach_m = cfg.reach_m
        self.floor_z_m = -BODY_HEIGHT_M + cfg.min_floor_height_m
        self.table_clearance_m = cfg.min_table_height_m
        self.tables = table_tops(scene) if scene is not None else ()
        grow = cfg.body_keepout_m
        self.keepout_low_m = np.array([-BODY_BOX_HALF_M[0] - grow, -BODY_BOX_HALF_M[1] - grow,
                                       -BODY_BOX_HALF_M[2] - grow])
        self.keepout_high_m = -self.keepout_low_m
        # Python floats for the per-tick test (numpy's calls on 3-vectors cost more than the comparisons).
        self._shoulder = tuple(self.shoulder_m.tolist())
        self._inside_low = tuple((self.keepout_low_m + 1e-9).tolist())
        self._inside_high = tuple((self.keepout_high_m - 1e-9).tolist())

    def contains(self, p_body: NDArray[np.float64]) -> bool:
        """Whether a hand position satisfies every rule."""
        return not self._violations(np.asarray(p_body, dtype=np.float64))

    def _violations(self, p: NDArray[np.float64]) -> list[str]:
        out = []
        x, y, z = p.tolist()
        sx, sy, sz = self._shoulder
        if math.sqrt((x - sx) ** 2 + (y - sy) ** 2 + (z - sz) ** 2) > self.reach_m + 1e-9:
            out.append("reach")
        if z < self.floor_z_m - 1e-9:
            out.append("floor")
        for t in self.tables:
            if z < t.top_z_m + self.table_clearance_m - 1e-9 and t.covers((x, y)):
                out.append(f"table:{t.name}")
        lo, hi = self._inside_low, self._inside_high
        if lo[0] < x < hi[0] and lo[1] < y < hi[1] and lo[2] < z < hi[2]:
            out.append("body")
        return out

    def _project(self, p: NDArray[np.float64], rule: str) -> NDArray[np.float64]:
        q = p.copy()
        if rule == "reach":
            d = q - self.shoulder_m
            q = self.shoulder_m + d * (self.reach_m / float(np.linalg.norm(d)))
        elif rule == "floor":
            q[2] = self.floor_z_m
        elif rule.startswith("table:"):
            t = next(t for t in self.tables if f"table:{t.name}" == rule)
            q[2] = t.top_z_m + self.table_clearance_m
        elif rule == "body":
            # Nearest face, bottom excluded: (axis, face value) candidates.
            faces = [(0, self.keepout_low_m[0]), (0, self.keepout_high_m[0]), (1, self.keepout_low_m[1]),
                     (1, self.keepout_high_m[1]), (2, self.keepout_high_m[2])]
            axis, value = min(faces, key=lambda f: abs(q[f[0]] - f[1]))
            q[axis] = value
        return q

    def clamp(self, body_T_hand: Pose) -> WorkspaceResult:
        """Project a target into the workspace (each violated rule in turn, a few rounds)."""
        p0 = np.asarray(body_T_hand.translation, dtype=np.float64)
        p = p0.copy()
        hit: list[str] = []
        for _ in range(_ROUNDS):
            rules = self._violations(p)
            if not rules:
                break
            for rule in rules:
                p = self._project(p, rule)
                if rule not in hit:
                    hit.append(rule)
        if not hit:
            return WorkspaceResult(body_T_hand, (), 0.0)
        # The rotation is the (validated) target's: only the position changed.
        return WorkspaceResult(trusted_pose(body_T_hand.rotation, p), tuple(hit),
                               float(np.linalg.norm(p - p0)))


__all__ = ["BODY_BOX_HALF_M", "TableTop", "Workspace", "WorkspaceResult", "table_tops"]
