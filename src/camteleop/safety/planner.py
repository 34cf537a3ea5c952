"""Planned joint-space moves: OMPL RRTConnect, shortcutting, time parameterisation, dense re-check.

Used for large displacements (re-engagement after a loss, the grasp routine): the path is collision-free at the
checker's margin, validity-checked by OMPL at ``plan_resolution`` of the space's extent, shortcut, then timed
with a trapezoidal velocity profile per straight segment (the arm stops at each waypoint, so the commanded
motion is exactly the checked straight segments) within every joint's speed and acceleration limits, and
checked again densely before it is handed out. A straight start-goal segment that is already free skips OMPL.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from camteleop.config import SafetyConfig
from camteleop.errors import DependencyError, InvalidInputError
from camteleop.robots.base import NUM_ARM_JOINTS
from camteleop.safety.collision import CollisionChecker, arm_vector

log = logging.getLogger(__name__)


def _import_ompl() -> tuple[Any, Any, Any]:
    try:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou
    except ImportError as exc:
        raise DependencyError(f"OMPL is not available ({exc}); install it with: pip install ompl") from exc
    return ob, og, ou


@dataclass(frozen=True)
class _Segment:
    start: NDArray[np.float64]
    delta: NDArray[np.float64]
    t0_s: float
    duration_s: float
    accel_s: float  # time spent accelerating (and decelerating)
    peak: float  # peak of ds/dt
    rate: float  # d2s/dt2

    def s(self, t: float) -> float:
        """Path parameter in [0, 1] at ``t`` seconds into the segment."""
        t = min(max(t, 0.0), self.duration_s)
        ta, T = self.accel_s, self.duration_s
        if t < ta:
            return 0.5 * self.rate * t * t
        if t > T - ta:
            r = T - t
            return 1.0 - 0.5 * self.rate * r * r
        return 0.5 * self.rate * ta * ta + self.peak * (t - ta)


def _segment(start: NDArray[np.float64], end: NDArray[np.float64], t0: float, v_max: NDArray[np.float64],
             a_max: NDArray[np.float64]) -> _Segment:
    delta = end - start
    dist = np.abs(delta)
    moving = dist > 1e-12
    if not np.any(moving):
        return _Segment(start, delta, t0, 0.0, 0.0, 0.0, 0.0)
    # Bounds on the path parameter so that every joint stays within its own limits.
    sd = float(np.min(v_max[moving] / dist[moving]))
    sdd = float(np.min(a_max[moving] / dist[moving]))
    if sd * sd / sdd >= 1.0:  # never reaches cruise speed: triangle
        ta = math.sqrt(1.0 / sdd)
        return _Segment(start, delta, t0, 2.0 * ta, ta, sdd * ta, sdd)
    ta = sd / sdd
    cruise = (1.0 - sd * ta) / sd
    return _Segment(start, delta, t0, 2.0 * ta + cruise, ta, sd, sdd)


@dataclass(frozen=True, eq=False)
class JointTrajectory:
    """A timed joint path: straight segments between waypoints, each with a trapezoidal speed profile.

    Attributes:
        waypoints_rad: (K, 6) joint waypoints, radians (the first is the start).
        times_s: (K,) arrival time at each waypoint, seconds from the start.
    """

    waypoints_rad: NDArray[np.float64]
    times_s: NDArray[np.float64]
    _segments: tuple[_Segment, ...]

    @staticmethod
    def from_waypoints(waypoints_rad: ArrayLike, speed_limits_rad_s: ArrayLike,
                       accel_limits_rad_s2: ArrayLike) -> JointTrajectory:
        """Time a piecewise-linear path within per-joint speed and acceleration limits (rest at each waypoint)."""
        w = np.asarray(waypoints_rad, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != NUM_ARM_JOINTS or len(w) < 1 or not np.all(np.isfinite(w)):
            raise InvalidInputError(f"waypoints must be a finite (K, {NUM_ARM_JOINTS}) array, got shape {w.shape}")
        v = np.asarray(speed_limits_rad_s, dtype=np.float64)
        a = np.asarray(accel_limits_rad_s2, dtype=np.float64)
        if v.shape != (NUM_ARM_JOINTS,) or a.shape != (NUM_ARM_JOINTS,) or np.any(v <= 0) or np.any(a <= 0):
            raise InvalidInputError("speed and acceleration limits must be 6 positive numbers each")
        segments = []
        times = [0.0]
        for i in range(len(w) - 1):
            seg = _segment(w[i], w[i + 1], times[-1], v, a)
            segments.append(seg)
            times.append(times[-1] + seg.duration_s)
        w = w.copy()
        w.setflags(write=False)
        t = np.array(times)
        t.setflags(write=False)
        return JointTrajectory(w, t, tuple(segments))

    @property
    def duration_s(self) -> float:
        """Total time, seconds."""
        return float(self.times_s[-1])

    def sample(self, t_s: float) -> NDArray[np.float64]:
        """Joints at ``t_s`` seconds (clamped to [0, duration])."""
        if not self._segments or t_s <= 0.0:
            return self.waypoints_rad[0].copy()
        if t_s >= self.duration_s:
            return self.waypoints_rad[-1].copy()
        i = int(np.searchsorted(self.times_s, t_s, side="right")) - 1
        seg = self._segments[min(i, len(self._segments) - 1)]
        return np.asarray(seg.start + seg.delta * seg.s(t_s - seg.t0_s), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class PlanResult:
    """Outcome of :meth:`JointPlanner.plan`.

    Attributes:
        ok: A collision-free, timed trajectory was found and re-checked.
        trajectory: The trajectory (None when not ok).
        planning_time_s: Wall time spent, seconds.
        min_distance_m: Smallest clearance along the densely re-checked trajectory (capped at the checker's
            report distance); NaN when not ok.
        used_ompl: False when the straight segment was free and no search was needed.
        reason: Why it failed ("" when ok).
    """

    ok: bool
    trajectory: JointTrajectory | None
    planning_time_s: float
    min_distance_m: float
    used_ompl: bool = False
    reason: str = ""


class JointPlanner:
    """RRTConnect in the 6-D joint space of the arm, validated by a :class:`CollisionChecker`.

    Args:
        checker: The collision checker (its margin decides validity).
        config: Safety settings (timeout, resolution, speed and acceleration limits).
        seed: OMPL's random seed (set once per process, before the first plan), for reproducible runs.
    """

    def __init__(self, checker: CollisionChecker, config: SafetyConfig | None = None, seed: int | None = None) -> None:
        self.checker = checker
        self.config = config if config is not None else SafetyConfig()
        _, _, ou = _import_ompl()
        ou.setLogLevel(ou.LogLevel.LOG_WARN)
        if seed is not None:
            ou.RNG.setSeed(max(1, int(seed)))  # OMPL refuses 0
        col = checker.collision
        self.lower_rad = col.model.jnt_range[col.arm_qadr, 0].copy()
        self.upper_rad = col.model.jnt_range[col.arm_qadr, 1].copy()
        extent = float(np.linalg.norm(self.upper_rad - self.lower_rad))
        #: Largest joint step between two checked states, radians (the resolution as a share of the extent).
        self.check_step_rad = self.config.plan_resolution * extent

    def _search(self, start: NDArray[np.float64], goal: NDArray[np.float64],
                jaw_open_fraction: float) -> list[NDArray[np.float64]] | None:
        ob, og, _ = _import_ompl()
        cfg = self.config
        space = ob.RealVectorStateSpace(NUM_ARM_JOINTS)
        bounds = ob.RealVectorBounds(NUM_ARM_JOINTS)
        for i in range(NUM_ARM_JOINTS):
            bounds.setLow(i, float(self.lower_rad[i]))
            bounds.setHigh(i, float(self.upper_rad[i]))
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)
        is_valid = self.checker.is_valid
        buffer = np.zeros(NUM_ARM_JOINTS)

        def valid(state: Any) -> bool:
            for i in range(NUM_ARM_JOINTS):
                buffer[i] = state[i]
            return is_valid(buffer, jaw_open_fraction)

        setup.setStateValidityChecker(valid)
        info = setup.getSpaceInformation()
        info.setStateValidityCheckingResolution(cfg.plan_resolution)
        s, g = space.allocState(), space.allocState()
        for i in range(NUM_ARM_JOINTS):
            s[i] = float(start[i])
            g[i] = float(goal[i])
        setup.setStartAndGoalStates(s, g)
        setup.setPlanner(og.RRTConnect(info))
        status = setup.solve(cfg.plan_timeout_s)
        if not (bool(status) and setup.haveExactSolutionPath()):
            return None
        path = setup.getSolutionPath()
        # Shortcutting only: OMPL's full simplify() also smooths with B-splines (many more states and checks).
        simplifier = og.PathSimplifier(info)
        simplifier.reduceVertices(path)
        simplifier.partialShortcutPath(path)
        simplifier.reduceVertices(path)
        return [np.array([path.getState(k)[i] for i in range(NUM_ARM_JOINTS)])
                for k in range(path.getStateCount())]

    def _dense_check(self, waypoints: list[NDArray[np.float64]], jaw_open_fraction: float) -> tuple[bool, float, str]:
        """Check every segment at ``check_step_rad`` (the start apart)."""
        worst = self.checker.report_distance_m
        for a, b in itertools.pairwise(waypoints):
            report = self.checker.check_segment(a, b, jaw_open_fraction, max_step_rad=self.check_step_rad)
            if not report.ok:
                return False, report.min_distance_m, report.reason
            worst = min(worst, report.min_distance_m)
        return True, worst, ""

    def plan(self, q_start_rad: ArrayLike, q_goal_rad: ArrayLike, jaw_open_fraction: float) -> PlanResult:
        """Plan, shortcut, time and re-check a move from ``q_start_rad`` to ``q_goal_rad`` (jaw held)."""
        t0 = time.perf_counter()
        start, goal = arm_vector(q_start_rad, "q_start_rad"), arm_vector(q_goal_rad, "q_goal_rad")

        def fail(reason: str, used: bool = False) -> PlanResult:
            log.info("planning failed: %s", reason)
            return PlanResult(False, None, time.perf_counter() - t0, math.nan, used, reason)

        for label, q in (("start", start), ("goal", goal)):
            report = self.checker.check(q, jaw_open_fraction)
            if not report.ok:
                return fail(f"the {label} configuration is invalid: {report.reason}")
        straight = [start, goal]
        ok, _, _ = self._dense_check(straight, jaw_open_fraction)
        used_ompl = not ok
        waypoints: list[NDArray[np.float64]] | None = straight
        if used_ompl:
            waypoints = self._search(start, goal, jaw_open_fraction)
            if waypoints is None:
                return fail(f"RRTConnect found no path within {self.config.plan_timeout_s} s", True)
            waypoints[0], waypoints[-1] = start, goal
        assert waypoints is not None
        ok, worst, reason = self._dense_check(waypoints, jaw_open_fraction)
        if not ok:
            return fail(f"the simplified path failed the dense re-check: {reason}", used_ompl)
        traj = JointTrajectory.from_waypoints(np.array(waypoints), self.config.joint_speed_limits_rad_s,
                                              self.config.joint_accel_limits_rad_s2)
        elapsed = time.perf_counter() - t0
        log.debug("planned %d waypoints, %.2f s of motion, in %.1f ms (OMPL: %s)", len(waypoints), traj.duration_s,
                  elapsed * 1e3, used_ompl)
        return PlanResult(True, traj, elapsed, worst, used_ompl)


__all__ = ["JointPlanner", "JointTrajectory", "PlanResult"]
