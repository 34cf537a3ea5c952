"""Collision-aware IK: accuracy, modes, unreachable targets, singularities, limits, and no penetration at 100 Hz.

Distances are measured on a separate collision model (no proxies) so the IK is not graded by its own numbers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from camteleop.config import SafetyConfig
from camteleop.errors import InvalidInputError
from camteleop.geometry import Pose, rotation_from_rotvec, rotvec_from_rotation
from camteleop.robots.base import ARM_LOWER_RAD, ARM_UPPER_RAD
from camteleop.robots.sim import READY_Q_RAD
from camteleop.robots.spot_model import BODY_HEIGHT_M

pytest.importorskip("mujoco")
pytest.importorskip("mink")
from camteleop.safety.collision import CollisionModel
from camteleop.safety.ik import CollisionAwareIK, CollisionLimit, tracking_error

CFG = SafetyConfig()
DT = 1.0 / CFG.rate_hz
SPEED = np.asarray(CFG.joint_speed_limits_rad_s)
ACCEL = np.asarray(CFG.joint_accel_limits_rad_s2)
PROPERTY = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def ik() -> CollisionAwareIK:
    return CollisionAwareIK("tabletop", CFG)


@pytest.fixture(scope="module")
def ik_empty() -> CollisionAwareIK:
    return CollisionAwareIK("empty", CFG)


@pytest.fixture(scope="module")
def meter() -> CollisionModel:
    return CollisionModel("tabletop", contact_distance_m=0.1, proxies=False)


def clearances(col: CollisionModel, q: np.ndarray, jaw: float) -> tuple[float, float]:
    """Smallest distance of arm/gripper to the scene, and between the arm's own links (capped at 0.1 m)."""
    col.set_configuration(q, jaw)
    n = col.collide()
    env = own = 0.1
    for i in range(n):
        g1, g2 = (int(g) for g in col.data.contact.geom[i])
        d = float(col.data.contact.dist[i])
        if col.is_self_pair(g1, g2):
            own = min(own, d)
        else:
            env = min(env, d)
    return env, own


def reference(ik: CollisionAwareIK, q: np.ndarray, target: Pose, speed: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """The safety layer's rate-limited reference: at most one tick of speed from the current hand pose."""
    rot, p = ik.hand_rt(q)
    dp = target.translation - p
    dist = float(np.linalg.norm(dp))
    if dist > speed * DT:
        dp *= speed * DT / dist
    rv = rotvec_from_rotation(target.rotation @ rot.T)
    angle = float(np.linalg.norm(rv))
    max_angle = CFG.max_angular_speed_rad_s * DT
    if angle > max_angle:
        rv *= max_angle / angle
    return rotation_from_rotvec(rv) @ rot, p + dp


def drive(ik: CollisionAwareIK, target: Pose, ticks: int, mode: str = "position_roll", q0=READY_Q_RAD,
          jaw: float = 0.0) -> tuple[np.ndarray, list]:
    """Run the IK at 100 Hz towards ``target``; return the joint history (ticks + 1, 6) and the steps."""
    q = np.array(q0, dtype=float)
    dq = np.zeros(6)
    qs, steps = [q.copy()], []
    for _ in range(ticks):
        step = ik.step(q, jaw, reference(ik, q, target), mode, dq)
        steps.append(step)
        q, dq = np.asarray(step.q_arm_rad), np.asarray(step.dq_arm_rad)
        qs.append(q.copy())
    return np.array(qs), steps


def assert_limits(qs: np.ndarray, steps: list) -> None:
    dq = np.diff(qs, axis=0)
    assert np.all(qs >= ARM_LOWER_RAD - 1e-9) and np.all(qs <= ARM_UPPER_RAD + 1e-9), "joint limit exceeded"
    assert np.all(np.abs(dq) <= SPEED * DT * (1 + 1e-6) + 1e-9), "joint speed exceeded"
    ddq = np.abs(np.diff(np.vstack([np.zeros(6), dq]), axis=0))
    relaxed = np.array([s.accel_relaxed for s in steps])
    assert np.all(ddq[~relaxed] <= ACCEL * DT * DT * (1 + 1e-6) + 1e-9), "acceleration exceeded"


# ---- accuracy ---------------------------------------------------------------------------------------------

front_q = st.tuples(st.floats(-0.8, 0.8), st.floats(-1.9, -0.6), st.floats(1.0, 2.6), st.floats(-1.0, 1.0),
                    st.floats(-1.2, 1.2), st.floats(-1.5, 1.5))


@PROPERTY
@given(q_goal=front_q)
def test_reachable_targets_are_reached_within_5mm_2deg(ik_empty: CollisionAwareIK, q_goal: tuple) -> None:
    q_goal = np.array(q_goal)
    goal = ik_empty.hand_pose(q_goal)
    env, own = clearances(ik_empty.collision, q_goal, 0.0)
    if env < 0.04 or own < 0.03:  # a goal too close to the body for the IK margins: not a fair target
        return
    sol = ik_empty.solve(goal, READY_Q_RAD, 0.0, "full", tol_m=0.002, tol_rad=math.radians(1.0))
    hand = ik_empty.hand_pose(sol.q_arm_rad)
    err_p, err_r = tracking_error(hand, goal, "full")
    assert err_p < 0.005 and err_r < math.radians(2.0), (err_p, math.degrees(err_r))


@pytest.mark.parametrize("mode", ["full", "position_roll", "position"])
def test_modes_track_their_components_at_100hz(ik: CollisionAwareIK, mode: str) -> None:
    start = ik.hand_pose(READY_Q_RAD)
    rot = rotation_from_rotvec([0.5, 0.25, -0.3]) @ start.rotation
    target = Pose(rot, start.translation + np.array([-0.05, 0.2, 0.1]))
    qs, steps = drive(ik, target, 250, mode)
    assert_limits(qs, steps)
    hand = ik.hand_pose(qs[-1])
    err_p, err_r = tracking_error(hand, target, mode)
    assert err_p < 0.005
    assert err_r < math.radians(2.0)
    if mode == "position":  # orientation free: it stays near the start rather than following the target
        assert tracking_error(hand, target, "full")[1] > math.radians(10)


def test_position_roll_tracks_roll_about_the_hand_x_axis(ik: CollisionAwareIK) -> None:
    start = ik.hand_pose(READY_Q_RAD)
    for roll in (-1.2, 0.6, 1.5):
        target = Pose(start.rotation @ rotation_from_rotvec([roll, 0.0, 0.0]), start.translation)
        qs, _ = drive(ik, target, 200, "position_roll")
        hand = ik.hand_pose(qs[-1])
        y = hand.rotation.T @ start.rotation[:, 1]
        assert -math.atan2(y[2], y[1]) == pytest.approx(roll, abs=math.radians(2.0))
        assert np.linalg.norm(hand.translation - start.translation) < 0.005


def test_unreachable_target_converges_to_the_closest_pose_without_oscillating(ik_empty: CollisionAwareIK) -> None:
    start = ik_empty.hand_pose(READY_Q_RAD)
    target = Pose(start.rotation, [2.0, 0.3, 0.4])
    qs, steps = drive(ik_empty, target, 400, "position")
    assert_limits(qs, steps)
    hands = np.array([ik_empty.hand_rt(q)[1] for q in qs[-100:]])
    dist = np.linalg.norm(hands - target.translation, axis=1)
    assert np.all(np.diff(dist) <= 1e-5), "the distance to the target went up again (oscillation)"
    assert np.max(np.linalg.norm(np.diff(hands, axis=0), axis=1)) < 2e-4  # settled
    shoulder = np.asarray(CFG.shoulder_m)
    # Closest reachable: the arm stretched towards the target (within 2 cm of the straight-line reach).
    reach = np.linalg.norm(hands[-1] - shoulder)
    assert reach > 0.90
    toward = (target.translation - shoulder) / np.linalg.norm(target.translation - shoulder)
    assert float(np.dot((hands[-1] - shoulder) / reach, toward)) > 0.98


def test_motion_slows_near_the_wrist_singularity_and_never_jumps(ik_empty: CollisionAwareIK) -> None:
    """el1 and wr1 align at wr0 = 0: drive full-pose targets through it, joint and hand steps stay bounded."""
    q_a = np.array([0.0, -1.6, 2.3, 0.8, 0.3, -0.8])
    q_b = np.array([0.0, -1.6, 2.3, -0.8, -0.3, 0.8])
    a, b = ik_empty.hand_pose(q_a), ik_empty.hand_pose(q_b)
    q = q_a.copy()
    dq = np.zeros(6)
    qs, steps, hands = [q.copy()], [], [a.translation]
    for k in range(300):
        s = min(1.0, k / 200)
        rv = rotvec_from_rotation(b.rotation @ a.rotation.T)
        target = Pose(rotation_from_rotvec(rv * s) @ a.rotation, a.translation + (b.translation - a.translation) * s)
        step = ik_empty.step(q, 0.0, reference(ik_empty, q, target), "full", dq)
        steps.append(step)
        q, dq = np.asarray(step.q_arm_rad), np.asarray(step.dq_arm_rad)
        qs.append(q.copy())
        hands.append(ik_empty.hand_rt(q)[1])
    qs_arr = np.array(qs)
    assert np.min(np.abs(qs_arr[:, 4])) < 0.05  # it did pass the singularity
    assert_limits(qs_arr, steps)
    hand_steps = np.linalg.norm(np.diff(np.array(hands), axis=0), axis=1)
    assert np.max(hand_steps) <= 0.5 * DT * 1.2
    assert tracking_error(ik_empty.hand_pose(q), b, "full")[0] < 0.005


# ---- collisions -------------------------------------------------------------------------------------------

def _into_table(ik: CollisionAwareIK, limit, ticks: int = 200) -> float:
    """Drive the hand straight down into the table top (no workspace clamp); return the smallest env distance."""
    import mink

    model = ik.collision.model
    config = mink.Configuration(model)
    frame = mink.FrameTask("hand", "site", position_cost=1.0, orientation_cost=0.3)
    posture = mink.PostureTask(model, cost=0.01)
    posture.set_target(config.q.copy())
    speeds = mink.VelocityLimit(model, dict(zip(("sh0", "sh1", "el0", "el1", "wr0", "wr1"), SPEED, strict=True)))
    q = config.q.copy()
    q[:6] = READY_Q_RAD
    config.update(q)
    start = ik.collision.hand_pose(config.data)
    target = Pose(start.rotation, start.translation + np.array([-0.1, 0.25, -0.6]))
    world = np.array([0.0, 0.0, BODY_HEIGHT_M])
    worst = 1.0
    for _ in range(ticks):
        rot, p = ik.collision.hand_rt(config.data)
        dp = target.translation - p
        dp *= min(1.0, 0.5 * DT / np.linalg.norm(dp))
        frame.set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot), p + dp + world))
        if isinstance(limit, CollisionLimit):
            limit.prepare(config.data)
        v = mink.solve_ik(config, [frame, posture], DT, "daqp", damping=1e-3,
                          limits=[mink.ConfigurationLimit(model), speeds, limit])
        q = config.q + v * DT
        q[6] = config.q[6]
        config.update(q)
        env, _ = clearances(_METER, q[:6], 0.0)
        worst = min(worst, env)
    return worst


_METER = CollisionModel("tabletop", contact_distance_m=0.1, proxies=False)


def test_mink_stock_limit_sinks_in_at_100hz_ours_keeps_the_margin(ik: CollisionAwareIK) -> None:
    """The dt scaling of mink 1.3's CollisionAvoidanceLimit, measured: at 100 Hz it lets the gripper through
    the margin; our displacement-bounded limit keeps it (same tasks, same pairs, same 2 cm margin)."""
    import mink

    col = ik.collision
    moving = [n for n, m in zip(col.geom_names, col.geom_moving, strict=True) if m and n != "arm_sh0_housing"]
    stock = mink.CollisionAvoidanceLimit(col.model, [(moving, ["env_table_top", "obj_cup", "obj_block"])],
                                         gain=0.85, minimum_distance_from_collisions=0.02,
                                         collision_detection_distance=0.06)
    ours = CollisionLimit(col, 0.02, 0.015, gain=0.5)
    stock_min = _into_table(ik, stock)
    ours_min = _into_table(ik, ours)
    assert ours_min >= 0.02 - 0.001, ours_min
    # If this fails, mink fixed its time scaling and our CollisionLimit could be retired.
    assert stock_min < 0.02 - 0.005, stock_min


_INSIDE = {  # targets inside things, body frame (no workspace clamp: the IK alone must stop at the margin)
    "table": (0.78, -0.05, -0.20),
    "cup": (0.68, 0.0, -0.08),
    "post": (0.45, 0.55, 0.10),
    "shelf_board": (0.95, 0.62, -0.07),
    "storage_box": (0.40, -0.60, -0.40),
    "body": (0.05, 0.0, 0.0),
    "front_legs": (0.30, 0.17, -0.30),
    "floor": (0.60, -0.45, -0.70),
}


@PROPERTY
@given(name=st.sampled_from(sorted(_INSIDE)), jitter=st.tuples(*[st.floats(-0.05, 0.05)] * 3),
       roll=st.floats(-1.5, 1.5), mode=st.sampled_from(["position", "position_roll", "full"]),
       jaw=st.sampled_from([0.0, 1.0]))
def test_targets_inside_obstacles_never_penetrate(ik: CollisionAwareIK, meter: CollisionModel, name: str,
                                                  jitter: tuple, roll: float, mode: str, jaw: float) -> None:
    start = ik.hand_pose(READY_Q_RAD)
    target = Pose(start.rotation @ rotation_from_rotvec([roll, 0.0, 0.0]), np.add(_INSIDE[name], jitter))
    qs, steps = drive(ik, target, 160, mode, jaw=jaw)
    assert_limits(qs, steps)
    worst_env = worst_own = 1.0
    for q in qs[::2]:
        env, own = clearances(meter, q, jaw)
        worst_env, worst_own = min(worst_env, env), min(worst_own, own)
    assert worst_env >= CFG.collision_margin_m - 0.001, (name, worst_env)
    assert worst_own >= CFG.self_collision_margin_m - 0.001, (name, worst_own)
    assert all(s.solved for s in steps)


def test_step_validates_its_inputs(ik: CollisionAwareIK) -> None:
    target = ik.hand_pose(READY_Q_RAD)
    with pytest.raises(InvalidInputError, match="finite"):
        ik.step([math.nan] * 6, 0.0, target)
    with pytest.raises(InvalidInputError, match="mode"):
        ik.step(READY_Q_RAD, 0.0, target, "sideways")
    with pytest.raises(InvalidInputError):
        ik.step([0.0] * 5, 0.0, target)


# ---- the lean QP and the collision rows against their references ------------------------------------------

def _near_obstacle_configs(ik: CollisionAwareIK, n: int, seed: int) -> list[np.ndarray]:
    """Random configurations with at least one constrained pair (the rows the tests below compare)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        q = np.clip(np.asarray(READY_Q_RAD) + rng.normal(0.0, 0.6, 6), ARM_LOWER_RAD, ARM_UPPER_RAD)
        ik._load(q, 0.0)
        ik.collision_limit.prepare(ik.configuration.data)
        if ik.collision_limit.rows:
            out.append(q)
    return out


def test_collision_rows_match_per_contact_mj_jac(ik: CollisionAwareIK) -> None:
    """The rows built from one Jacobian per body equal n . (J1(p1) - J2(p2)) from mj_jac at every witness point."""
    col, lim = ik.collision, ik.collision_limit
    model, data = col.model, ik.configuration.data
    jac = np.zeros((3, model.nv))
    mj_jac = col._mujoco.mj_jac
    rows = 0
    for q in _near_obstacle_configs(ik, 40, seed=5):
        ik._load(q, 0.3)
        lim.prepare(data)
        G, _ = lim.inequalities()
        idx = np.flatnonzero(data.contact.dist[:data.ncon] < col.contact_distance_m)
        assert len(idx) == lim.rows
        for row, i in zip(G, idx, strict=True):
            c = data.contact[int(i)]
            nrm, half = c.frame[:3], 0.5 * c.dist * c.frame[:3]
            want = np.zeros(model.nv)
            for g, point, sign in ((c.geom[1], c.pos + half, -1.0), (c.geom[0], c.pos - half, 1.0)):
                if not col.body_static[g]:
                    mj_jac(model, data, jac, None, point, int(col.geom_body[g]))
                    want += sign * (nrm @ jac)
            want[col.jaw_dofadr] = 0.0
            np.testing.assert_allclose(row, want, atol=1e-10)
            rows += 1
    assert rows > 100


def _reference_pair_minima(col: CollisionModel, data: object) -> tuple[dict[int, float], list[tuple[int, float]]]:
    """Per geom pair (one key for both orders), its closest contact within the detection distance; and per
    contact, its pair key and distance (the reference the lag offsets are compared with)."""
    contacts, n, ngeom = data.contact, data.ncon, col.model.ngeom  # type: ignore[attr-defined]
    minima: dict[int, float] = {}
    rows = []
    for i in range(n):
        d = float(contacts.dist[i])
        if d < col.contact_distance_m:
            g1, g2 = int(contacts.geom[i][0]), int(contacts.geom[i][1])
            key = min(g1, g2) * ngeom + max(g1, g2)
            minima[key] = min(d, minima.get(key, math.inf))
            rows.append((key, d))
    return minima, rows


def test_lag_offsets_match_the_per_pair_reference(ik: CollisionAwareIK) -> None:
    """The measured arm's per-pair distances and the lag offsets (built with per-pair arrays) equal the reference:
    per pair, the command's closest contact minus the measured arm's where the measured arm is closer, capped;
    every contact of that pair gets the offset on its margin."""
    rng = np.random.default_rng(12)
    col, lim = ik.collision, ik.collision_limit
    offsets = 0
    for q in _near_obstacle_configs(ik, 40, seed=13):
        q_meas = np.clip(q + rng.normal(0.0, 0.03, 6), ARM_LOWER_RAD, ARM_UPPER_RAD)
        col.set_configuration(q_meas, 0.0, ik._measured_data)
        lim.measure(ik._measured_data)
        measured, _ = _reference_pair_minima(col, ik._measured_data)
        assert lim.measured_minima == measured
        ik._load(q, 0.0)
        lim.prepare(ik.configuration.data)
        command, rows = _reference_pair_minima(col, ik.configuration.data)
        want = {key: min(d - measured[key], lim.max_lag_offset_m) for key, d in command.items()
                if key in measured and measured[key] < d}
        assert lim.lag_offsets == want
        margins = [(lim.self_margin_m if col.pair_self.flat[key] else lim.margin_m) + want.get(key, 0.0)
                   for key, _ in rows]
        np.testing.assert_array_equal(lim._gap, [d - m for (_, d), m in zip(rows, margins, strict=True)])
        offsets += len(want)
    lim.measured_minima = None
    assert offsets > 40


def test_lean_qp_matches_mink_solve_ik(ik: CollisionAwareIK) -> None:
    """The QP the IK hands to DAQP directly gives mink.solve_ik's step for the same tasks and limits."""
    import mink

    rng = np.random.default_rng(11)
    lim = ik.collision_limit
    compared = 0
    for q in _near_obstacle_configs(ik, 30, seed=6):
        ik._load(q, 0.0)
        lim.measured_minima = None
        lim.prepare(ik.configuration.data)
        rot, p = ik.hand_rt(q)
        ik._load(q, 0.0)
        ik._set_target((rot, p + rng.normal(0.0, 0.01, 3)), "position_roll")
        ik.posture_task.set_target(ik._posture_q)
        ik.accel_limit.dq_prev = rng.normal(0.0, 0.2, 6) * SPEED * DT
        ik._speed_limit.scale = float(rng.uniform(0.25, 1.0))
        for accel in (True, False):
            limits = [ik._position_limit, ik._speed_limit, lim] + ([ik.accel_limit] if accel else [])
            try:
                v = mink.solve_ik(ik.configuration, [ik.frame_task, ik.posture_task], DT, "daqp",
                                  damping=CFG.ik_damping, limits=limits)
                want = np.asarray(v) * DT
            except mink.NoSolutionFound:
                want = None
            got = ik._solve(ik._objective(), DT, accel=accel, collisions=True)
            assert (got is None) == (want is None)
            if got is not None:
                np.testing.assert_allclose(got, want, atol=1e-7)
                compared += 1
    assert compared > 40


def test_step_from_evaluated_joints_reuses_their_contacts_exactly(ik: CollisionAwareIK) -> None:
    """After evaluate() (the safety layer's check of the joints it sends) the next step from those joints builds
    the same rows from the same contacts; anything in between that changes the joints or the scene voids them."""
    rng = np.random.default_rng(8)
    for q in _near_obstacle_configs(ik, 15, seed=9):
        target = ik.hand_rt(q)
        target = (target[0], target[1] + rng.normal(0.0, 0.01, 3))
        ik.evaluate(q, 0.0)
        assert ik._contacts_current()
        reused = ik.step(q, 0.0, target, "position_roll", None, q_measured_rad=q)
        ik.hand_rt(q + 0.01, 0.0)  # other joints: the contacts are stale
        assert not ik._contacts_current()
        fresh = ik.step(q, 0.0, target, "position_roll", None, q_measured_rad=q)
        np.testing.assert_array_equal(reused.q_arm_rad, fresh.q_arm_rad)
        assert (reused.min_distance_m, reused.closest, reused.constrained_pairs) == \
            (fresh.min_distance_m, fresh.closest, fresh.constrained_pairs)
    q = _near_obstacle_configs(ik, 1, seed=10)[0]
    ik.evaluate(q, 0.0)
    ik._load(q, 0.0)
    assert ik._contacts_current()
    ik._load(q, 1.0)  # the jaw differs
    assert not ik._contacts_current()
    ik.evaluate(q, 0.0)
    ik.set_excluded_objects(())  # a scene change
    ik._load(q, 0.0)
    assert not ik._contacts_current()
