"""The collision model and the command checker: real MuJoCo geometry, distances checked independently."""

from __future__ import annotations

import math

import numpy as np
import pytest

from camteleop.errors import InvalidInputError
from camteleop.geometry import Pose
from camteleop.robots import scenes, spot_model
from camteleop.robots.base import ARM_LOWER_RAD, ARM_UPPER_RAD, STOW_Q_RAD
from camteleop.robots.sim import READY_Q_RAD

mujoco = pytest.importorskip("mujoco")
from camteleop.safety.collision import CollisionChecker, CollisionModel  # noqa: E402

#: Upside down above the table: the closed jaw is 3 cm above the top, the open jaw swings into it.
UPSIDE_DOWN_OVER_TABLE_Q = (-0.956, -0.578, 2.125, 2.182, 1.553, 0.019)
#: The arm folded so that the palm sinks into the shoulder housing (the physics does not see this).
FOLDED_Q = (1.59, -1.07, 3.07, -0.45, 1.79, -0.49)


@pytest.fixture(scope="module")
def checker() -> CollisionChecker:
    return CollisionChecker("tabletop", margin_m=0.01, report_distance_m=0.05)


@pytest.fixture()
def clean(checker: CollisionChecker) -> CollisionChecker:
    checker.set_excluded_objects(())
    for o in checker.scene.objects:
        checker.set_object_pose(o.name, Pose(translation=np.subtract(o.pos_m, (0, 0, spot_model.BODY_HEIGHT_M))))
    return checker


def _random_q(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    return [rng.uniform(ARM_LOWER_RAD, ARM_UPPER_RAD) for _ in range(n)]


def test_contact_distances_match_mj_geom_distance(clean: CollisionChecker) -> None:
    """Every reported contact's distance is MuJoCo's own geom distance for that pair."""
    col = clean.collision
    fromto = np.zeros(6)
    checked = 0
    for q in _random_q(np.random.default_rng(0), 60):
        col.set_configuration(q, 0.3)
        n = col.collide()
        for i in range(n):
            g1, g2 = (int(g) for g in col.data.contact.geom[i])
            d = mujoco.mj_geomDistance(col.model, col.data, g1, g2, 1.0, fromto)
            pair_min = min(float(col.data.contact.dist[k]) for k in range(n)
                           if {int(x) for x in col.data.contact.geom[k]} == {g1, g2})
            assert pair_min == pytest.approx(d, abs=1e-3)
            checked += 1
    assert checked > 100


def test_checker_agrees_with_the_physics_model(clean: CollisionChecker) -> None:
    """The checker's clearance equals the simulation model's distances over every relevant pair."""
    model = scenes.build_model("tabletop", camera_width=16, camera_height=16)
    data = mujoco.MjData(model)
    moving = [model.geom(n).id for g in ("arm", "gripper") for n in spot_model.geom_names(model, g)
              if n != "arm_sh0_housing"]
    static = [model.geom(n).id for g in ("body", "legs", "environment", "objects")
              for n in spot_model.geom_names(model, g)]
    arm_q = [model.jnt_qposadr[model.joint(n).id] for n in ("sh0", "sh1", "el0", "el1", "wr0", "wr1")]
    fromto = np.zeros(6)
    rng = np.random.default_rng(1)
    compared = 0
    for q in _random_q(rng, 40):
        data.qpos[arm_q] = q
        mujoco.mj_kinematics(model, data)
        true = min(mujoco.mj_geomDistance(model, data, a, b, 0.05, fromto) for a in moving for b in static)
        got = clean.distance(q, 0.0)
        if true < 0.05:  # the self pairs can only make the checker's figure smaller
            assert got <= true + 1e-4
            compared += 1
    assert compared > 10


def test_resting_objects_feet_and_shoulder_are_not_collisions(clean: CollisionChecker) -> None:
    for q in (READY_Q_RAD, STOW_Q_RAD):
        report = clean.check(q, 0.0)
        assert report.ok, report
    # Nothing but arm/gripper pairs is ever reported.
    col = clean.collision
    col.set_configuration(np.array(READY_Q_RAD), 0.0)
    for i in range(col.collide()):
        g1, g2 = (int(g) for g in col.data.contact.geom[i])
        assert col.geom_moving[g1] or col.geom_moving[g2]


def test_stow_gap_is_reported_as_self_pair(clean: CollisionChecker) -> None:
    report = clean.check(STOW_Q_RAD, 0.0)
    assert report.closest == ("arm_upper", "arm_forearm")
    assert report.min_distance_m == pytest.approx(0.0157, abs=5e-4)


def test_self_collision_is_rejected_though_the_physics_ignores_it(clean: CollisionChecker) -> None:
    report = clean.check(FOLDED_Q, 0.0)
    assert not report.ok and report.min_distance_m < -0.02
    assert set(report.closest or ()) == {"arm_sh0_housing", "gripper_palm"}
    model = scenes.build_model("tabletop", camera_width=16, camera_height=16)
    data = mujoco.MjData(model)
    data.qpos[:6] = FOLDED_Q
    mujoco.mj_forward(model, data)
    names = {(model.geom(int(c.geom1)).name, model.geom(int(c.geom2)).name) for c in data.contact}
    assert not any({"arm_sh0_housing", "gripper_palm"} == set(n) for n in names)


def test_open_jaw_collision_is_seen(clean: CollisionChecker) -> None:
    closed = clean.check(UPSIDE_DOWN_OVER_TABLE_Q, 0.0)
    opened = clean.check(UPSIDE_DOWN_OVER_TABLE_Q, 1.0)
    assert closed.ok and closed.min_distance_m > 0.02
    assert not opened.ok and opened.min_distance_m < 0
    assert opened.closest == ("gripper_jaw", "env_table_top")
    assert "penetrates" in opened.reason


def test_excluded_object_may_be_touched_and_moved_objects_count(clean: CollisionChecker) -> None:
    q = np.array(READY_Q_RAD)
    clean.collision.set_configuration(q, 0.0)
    hand = clean.hand_pose()
    # Put the cup where the hand is: a collision.
    clean.set_object_pose("cup", Pose(translation=hand.translation - (0.0, 0.0, 0.05)))
    report = clean.check(q, 0.0)
    assert not report.ok and "obj_cup" in (report.closest or ())
    clean.set_excluded_objects(["cup"])
    assert clean.excluded_objects == frozenset({"cup"})
    assert clean.check(q, 0.0).ok
    assert clean.is_valid(q, 0.0)
    with pytest.raises(InvalidInputError, match="objects"):
        clean.set_excluded_objects(["no_such_thing"])


def _cup_under_the_hand(checker: CollisionChecker, q: np.ndarray, gap_m: float) -> None:
    """Put the cup under the hand so that the arm's clearance at ``q`` is ``gap_m`` (bisection on the distance)."""
    checker.collision.set_configuration(q, 0.0)
    hand = checker.hand_pose().translation
    lo, hi = 0.0, 0.4  # how far below the hand the cup's base is
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        checker.set_object_pose("cup", Pose(translation=hand - (0.0, 0.0, mid)))
        lo, hi = (mid, hi) if checker.distance(q, 0.0) < gap_m else (lo, mid)
    checker.set_object_pose("cup", Pose(translation=hand - (0.0, 0.0, hi)))


def _nudges(checker: CollisionChecker, q: np.ndarray, step_rad: float) -> list[tuple[float, np.ndarray]]:
    """Every one-joint nudge of ``q`` by ``step_rad`` with its clearance, the furthest from the cup first."""
    out = []
    for j in range(6):
        for sign in (1.0, -1.0):
            q2 = q.copy()
            q2[j] += sign * step_rad
            out.append((checker.distance(q2, 0.0), q2))
    return sorted(out, key=lambda item: -item[0])


def test_check_move_lets_an_arm_already_too_close_back_away_only(clean: CollisionChecker) -> None:
    """Something came within the margin of a still arm: moves that do not get closer pass, others do not."""
    q = np.array(READY_Q_RAD)
    _cup_under_the_hand(clean, q, 0.004)
    start = clean.check(q, 0.0)
    assert not start.ok and start.min_distance_m == pytest.approx(0.004, abs=1e-4)
    nudges = _nudges(clean, q, 0.002)
    (d_away, q_away), (d_closer, q_closer) = nudges[0], nudges[-1]
    assert start.min_distance_m < d_away < clean.margin_m and d_closer < start.min_distance_m
    away = clean.check_move(q, 0.0, clean.check(q_away, 0.0), q_away, 0.0)
    assert away.ok and away.backing_away and "obj_cup" in away.reason and away.min_distance_m == pytest.approx(d_away)
    closer = clean.check(q_closer, 0.0)
    assert clean.check_move(q, 0.0, closer, q_closer, 0.0) is closer and not closer.ok
    # The arm was clear: a move into the margin stays refused.
    _cup_under_the_hand(clean, q, 0.0105)
    assert clean.check(q, 0.0).ok
    d_in, q_in = _nudges(clean, q, 0.01)[-1]
    assert d_in < clean.margin_m
    into = clean.check(q_in, 0.0)
    assert not clean.check_move(q, 0.0, into, q_in, 0.0).ok
    # Non-finite joints and joint limits are never re-judged.
    for bad in (np.full(6, np.nan), np.asarray(ARM_UPPER_RAD) + 0.1):
        report = clean.check(bad, 0.0)
        assert not clean.check_move(q, 0.0, report, bad, 0.0).ok


def test_is_valid_agrees_with_check(clean: CollisionChecker) -> None:
    qs = _random_q(np.random.default_rng(2), 400)
    fast = [clean.is_valid(q, 0.5) for q in qs]
    full = [clean.check(q, 0.5).ok for q in qs]
    assert fast == full
    assert 0.2 < np.mean(fast) < 0.95  # both kinds occur


@pytest.mark.parametrize("self_margin", [None, 0.004, 0.02])
def test_is_valid_agrees_with_check_near_things_and_with_own_margins(self_margin: float | None) -> None:
    """The lean model's yes/no (contacts from the margins on) against the full check, where it is hardest: many
    configurations near obstacles and near the arm's own links, both jaw openings, an object excluded."""
    checker = CollisionChecker("tabletop", margin_m=0.012, self_margin_m=self_margin, report_distance_m=0.06)
    rng = np.random.default_rng(7)
    near = []
    for q in _random_q(rng, 4000):
        report = checker.check(q, 0.0)
        if math.isfinite(report.min_distance_m) and report.min_distance_m < 0.04:
            near.append(q)
    assert len(near) > 500
    for jaw, excluded in ((0.0, ()), (1.0, ()), (0.0, ("cup",))):
        checker.set_excluded_objects(excluded)
        fast = [checker.is_valid(q, jaw) for q in near]
        full = [checker.check(q, jaw).ok for q in near]
        assert fast == full
        assert 0.1 < np.mean(fast) < 0.9  # both kinds occur


def test_is_valid_agrees_with_check_at_the_joint_limits(clean: CollisionChecker) -> None:
    """One joint at a time just inside, at, and just outside its limit (the 1e-9 rad tolerance included), or not
    finite: is_valid's unrolled limit test gives check's verdict."""
    lower, upper = clean._lower, clean._upper
    clear = [q for q in _random_q(np.random.default_rng(3), 200) if clean.check(q, 0.0).ok][:12]
    assert len(clear) == 12
    judged = 0
    for q0 in clear:
        for j in range(len(q0)):
            for value in (lower[j] - 1e-6, lower[j] - 1e-9, lower[j], lower[j] + 1e-9, upper[j] - 1e-9, upper[j],
                          upper[j] + 1e-9, upper[j] + 1e-6, math.nan, math.inf, -math.inf):
                q = np.array(q0, dtype=np.float64)
                q[j] = value
                assert clean.is_valid(q, 0.0) == clean.check(q, 0.0).ok, (j, value)
                judged += 1
    assert judged == 12 * 6 * 11


def test_bad_configurations_are_rejected_with_a_reason(clean: CollisionChecker) -> None:
    nan = clean.check([math.nan, 0, 0, 0, 0, 0], 0.0)
    assert not nan.ok and "non-finite" in nan.reason and math.isnan(nan.min_distance_m)
    assert not clean.is_valid(np.array([math.inf, 0, 0, 0, 0, 0]), 0.0)
    assert not clean.is_valid(np.array([math.nan, 0, 0, 0, 0, 0]), 0.0)
    assert not clean.is_valid(READY_Q_RAD, math.nan)
    assert not clean.is_valid([0.0, 1.0, 1.0, 0.0, 0.0, 0.0], 0.0)  # sh1 above its limit
    assert clean.is_valid(list(READY_Q_RAD), 0.0) == clean.is_valid(np.asarray(READY_Q_RAD, dtype=np.float32), 0.0)
    assert not clean.check(READY_Q_RAD, math.nan).ok
    limits = clean.check([0.0, 1.0, 1.0, 0.0, 0.0, 0.0], 0.0)  # sh1 above its 0.52 rad limit
    assert not limits.ok and "sh1" in limits.reason
    with pytest.raises(InvalidInputError, match="6 joint"):
        clean.check([0.0, 1.0], 0.0)
    with pytest.raises(InvalidInputError):
        clean.check("abc", 0.0)


def test_segment_check_finds_a_collision_between_free_ends(clean: CollisionChecker) -> None:
    """Swinging sh0 with the arm raised passes the hand through the post; both ends are free."""
    a = np.array([1.1, -1.83, 2.2, 0.0, -0.74, 0.0])
    b = np.array([1.5, -1.83, 2.2, 0.0, -0.74, 0.0])
    assert clean.check(a, 0.0).ok and clean.check(b, 0.0).ok
    seg = clean.check_segment(a, b, 0.0, max_step_rad=0.01)
    assert not seg.ok
    assert "env_post" in (seg.closest or ())
    assert clean.check_segment(a, a, 0.0).ok
    assert not clean.check_segment(a, [math.nan] * 6, 0.0).ok


def test_model_construction_errors() -> None:
    with pytest.raises(InvalidInputError):
        CollisionModel("tabletop", contact_distance_m=0.0)
    with pytest.raises(InvalidInputError):
        CollisionChecker("tabletop", margin_m=0.1, report_distance_m=0.05)
    from camteleop.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown scene"):
        CollisionModel("no_such_scene")


def test_proxies_sit_at_capsule_ends() -> None:
    col = CollisionModel("empty", contact_distance_m=0.06, proxies=True)
    model = col.model
    upper = model.geom("arm_upper").id
    ends = [model.geom(f"arm_upper_proxy_{e}").id for e in ("a", "b")]
    col.set_configuration(np.array(READY_Q_RAD), 0.0)
    half = model.geom_size[upper][1]
    centre = col.data.geom_xpos[upper]
    for g in ends:
        assert model.geom_size[g][0] == pytest.approx(model.geom_size[upper][0])
        assert np.linalg.norm(col.data.geom_xpos[g] - centre) == pytest.approx(half, abs=1e-9)
    assert col.pair_name(ends[0], model.geom("body_box").id) == ("arm_upper", "body_box")


def test_check_on_the_ik_model_gives_the_checkers_verdict() -> None:
    """The safety layer checks the joints it sends on the IK's model (same scene, capsule-end proxies, contacts to
    the report distance): the verdict equals the checker's own at its margins, and so do the distance and the
    closest pair when nothing penetrates (MuJoCo's depths of a capsule and of its end spheres differ)."""
    pytest.importorskip("mink")
    from camteleop.config import SafetyConfig
    from camteleop.safety.ik import CollisionAwareIK

    cfg = SafetyConfig()
    ik = CollisionAwareIK("tabletop", cfg)
    checker = CollisionChecker("tabletop", margin_m=cfg.check_margin_m, report_distance_m=cfg.detection_distance_m)
    assert checker.can_judge(ik.collision)
    assert not checker.can_judge(CollisionModel("tabletop", contact_distance_m=0.03))
    assert not CollisionChecker("tabletop", margin_m=0.01, report_distance_m=0.1).can_judge(ik.collision)
    rng = np.random.default_rng(4)
    rejected = close = 0
    for jaw, excluded in ((0.0, ()), (1.0, ()), (0.3, ("cup",))):
        checker.set_excluded_objects(excluded)
        ik.set_excluded_objects(excluded)
        for q in _random_q(rng, 700):
            own = checker.check(q, jaw)
            on_ik = checker.check(q, jaw, evaluate=ik.evaluate)
            assert on_ik.ok == own.ok
            if own.min_distance_m < 0.0:  # penetration depths differ between a capsule and its end spheres
                assert not on_ik.ok and on_ik.min_distance_m < 0.0
                rejected += 1
                continue
            assert on_ik.min_distance_m == pytest.approx(own.min_distance_m, abs=1e-9)
            if own.min_distance_m < checker.report_distance_m - 1e-6:
                if set(on_ik.closest or ()) != set(own.closest or ()):  # a tie (the order follows geom ids)
                    col = checker.collision
                    a, b = (col.model.geom(name).id for name in on_ik.closest or ())
                    tie = mujoco.mj_geomDistance(col.model, col.data, a, b, 0.1, None)
                    assert tie == pytest.approx(own.min_distance_m, abs=1e-6)
                close += 1
            assert (on_ik.reason == "") == (own.reason == "")
            rejected += not own.ok
    assert rejected > 200 and close > 500


def test_check_on_another_model_falls_back_when_its_objects_differ() -> None:
    """An object moved on the checker only: the check on the IK's model would miss it, so the checker's own runs."""
    pytest.importorskip("mink")
    from camteleop.config import SafetyConfig
    from camteleop.safety.ik import CollisionAwareIK

    cfg = SafetyConfig()
    ik = CollisionAwareIK("tabletop", cfg)
    checker = CollisionChecker("tabletop", margin_m=cfg.check_margin_m, report_distance_m=cfg.detection_distance_m)
    q = np.array(READY_Q_RAD)
    checker.collision.set_configuration(q, 0.0)
    checker.set_object_pose("cup", Pose(translation=checker.hand_pose().translation - (0.0, 0.0, 0.05)))
    assert not checker.check(q, 0.0).ok
    assert not checker.check(q, 0.0, evaluate=ik.evaluate).ok
    ik.set_object_pose("cup", checker.collision.object_pose("cup"))
    assert not checker.check(q, 0.0, evaluate=ik.evaluate).ok
    checker.set_excluded_objects(["cup"])
    assert checker.check(q, 0.0).ok
    assert checker.check(q, 0.0, evaluate=ik.evaluate).ok  # excluded on the checker only: its own verdict
