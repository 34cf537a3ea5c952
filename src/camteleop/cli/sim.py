"""``camteleop sim``: run a simulated scene with a scripted hand-target path through the safety layer.

The script sweeps the target into the table, along it over the objects, into the post, the shelf, the storage
box, the body, the floor, far outside the reach, then drops the "tracking" for 1.5 s and comes back far away
(a planned re-engagement). Targets arrive at 30 Hz (a camera's rate); the safety loop runs at
``safety.rate_hz`` on simulated time. The summary says how close the arm came to anything (measured from the
simulated joints), whether anything penetrated, and how often each safety decision was taken.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from camteleop.cli._common import add_config_args, config_from_args
from camteleop.config import SafetyConfig, SimConfig
from camteleop.errors import InvalidInputError
from camteleop.geometry import Pose, rotation_from_rotvec
from camteleop.types import ArmCommand, CommandSource, ControlMode

log = logging.getLogger(__name__)

#: Hand orientation of the ready pose: x forward and slightly down, as the arm reaches over a table.
_PITCH_RAD = 0.3
#: (target in the body frame, metres, seconds to get there, seconds to dwell); None = tracking lost.
SCRIPT: tuple[tuple[tuple[float, float, float] | None, float, float], ...] = (
    ((0.75, 0.0, 0.25), 1.0, 0.5),     # above the table
    ((0.75, 0.0, -0.35), 1.5, 1.0),    # into the table (and the cup)
    ((0.75, 0.35, -0.05), 1.5, 0.5),   # along the table, over the chips can
    ((0.45, 0.60, 0.10), 1.5, 1.0),    # into the post
    ((0.95, 0.62, -0.07), 1.5, 1.0),   # into the shelf's lower board
    ((0.40, -0.60, -0.30), 2.0, 1.0),  # into the storage box
    ((0.10, 0.0, 0.05), 1.5, 1.0),     # into the body
    ((0.30, 0.0, -0.60), 1.5, 1.0),    # into the floor, between the legs
    ((1.80, 0.0, 0.30), 1.5, 1.0),     # far outside the reach
    (None, 0.0, 1.5),                  # tracking lost
    ((0.60, -0.30, 0.20), 0.1, 2.5),   # back, far away: planned re-engagement
    ((0.75, 0.0, 0.25), 1.5, 1.0),
)
CAMERA_RATE_HZ = 30.0


def script_duration_s() -> float:
    """Length of :data:`SCRIPT`, seconds."""
    return sum(move + dwell for _, move, dwell in SCRIPT)


def scripted_target(t_s: float, start_m: tuple[float, float, float]) -> Pose | None:
    """The scripted hand target at ``t_s`` (None while tracking is lost); the roll sways slowly."""
    prev = np.asarray(start_m, dtype=np.float64)
    t = t_s % script_duration_s()
    for point, move, dwell in SCRIPT:
        if t < move + dwell:
            if point is None:
                return None
            p = np.asarray(point, dtype=np.float64)
            a = min(1.0, t / move) if move > 0 else 1.0
            roll = 0.4 * math.sin(0.7 * t_s)
            rot = rotation_from_rotvec([0.0, _PITCH_RAD, 0.0]) @ rotation_from_rotvec([roll, 0.0, 0.0])
            return Pose(rot, prev + (p - prev) * a)
        t -= move + dwell
        if point is not None:
            prev = np.asarray(point, dtype=np.float64)
    return None


def scripted_commands(dt_s: float, ticks: int, start_m: tuple[float, float, float]) -> Iterator[ArmCommand | None]:
    """What a 30 Hz controller would hand the safety loop at each of ``ticks`` ticks of ``dt_s``."""
    latest: ArmCommand | None = None
    next_frame = 0.0
    for k in range(ticks):
        now = k * dt_s
        if now >= next_frame - 1e-9:
            next_frame += 1.0 / CAMERA_RATE_HZ
            target = scripted_target(now, start_m)
            if target is not None:
                latest = ArmCommand(now, target, None, CommandSource.MANUAL, ControlMode.MANUAL,
                                    track_orientation="position_roll", reason="scripted")
        yield latest


@dataclass
class _Extremes:
    clearance_m: float = math.inf
    pair: tuple[str, str] | None = None
    penetrating_ticks: int = 0
    deepest_m: float = 0.0


def run_scenario(scene: str, ticks: int | None, sim_config: SimConfig, safety_config: SafetyConfig, *,
                 viewer: bool = False) -> dict[str, Any]:
    """Build the robot and the safety layer, run the script, return the summary (plain JSON types)."""
    from camteleop.robots.sim import SimRobot
    from camteleop.safety import CollisionChecker, SafetyLayer

    sim_cfg = replace(sim_config, scene=scene, initial_pose="ready", viewer=viewer, camera_width=64,
                      camera_height=48)
    with SimRobot(sim_cfg) as robot:
        layer = SafetyLayer(robot, robot.scene, safety_config, planner_seed=0)
        watch = CollisionChecker(robot.scene, margin_m=0.0, report_distance_m=0.1)
        objects = robot.object_names

        def physics(dt_s: float) -> None:
            robot.advance(dt_s)
            for name in objects:
                pose = robot.object_pose(name)
                layer.set_object_pose(name, pose)
                watch.set_object_pose(name, pose)

        def arm_contacts() -> float:
            depths = [c.dist_m for c in robot.contacts() if (c.group1 in ("arm", "gripper"))
                      != (c.group2 in ("arm", "gripper"))]
            return min(depths, default=0.0)

        p0 = robot.state().body_T_hand.translation
        start = (float(p0[0]), float(p0[1]), float(p0[2]))
        n = ticks if ticks is not None else round(script_duration_s() * safety_config.rate_hz)
        # The loop sees the safety layer and the physics, never the robot's command method.
        return _loop(layer, physics, watch, arm_contacts, n, start, realtime=viewer)


def _loop(layer: Any, physics: Callable[[float], None], watch: Any, arm_contacts: Callable[[], float], ticks: int,
          start_m: tuple[float, float, float], realtime: bool) -> dict[str, Any]:
    dt = layer.dt_s
    ext = _Extremes()
    tick_s: list[float] = []
    t_wall0 = time.perf_counter()
    for k, cmd in enumerate(scripted_commands(dt, ticks, start_m)):
        now = k * dt
        t0 = time.perf_counter()
        layer.tick(cmd, now)
        tick_s.append(time.perf_counter() - t0)
        physics(dt)
        state = layer.robot_state
        if state is not None:
            report = watch.check(state.q_arm_rad, state.gripper_open_fraction)
            if report.min_distance_m < ext.clearance_m:
                ext.clearance_m, ext.pair = report.min_distance_m, report.closest
        depth = arm_contacts()
        if depth < 0:
            ext.penetrating_ticks += 1
            ext.deepest_m = min(ext.deepest_m, depth)
        if realtime:
            time.sleep(max(0.0, t_wall0 + (k + 1) * dt - time.perf_counter()))
    wall = time.perf_counter() - t_wall0
    counters = layer.counters
    state = layer.robot_state
    ms = np.asarray(tick_s) * 1e3
    return {
        "scene": layer.scene.name,
        "ticks": ticks,
        "sim_time_s": round(ticks * dt, 3),
        "wall_time_s": round(wall, 3),
        "realtime_factor": round(ticks * dt / wall, 2) if wall > 0 else None,
        "min_clearance_m": {"measured": round(ext.clearance_m, 5), "pair": list(ext.pair) if ext.pair else None,
                            "commanded": round(counters.min_clearance_m, 5),
                            "margin": layer.config.collision_margin_m},
        "penetrating_ticks": ext.penetrating_ticks,
        "deepest_penetration_m": round(ext.deepest_m, 5),
        "decisions": counters.to_dict(),
        "tick_ms": {"p50": round(float(np.percentile(ms, 50)), 3), "p99": round(float(np.percentile(ms, 99)), 3),
                    "max": round(float(ms.max()), 3)},
        "final_hand_m": [round(float(v), 4) for v in state.body_T_hand.translation] if state else None,
    }


def register(sub: Any) -> None:
    """Add the command's parser."""
    from camteleop.robots.scenes import scene_names

    p = sub.add_parser("sim", help="run a simulated scene with a scripted target path through the safety layer",
                       description=__doc__)
    p.add_argument("--scene", default=None, choices=scene_names(), help="scene (default: sim.scene, tabletop)")
    p.add_argument("--steps", type=int, default=None, metavar="N",
                   help="safety ticks to run (default: the whole script, about 27 s of simulated time)")
    p.add_argument("--viewer", action="store_true", help="open the MuJoCo viewer and run in real time "
                   "(needs a display)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    add_config_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the scenario and print its summary; returns 0, or 1 if anything penetrated."""
    if args.steps is not None and args.steps < 1:
        raise InvalidInputError(f"--steps must be at least 1, got {args.steps}")
    cfg = config_from_args(args)
    summary = run_scenario(args.scene or cfg.sim.scene, args.steps, cfg.sim, cfg.safety, viewer=args.viewer)
    sys.stdout.write(json.dumps(summary, indent=None if args.json else 2) + "\n")
    return 1 if summary["penetrating_ticks"] else 0
