"""OMPL joint-space planning: collision-free when checked densely, timed within the limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from camteleop.config import SafetyConfig
from camteleop.errors import InvalidInputError
from camteleop.robots.base import ARM_LOWER_RAD, ARM_UPPER_RAD, STOW_Q_RAD
from camteleop.robots.sim import READY_Q_RAD

pytest.importorskip("mujoco")
pytest.importorskip("ompl")
from camteleop.safety.collision import CollisionChecker
from camteleop.safety.planner import JointPlanner, JointTrajectory

CFG = SafetyConfig()
SPEED = np.asarray(CFG.joint_speed_limits_rad_s)
ACCEL = np.asarray(CFG.joint_accel_limits_rad_s2)
#: The arm raised, sh0 swinging across the post (the straight joint segment goes through it).
POST_LEFT = (1.1, -1.83, 2.2, 0.0, -0.74, 0.0)
POST_RIGHT = (1.5, -1.83, 2.2, 0.0, -0.74, 0.0)


@pytest.fixture(scope="module")
def checker() -> CollisionChecker:
    return CollisionChecker("tabletop", margin_m=CFG.check_margin_m, report_distance_m=0.06)


@pytest.fixture(scope="module")
def planner(checker: CollisionChecker) -> JointPlanner:
    return JointPlanner(checker, CFG, seed=7)


def _hard_pairs(checker: CollisionChecker, planner: JointPlanner, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Seeded start/goal pairs, both free, whose straight segment collides."""
    rng = np.random.default_rng(3)
    out = [(np.array(POST_LEFT), np.array(POST_RIGHT))]
    while len(out) < n:
        a, b = rng.uniform(ARM_LOWER_RAD, ARM_UPPER_RAD), rng.uniform(ARM_LOWER_RAD, ARM_UPPER_RAD)
        if checker.is_valid(a, 0.0) and checker.is_valid(b, 0.0) and not checker.check_segment(
                a, b, 0.0, planner.check_step_rad).ok:
            out.append((a, b))
    return out


def _dense(traj: JointTrajectory, step_rad: float = 0.002) -> np.ndarray:
    """The trajectory sampled so that no joint moves more than ``step_rad`` between samples."""
    qs = [traj.waypoints_rad[0]]
    for a, b in zip(traj.waypoints_rad[:-1], traj.waypoints_rad[1:], strict=True):
        n = max(1, math.ceil(float(np.max(np.abs(b - a))) / step_rad))
        qs += [a + (b - a) * (k / n) for k in range(1, n + 1)]
    return np.array(qs)


def test_plans_are_collision_free_when_checked_densely(checker: CollisionChecker, planner: JointPlanner) -> None:
    for a, b in _hard_pairs(checker, planner, 4):
        result = planner.plan(a, b, 0.0)
        assert result.ok, result.reason
        assert result.used_ompl
        traj = result.trajectory
        assert traj is not None
        np.testing.assert_allclose(traj.waypoints_rad[0], a)
        np.testing.assert_allclose(traj.waypoints_rad[-1], b)
        dense = _dense(traj)
        distances = [checker.distance(q, 0.0) for q in dense]
        assert min(distances) >= CFG.check_margin_m, min(distances)
        assert result.min_distance_m == pytest.approx(min(distances), abs=0.003)
        # What is executed (samples in time) lies on the checked segments.
        for t in np.linspace(0.0, traj.duration_s, 60):
            assert checker.is_valid(traj.sample(t), 0.0)


def test_time_parameterisation_respects_speed_and_acceleration(checker: CollisionChecker,
                                                              planner: JointPlanner) -> None:
    a, b = _hard_pairs(checker, planner, 2)[1]
    traj = planner.plan(a, b, 0.0).trajectory
    assert traj is not None
    dt = 0.001
    t = np.arange(0.0, traj.duration_s + dt, dt)
    q = np.array([traj.sample(x) for x in t])
    v = np.diff(q, axis=0) / dt
    acc = np.diff(v, axis=0) / dt
    assert np.all(np.abs(v) <= SPEED * 1.001 + 1e-6)
    assert np.all(np.abs(acc) <= ACCEL * 1.01 + 1e-3)
    assert np.max(np.abs(v[:3])) < 0.05 and np.max(np.abs(v[-3:])) < 0.05  # starts and ends at rest
    for wp, tw in zip(traj.waypoints_rad, traj.times_s, strict=True):
        np.testing.assert_allclose(traj.sample(float(tw)), wp, atol=1e-9)
    # The slowest joint reaches its speed limit on a long segment (the profile is not needlessly slow).
    long = JointTrajectory.from_waypoints([[0.0] * 6, [2.0, 0, 0, 0, 0, 0]], SPEED, ACCEL)
    v_long = np.diff([long.sample(x)[0] for x in np.arange(0, long.duration_s, dt)]) / dt
    assert np.max(v_long) == pytest.approx(SPEED[0], rel=0.01)
    assert long.duration_s == pytest.approx(2.0 / SPEED[0] + SPEED[0] / ACCEL[0], rel=1e-6)


def test_free_straight_segment_needs_no_search(planner: JointPlanner) -> None:
    result = planner.plan(STOW_Q_RAD, READY_Q_RAD, 0.0)
    assert result.ok and not result.used_ompl
    assert result.trajectory is not None and len(result.trajectory.waypoints_rad) == 2


def test_invalid_start_or_goal_fails_with_a_reason(planner: JointPlanner) -> None:
    folded = (1.59, -1.07, 3.07, -0.45, 1.79, -0.49)  # palm inside the shoulder housing
    result = planner.plan(READY_Q_RAD, folded, 0.0)
    assert not result.ok and result.trajectory is None
    assert "goal" in result.reason and "gripper_palm" in result.reason
    assert "start" in planner.plan(folded, READY_Q_RAD, 0.0).reason
    with pytest.raises(InvalidInputError):
        planner.plan([0.0] * 3, READY_Q_RAD, 0.0)


def test_trajectory_input_validation() -> None:
    with pytest.raises(InvalidInputError):
        JointTrajectory.from_waypoints([[0.0] * 5], SPEED, ACCEL)
    with pytest.raises(InvalidInputError):
        JointTrajectory.from_waypoints([[math.nan] * 6], SPEED, ACCEL)
    with pytest.raises(InvalidInputError):
        JointTrajectory.from_waypoints([[0.0] * 6, [1.0] * 6], -SPEED, ACCEL)
    still = JointTrajectory.from_waypoints([[0.5] * 6, [0.5] * 6], SPEED, ACCEL)
    assert still.duration_s == 0.0
    np.testing.assert_allclose(still.sample(1.0), [0.5] * 6)
