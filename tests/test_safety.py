"""The safety layer on the simulated Spot (real MuJoCo physics): no penetration, limits, deadman, faults.

Clearances are measured on the simulation's own model with ``mj_geomDistance`` (not with the safety layer's
collision model), at the joints the physics reached, not at the commanded ones.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from camteleop.config import SafetyConfig, SimConfig
from camteleop.errors import InvalidInputError
from camteleop.geometry import Pose, rotation_angle_rad, rotation_from_rotvec
from camteleop.robots import spot_model
from camteleop.robots.base import ARM_LOWER_RAD, ARM_UPPER_RAD, RobotBackend

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("mink")
pytest.importorskip("ompl")
from camteleop.robots.sim import READY_Q_RAD, SimRobot  # noqa: E402
from camteleop.safety import SafetyDecision, SafetyLayer  # noqa: E402
from camteleop.safety.filter import ON_TARGET_M  # noqa: E402
from camteleop.types import ArmCommand, CommandSource, ControlMode  # noqa: E402

CFG = SafetyConfig()
DT = 1.0 / CFG.rate_hz
SPEED = np.asarray(CFG.joint_speed_limits_rad_s)
TOL_M = 0.002  # the issue: minimum clearance within 2 mm of the configured margin
UPSIDE_DOWN_OVER_TABLE_Q = (-0.956, -0.578, 2.125, 2.182, 1.553, 0.019)
# No shrinking: each example is seconds of physics; the failing example is reported as generated.
PROPERTY = settings(max_examples=8, deadline=None, phases=[Phase.explicit, Phase.reuse, Phase.generate],
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


class PhysicsClearance:
    """Smallest distances in the simulation itself: arm/gripper to the scene, and the arm's own links."""

    def __init__(self, robot: SimRobot) -> None:
        m = robot.model
        self.model, self.data = m, robot.data
        moving = [m.geom(n).id for g in ("arm", "gripper") for n in spot_model.geom_names(m, g)
                  if n != "arm_sh0_housing"]  # its gap to the body never changes (it spins on the sh0 axis)
        static = [m.geom(n).id for g in ("body", "legs", "environment", "objects")
                  for n in spot_model.geom_names(m, g)]
        self.env_pairs = np.array([(a, b) for a in moving for b in static])
        self.self_pairs = np.array([(m.geom(a).id, m.geom(b).id) for a, b in spot_model.ARM_SELF_COLLISION_PAIRS])
        self._ft = np.zeros(6)

    def _min(self, pairs: np.ndarray, cap: float = 0.1) -> tuple[float, tuple[str, str] | None]:
        d = self.data
        rb = self.model.geom_rbound
        plane = self.model.geom_type[pairs[:, 1]] == mujoco.mjtGeom.mjGEOM_PLANE
        gap = np.linalg.norm(d.geom_xpos[pairs[:, 0]] - d.geom_xpos[pairs[:, 1]], axis=1) - rb[pairs[:, 0]] - \
            rb[pairs[:, 1]]
        gap[plane] = d.geom_xpos[pairs[plane, 0], 2] - rb[pairs[plane, 0]]  # the floor is z = 0
        best, name = cap, None
        for a, b in pairs[gap < cap]:
            dist = mujoco.mj_geomDistance(self.model, d, int(a), int(b), cap, self._ft)
            if dist < best:
                best, name = dist, (self.model.geom(int(a)).name, self.model.geom(int(b)).name)
        return best, name

    def measure(self) -> tuple[float, float, tuple[str, str] | None]:
        env, name = self._min(self.env_pairs)
        own, _ = self._min(self.self_pairs)
        return env, own, name


@pytest.fixture(scope="module")
def robot():
    r = SimRobot(SimConfig(camera_width=64, camera_height=48, initial_pose="ready"))
    r.connect()
    yield r
    r.disconnect()


@pytest.fixture()
def layer(robot: SimRobot) -> SafetyLayer:
    robot.reset(READY_Q_RAD, 0.0)
    return SafetyLayer(robot, robot.scene, CFG, planner_seed=3)


def cmd(t: float, p, rot=None, gripper: float | None = None, mode: str = "position_roll",
        planned: bool = False) -> ArmCommand:
    rot = np.eye(3) if rot is None else rot
    return ArmCommand(t, Pose(rot, np.asarray(p, dtype=float)), gripper, CommandSource.MANUAL, ControlMode.MANUAL,
                      track_orientation=mode, planned=planned, reason="test")


class Run:
    """Tick the layer and the physics together, recording what was sent and what the arm did."""

    def __init__(self, layer: SafetyLayer, robot: SimRobot, clearance: PhysicsClearance | None = None) -> None:
        self.layer, self.robot, self.clearance = layer, robot, clearance
        self.k = 0
        self.decisions: list[SafetyDecision] = []
        self.q_meas: list[np.ndarray] = []
        self.hand_meas: list[np.ndarray] = []
        self.env_min, self.self_min = math.inf, math.inf
        self.closest: tuple[str, str] | None = None
        self.penetrations = 0

    @property
    def now(self) -> float:
        return self.k * DT

    def ticks(self, n: int, make: Callable[[float], ArmCommand | None], measure_every: int = 2) -> SafetyDecision:
        for _ in range(n):
            d = self.layer.tick(make(self.now), self.now)
            self.decisions.append(d)
            self.robot.advance(DT)
            self.k += 1
            if self.robot.fault is not None:
                continue
            st_ = self.robot.state()
            self.q_meas.append(st_.q_arm_rad.copy())
            self.hand_meas.append(st_.body_T_hand.translation.copy())
            if self.clearance is not None and self.k % measure_every == 0:
                env, own, name = self.clearance.measure()
                if env < self.env_min:
                    self.env_min, self.closest = env, name
                self.self_min = min(self.self_min, own)
            if any((c.group1 in ("arm", "gripper")) != (c.group2 in ("arm", "gripper")) and c.dist_m < 0
                   for c in self.robot.contacts()):
                self.penetrations += 1
        return self.decisions[-1]

    def sent_q(self) -> np.ndarray:
        return np.array([d.sent.q_arm_rad for d in self.decisions if d.sent is not None])

    def assert_safe(self, env_margin_m: float = CFG.collision_margin_m) -> None:
        assert self.penetrations == 0
        assert self.env_min >= env_margin_m - TOL_M, (self.env_min, self.closest)
        assert self.self_min >= CFG.self_collision_margin_m - TOL_M, self.self_min
        assert self.env_min >= 0.0
        q = self.sent_q()
        assert np.all(q >= ARM_LOWER_RAD - 1e-9) and np.all(q <= ARM_UPPER_RAD + 1e-9)
        qm = np.array(self.q_meas)
        assert np.all(qm >= ARM_LOWER_RAD - 0.01) and np.all(qm <= ARM_UPPER_RAD + 0.01)

    def assert_speeds(self, hand_limit_m_s: float = CFG.max_linear_speed_m_s) -> None:
        sent = [d.sent for d in self.decisions if d.sent is not None]
        q = np.array([s.q_arm_rad for s in sent])
        assert np.all(np.abs(np.diff(q, axis=0)) <= SPEED * DT * 1.000001 + 1e-9), "commanded joint speed"
        hands = np.array([s.body_T_hand_target.translation for s in sent if s.body_T_hand_target is not None])
        step = np.linalg.norm(np.diff(hands, axis=0), axis=1)
        assert np.all(step <= hand_limit_m_s * DT * 1.03), f"commanded hand speed {step.max() / DT:.3f} m/s"
        # The simulated arm itself (servos track the commands with some lag and overshoot).
        qd = np.abs(np.diff(np.array(self.q_meas), axis=0)) / DT
        assert np.all(qd <= SPEED * 1.3), f"measured joint speed {np.max(qd / SPEED):.2f} x the limit"
        hd = np.linalg.norm(np.diff(np.array(self.hand_meas), axis=0), axis=1) / DT
        assert np.max(hd) <= hand_limit_m_s * 1.3, f"measured hand speed {np.max(hd):.3f} m/s"


_INSIDE = {  # body frame
    "table": (0.78, -0.05, -0.20),
    "cup": (0.68, 0.0, -0.08),
    "chips_can": (0.72, 0.16, -0.02),
    "post": (0.45, 0.55, 0.10),
    "shelf": (0.95, 0.62, -0.07),
    "storage_box": (0.40, -0.60, -0.35),
    "body": (0.05, 0.0, 0.0),
    "legs": (0.30, 0.17, -0.30),
    "floor": (0.60, -0.45, -0.70),
}


@PROPERTY
@given(names=st.lists(st.sampled_from(sorted(_INSIDE)), min_size=2, max_size=3),
       jitter=st.tuples(*[st.floats(-0.04, 0.04)] * 3), roll=st.floats(-1.2, 1.2),
       mode=st.sampled_from(["position", "position_roll", "full"]))
def test_targets_inside_everything_never_penetrate(robot: SimRobot, names: list[str], jitter: tuple, roll: float,
                                                   mode: str) -> None:
    robot.reset(READY_Q_RAD, 0.0)
    layer = SafetyLayer(robot, robot.scene, CFG, planner_seed=3)
    run = Run(layer, robot, PhysicsClearance(robot))
    rot = rotation_from_rotvec([0.0, 0.3, 0.0]) @ rotation_from_rotvec([roll, 0.0, 0.0])
    for name in names:
        target = np.add(_INSIDE[name], jitter)
        run.ticks(110, lambda t, p=target: cmd(t, p, rot, mode=mode))
    run.assert_safe()
    run.assert_speeds()
    assert layer.counters.clamped_workspace + layer.counters.followed + layer.counters.planned_moves > 0


def test_scripted_sweep_through_the_cluttered_scene(robot: SimRobot) -> None:
    from camteleop.cli.sim import scripted_commands

    with SimRobot(SimConfig(scene="cluttered", camera_width=64, camera_height=48, initial_pose="ready")) as r:
        layer = SafetyLayer(r, r.scene, CFG, planner_seed=3)
        p0 = r.state().body_T_hand.translation
        commands = list(scripted_commands(DT, 1400, (float(p0[0]), float(p0[1]), float(p0[2]))))
        run = Run(layer, r, PhysicsClearance(r))
        run.ticks(len(commands), lambda t: commands[round(t / DT)], measure_every=3)
        run.assert_safe()
        run.assert_speeds()
        c = layer.counters
        assert c.clamped_workspace > 0 and c.held_reengaging > 0
        assert c.min_clearance_m >= CFG.collision_margin_m - 1e-3


def test_reaches_a_free_target_within_5mm(layer: SafetyLayer, robot: SimRobot) -> None:
    start = robot.state().body_T_hand
    goal = Pose(start.rotation @ rotation_from_rotvec([0.4, 0.0, 0.0]), start.translation + np.array([-0.1, -0.2, 0.1]))
    run = Run(layer, robot)
    # Re-engagement runs at reengage_speed_m_s (slower still near the elbow's self-collision margin): 3 s.
    last = run.ticks(300, lambda t: cmd(t, goal.translation, goal.rotation, mode="full"))
    assert last.action == "follow"
    hand = robot.state().body_T_hand
    assert np.linalg.norm(hand.translation - goal.translation) < 0.005
    assert rotation_angle_rad(hand.rotation, goal.rotation) < math.radians(2.0)
    run.assert_speeds()


def test_stale_commands_hold_the_arm_and_the_gripper(layer: SafetyLayer, robot: SimRobot,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    start = robot.state().body_T_hand.translation
    run = Run(layer, robot)
    run.ticks(20, lambda t: cmd(t, start, gripper=0.0))  # engaged, gripper closed
    frozen = cmd(run.now, start + np.array([0.0, 0.3, 0.0]), gripper=1.0)  # then the observations stop
    caplog.set_level(logging.INFO, logger="camteleop.safety")
    run.ticks(100, lambda t: frozen)
    stale = [d for d in run.decisions[20:] if d.held_stale]
    assert len(stale) >= 100 - round(CFG.stale_after_s / DT) - 1
    assert all(d.action == "hold" for d in stale)
    # Holding: the arm did not chase the stale target beyond where it was when the command went stale.
    hand = robot.state().body_T_hand.translation
    assert abs(hand[1] - start[1]) < 0.5 * (CFG.stale_after_s + 0.1)
    held_q = [d.sent.q_arm_rad for d in stale if d.sent is not None]
    assert np.ptp(np.array(held_q), axis=0).max() == 0.0  # the same verified command, re-sent
    # It was fresh for stale_after_s while asking to open, so the jaw opened; holding kept that, nothing else.
    assert {d.sent.gripper_open_fraction for d in stale if d.sent is not None} == {1.0}
    assert robot.state().gripper_open_fraction > 0.9
    assert "stale" in caplog.text
    # Rate-limited logging: 100 stale ticks in well under a second of wall time -> very few lines.
    assert sum("stale command" in r.getMessage() for r in caplog.records) <= 2


def test_missing_commands_hold(layer: SafetyLayer, robot: SimRobot) -> None:
    run = Run(layer, robot)
    d = run.ticks(30, lambda t: None)
    assert d.held_no_command and d.action == "hold"
    assert np.max(np.abs(robot.state().q_arm_rad - READY_Q_RAD)) < 0.01
    assert layer.counters.held_no_command == 30


def test_nan_and_inf_targets_are_rejected(
    layer: SafetyLayer, robot: SimRobot, caplog: pytest.LogCaptureFixture
) -> None:
    with pytest.raises(InvalidInputError):
        Pose(np.eye(3), [math.nan, 0.0, 0.0])  # the types refuse them...
    start = robot.state().body_T_hand.translation
    run = Run(layer, robot)
    run.ticks(20, lambda t: cmd(t, start, gripper=0.0))
    q_before = robot.state().q_arm_rad.copy()

    def corrupted(t: float, value: float) -> ArmCommand:  # ...so corrupt one after construction
        c = cmd(t, start, gripper=1.0)
        assert c.body_T_hand_target is not None
        object.__setattr__(c.body_T_hand_target, "translation", np.array([value, 0.0, 0.3]))
        return c

    caplog.set_level(logging.WARNING, logger="camteleop.safety")
    for value in (math.nan, math.inf, -math.inf):
        d = run.ticks(10, lambda t, v=value: corrupted(t, v))
        assert d.rejected_nan and d.action == "hold" and "non-finite" in d.reason
    assert np.max(np.abs(robot.state().q_arm_rad - q_before)) < 0.01
    assert robot.state().gripper_open_fraction < 0.05
    assert layer.counters.rejected_nan == 30
    assert "non-finite" in caplog.text


def test_far_outside_the_workspace_is_clamped_to_the_reach(layer: SafetyLayer, robot: SimRobot) -> None:
    run = Run(layer, robot, PhysicsClearance(robot))
    d = run.ticks(400, lambda t: cmd(t, (10.0, 5.0, 3.0), mode="position"))
    assert d.clamped_workspace and "workspace" in d.sent.clamped
    assert d.target is not None
    shoulder = np.asarray(CFG.shoulder_m)
    assert np.linalg.norm(d.target.translation - shoulder) == pytest.approx(CFG.reach_m, abs=1e-6)
    hand = robot.state().body_T_hand.translation
    assert np.linalg.norm(hand - shoulder) > 0.85  # stretched towards it
    run.assert_safe()
    run.assert_speeds()


def test_unresponsive_robot_holds_reports_and_recovers(layer: SafetyLayer, robot: SimRobot,
                                                       caplog: pytest.LogCaptureFixture) -> None:
    start = robot.state().body_T_hand.translation
    run = Run(layer, robot)
    run.ticks(30, lambda t: cmd(t, start + np.array([0.0, 0.1, 0.0])))
    caplog.set_level(logging.WARNING, logger="camteleop.safety")
    robot.simulate_fault("unresponsive")
    for _ in range(20):
        d = run.ticks(1, lambda t: cmd(t, start + np.array([0.0, 0.3, 0.0])))
        assert d.robot_unavailable and d.sent is None and d.action == "none"
    assert "unavailable" in caplog.text
    assert layer.counters.robot_unavailable == 20
    robot.clear_fault()
    d = run.ticks(1, lambda t: cmd(t, start + np.array([0.0, 0.3, 0.0])))
    assert not d.robot_unavailable and d.held_reengaging  # back: re-engages carefully from the measured joints
    d = run.ticks(60, lambda t: cmd(t, start + np.array([0.0, 0.3, 0.0])))
    assert d.action in ("follow", "plan")


def test_estop_refusal_is_reported_not_raised(layer: SafetyLayer, robot: SimRobot) -> None:
    start = robot.state().body_T_hand.translation
    run = Run(layer, robot)
    run.ticks(15, lambda t: cmd(t, start))
    robot.simulate_fault("estop")
    d = run.ticks(5, lambda t: cmd(t, start + np.array([0.0, 0.1, 0.0])))
    assert d.robot_unavailable and "e-stop" in d.reason
    robot.clear_fault()


def test_gripper_never_changes_on_rejected_or_missing_commands(layer: SafetyLayer, robot: SimRobot) -> None:
    """Upside down over the table, opening fully would swing the jaw into it: the jaw opens as far as is clear
    (never into the checker's margin), then every further request is refused and missing or stale commands keep it."""
    robot.reset(UPSIDE_DOWN_OVER_TABLE_Q, 0.0)
    layer.resync()
    hold_open = ArmCommand(0.0, None, 1.0, CommandSource.MANUAL, ControlMode.MANUAL, reason="open")
    run = Run(layer, robot, PhysicsClearance(robot))
    run.ticks(100, lambda t: ArmCommand(t, None, 1.0, CommandSource.MANUAL, ControlMode.MANUAL), measure_every=1)
    sent = [d.sent.gripper_open_fraction for d in run.decisions if d.sent is not None]
    assert len(sent) == 100
    assert all(b >= a for a, b in itertools.pairwise(sent)), "the jaw only ever moves towards the request"
    reach = sent[-1]
    assert 0.1 < reach < 0.9, reach  # part of the way: the table stops the rest
    assert all(d.gripper_refused or d.rejected_collision for d in run.decisions)
    plateau = sent.index(reach)
    assert plateau < 10
    assert all(d.rejected_collision and "gripper_jaw" in d.reason for d in run.decisions[plateau + 1:])
    assert layer.counters.rejected_collision == 100 - plateau - 1
    # The refused openings (into the table) are not counted as clearances of what was sent.
    assert min(d.min_clearance_m for d in run.decisions[plateau + 1:]) < 0.0
    assert layer.counters.min_clearance_m >= CFG.check_margin_m
    assert robot.state().gripper_open_fraction == pytest.approx(reach, abs=0.03)
    run.assert_safe(CFG.check_margin_m)  # the jaw kept the margin its swing is checked with (the IK's is wider)
    run.ticks(20, lambda t: None)
    d = run.ticks(20, lambda t: hold_open)  # stale
    assert d.held_stale and d.sent is not None and d.sent.gripper_open_fraction == reach
    assert robot.state().gripper_open_fraction == pytest.approx(reach, abs=0.03)
    # Somewhere free, the same request is honoured in one go (so the refusals above were not a broken path).
    robot.reset(READY_Q_RAD, 0.0)
    layer.resync()
    d = run.ticks(80, lambda t: ArmCommand(t, None, 1.0, CommandSource.MANUAL, ControlMode.MANUAL))  # stroke 0.65 s
    assert not d.rejected and robot.state().gripper_open_fraction > 0.9
    assert not run.decisions[-80].gripper_refused


def test_a_gripper_change_without_room_waits_while_the_arm_moves_away(layer: SafetyLayer, robot: SimRobot) -> None:
    """Opening upside down over the table would swing the jaw into it: the arm still follows (up), the jaw opens
    only as far as is clear until it has room, then opens fully."""
    robot.reset(UPSIDE_DOWN_OVER_TABLE_Q, 0.0)
    layer.resync()
    hand = robot.state().body_T_hand
    up = hand.translation + np.array([0.0, 0.0, 0.15])
    run = Run(layer, robot, PhysicsClearance(robot))
    run.ticks(300, lambda t: cmd(t, up, hand.rotation, gripper=1.0, mode="full"))
    assert not any(d.rejected_collision for d in run.decisions)
    moving = [d for d in run.decisions if d.action == "follow"]  # after the re-engagement's steady ticks
    refused = [d.gripper_refused for d in moving]
    assert refused[0]
    first_open = refused.index(False)
    assert not any(refused[first_open:]), "once there is room the change goes through"
    waiting = [d.sent.gripper_open_fraction for d in moving[:first_open] if d.sent is not None]
    assert len(waiting) == first_open and max(waiting) < 1.0
    assert all(b >= a for a, b in itertools.pairwise(waiting))
    hands = [d.sent.body_T_hand_target.translation[2] for d in moving[:first_open] if d.sent is not None]
    assert hands[-1] > hands[0] + 0.01, "the arm moved while the gripper waited"
    assert robot.state().body_T_hand.translation[2] > hand.translation[2] + 0.1
    assert robot.state().gripper_open_fraction > 0.9
    assert layer.counters.gripper_refused == first_open
    assert layer.counters.commands_rejected == first_open
    run.assert_safe(CFG.check_margin_m)  # the partly opened jaw near the table: the swing's margin


def test_an_object_pushed_against_the_still_arm_does_not_freeze_it(layer: SafetyLayer, robot: SimRobot) -> None:
    """The cup is reported 4 mm under the gripper (inside the margins): the arm may leave, never get closer."""
    checker = layer.checker
    q0 = robot.state().q_arm_rad
    hand = robot.state().body_T_hand
    checker.collision.set_configuration(q0, 0.0)
    low, high = 0.0, 0.4  # how far below the hand the cup's base is
    for _ in range(40):
        mid = 0.5 * (low + high)
        layer.set_object_pose("cup", Pose(translation=hand.translation - (0.0, 0.0, mid)))
        low, high = (mid, high) if checker.distance(q0, 0.0) < 0.004 else (low, mid)
    layer.set_object_pose("cup", Pose(translation=hand.translation - (0.0, 0.0, high)))
    start = checker.distance(q0, 0.0)
    assert start < CFG.check_margin_m
    run = Run(layer, robot)
    run.ticks(20, lambda t: cmd(t, hand.translation - np.array([0.0, 0.0, 0.1])))  # towards the cup
    run.ticks(100, lambda t: cmd(t, hand.translation + np.array([0.0, 0.0, 0.1])))  # away from it
    clearances = [checker.distance(d.sent.q_arm_rad, d.sent.gripper_open_fraction) for d in run.decisions
                  if d.sent is not None]
    assert min(clearances) >= start - 1e-6
    assert np.all(np.diff(clearances) >= -1e-6) or clearances[-1] >= CFG.check_margin_m
    assert any(d.backing_away for d in run.decisions) and not any(d.rejected_collision for d in run.decisions)
    assert clearances[-1] >= CFG.collision_margin_m, "the arm got out of the margin"
    assert robot.state().body_T_hand.translation[2] > hand.translation[2] + 0.05


def test_a_lagging_arm_is_re_read_but_the_gripper_keeps_its_target(layer: SafetyLayer, robot: SimRobot) -> None:
    """Jaws stopped on a held object measure open: re-seeding from the arm must not make that the target."""
    run = Run(layer, robot)
    run.ticks(30, lambda t: ArmCommand(t, None, 0.0, CommandSource.MANUAL, ControlMode.MANUAL))
    assert run.decisions[-1].sent.gripper_open_fraction == 0.0
    moved = np.array(READY_Q_RAD) + np.array([0.4, 0.0, 0.0, 0.0, 0.0, 0.0])
    robot.set_arm_qpos(moved, 0.4)  # the arm 0.4 rad from its command, the jaws held 40 % open
    d = run.ticks(1, lambda t: None)
    assert np.allclose(d.sent.q_arm_rad, moved, atol=0.01), "re-seeded from the measured joints"
    assert d.sent.gripper_open_fraction == 0.0, "the gripper kept its target"
    # An explicit resync (something else moved the robot) takes the measured opening too.
    robot.set_arm_qpos(moved, 0.4)
    layer.resync()
    d = run.ticks(1, lambda t: None)
    assert d.sent.gripper_open_fraction == pytest.approx(0.4, abs=0.05)


def test_reengagement_after_a_loss_is_slow_or_planned(layer: SafetyLayer, robot: SimRobot) -> None:
    start = robot.state().body_T_hand.translation
    run = Run(layer, robot, PhysicsClearance(robot))
    run.ticks(30, lambda t: cmd(t, start))
    run.ticks(int(1.5 / DT), lambda t: None)  # tracking lost for 1.5 s
    near = start + np.array([0.0, 0.15, 0.05])
    n0 = len(run.decisions)
    run.ticks(120, lambda t: cmd(t, near))
    after = run.decisions[n0:]
    assert all(d.held_reengaging for d in after[:CFG.reengage_stable_ticks - 1])
    assert not after[CFG.reengage_stable_ticks].held
    sent = [d for d in after if d.sent is not None and d.sent.body_T_hand_target is not None]
    hands = np.array([d.sent.body_T_hand_target.translation for d in sent])
    # Limited speed, ramping up over reengage_ramp_s, until the hand is on target; the normal limit after that.
    on = int(np.argmax(np.linalg.norm(hands - near, axis=1) < ON_TARGET_M))
    assert on > 0
    steps = np.linalg.norm(np.diff(hands, axis=0), axis=1)
    t_engaged = next(d.t_s for d in after if d.action == "follow")
    ramp = np.clip((np.array([d.t_s for d in sent[1:]]) - t_engaged) / CFG.reengage_ramp_s, 0.0, 1.0)
    cap = (CFG.reengage_speed_m_s + (CFG.max_linear_speed_m_s - CFG.reengage_speed_m_s) * ramp) * DT * 1.03
    assert np.all(steps[:on] <= cap[:on] + 1e-9)
    assert steps[0] <= CFG.reengage_speed_m_s * DT * 1.03
    assert np.max(steps) <= CFG.max_linear_speed_m_s * DT * 1.03
    assert np.linalg.norm(robot.state().body_T_hand.translation - near) < 0.01
    # A far target after another loss: a planned move, no lunge.
    run.ticks(int(1.5 / DT), lambda t: None)
    far = (0.55, -0.35, 0.15)
    n1 = len(run.decisions)
    run.ticks(400, lambda t: cmd(t, far))
    after = run.decisions[n1:]
    assert any(d.planning for d in after)
    assert layer.counters.planned_moves >= 1
    assert np.linalg.norm(robot.state().body_T_hand.translation - far) < 0.01
    run.assert_safe()
    run.assert_speeds()


def test_planned_command_goes_around_the_post(layer: SafetyLayer, robot: SimRobot) -> None:
    """From one side of the post to the other: the straight joint move would hit it, the plan does not."""
    robot.reset((1.1, -1.83, 2.2, 0.0, -0.74, 0.0), 0.0)
    layer.resync()
    goal_q = np.array((1.5, -1.83, 2.2, 0.0, -0.74, 0.0))
    goal = layer.ik.hand_pose(goal_q)
    run = Run(layer, robot, PhysicsClearance(robot))
    # 10 s: the planned move runs at half speed or less where it passes close to the post.
    run.ticks(1000, lambda t: cmd(t, goal.translation, goal.rotation, mode="full", planned=True))
    assert any(d.planning for d in run.decisions)
    assert layer.counters.planning_failed == 0
    hand = robot.state().body_T_hand
    assert np.linalg.norm(hand.translation - goal.translation) < 0.005
    # The planner's margin is the check margin (1 cm), not the IK's 2 cm.
    assert run.penetrations == 0 and run.env_min >= CFG.check_margin_m - TOL_M, (run.env_min, run.closest)


def test_the_layer_is_the_only_way_to_command(layer: SafetyLayer) -> None:
    public = {name: getattr(layer, name) for name in dir(layer) if not name.startswith("_")}
    assert not any(isinstance(v, RobotBackend) for v in public.values())
    assert not any(callable(v) and getattr(v, "__name__", "") == "command" for v in public.values())
    with pytest.raises(InvalidInputError):
        SafetyLayer(object(), "tabletop")  # type: ignore[arg-type]


def test_counters_add_up_and_serialise(layer: SafetyLayer, robot: SimRobot) -> None:
    start = robot.state().body_T_hand.translation
    run = Run(layer, robot)
    run.ticks(40, lambda t: cmd(t, start + np.array([0.0, 0.1, -0.5])))
    run.ticks(10, lambda t: None)
    c = layer.counters
    assert c.ticks == 50
    assert c.followed + c.held + sum(d.action == "plan" for d in run.decisions) == 50
    assert c.commands_sent == sum(d.sent is not None for d in run.decisions)
    data = c.to_dict()
    assert data["commands_rejected"] == c.rejected_collision + c.rejected_nan + c.gripper_refused
    assert data["held_no_command"] == 10 and data["clamped_workspace"] > 0
    assert 0.0 < data["min_clearance_m"] < 1.0


def test_rate_limit_rotation_matches_rodrigues() -> None:
    """The tick's quaternion rate limit and angle give what the rotation-vector formulas give."""
    from camteleop.geometry import rotvec_from_rotation
    from camteleop.safety.filter import _distance, _turn_towards

    rng = np.random.default_rng(3)
    max_angle = 0.02
    limited = 0
    for _ in range(2000):
        cur = rotation_from_rotvec(rng.normal(0.0, 1.5, 3))
        goal = rotation_from_rotvec(rng.normal(0.0, 1.5, 3)) if rng.random() < 0.7 else \
            rotation_from_rotvec(rng.normal(0.0, 0.01, 3)) @ cur
        rv = rotvec_from_rotation(goal @ cur.T)
        angle = float(np.linalg.norm(rv))
        want = rotation_from_rotvec(rv * min(1.0, max_angle / angle)) @ cur
        got, turned = _turn_towards(cur, goal, max_angle)
        assert turned == (angle > max_angle)
        limited += turned
        np.testing.assert_allclose(got, want, atol=1e-12)
        assert _distance((cur, np.zeros(3)), (goal, np.ones(3)))[1] == pytest.approx(angle, abs=1e-12)
        assert _distance((cur, np.zeros(3)), (goal, np.ones(3)))[0] == pytest.approx(math.sqrt(3.0))
    assert 0 < limited < 2000
