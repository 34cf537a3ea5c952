"""Real-physics grasps: the jaw picks up each graspable object, lifts it 0.3 m and holds it for 2 s.

The arm is scripted with joint targets from the collision-unaware DLS IK in ``camteleop.robots.sim`` (setup
only), sent through the normal ``command()`` path at 100 Hz: pre-grasp above the object, open, descend,
close, lift, hold. Headless; no rendering in the physics loops.
"""

from __future__ import annotations

import numpy as np
import pytest

from camteleop.config import SimConfig
from camteleop.geometry import Pose
from camteleop.robots.base import SafeCommand
from camteleop.robots.sim import SimRobot

pytest.importorskip("mujoco")

CONTROL_DT_S = 0.01
SHOULDER_BODY = np.array([0.292, 0.0, 0.188])
LIFT_M = 0.3
UP = np.array([0.0, 0.0, 1.0])


def topdown(p_body: np.ndarray, yaw: float) -> Pose:
    """Gripper pointing down; the moving jaw on the ``yaw`` side, closing toward the fixed jaw."""
    x = np.array([0.0, 0.0, -1.0])
    z = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    return Pose(np.column_stack([x, np.cross(z, x), z]), p_body)


class Script:
    """Sends IK joint targets at 100 Hz and runs the physics between them."""

    def __init__(self, robot: SimRobot, yaw: float) -> None:
        self.robot, self.yaw = robot, yaw
        self.q = robot.state().q_arm_rad

    def hold(self, open_fraction: float, duration_s: float) -> None:
        for _ in range(round(duration_s / CONTROL_DT_S)):
            self.robot.command(SafeCommand(self.q, open_fraction, self.robot.time_s))
            self.robot.advance(CONTROL_DT_S)

    def line(self, start: np.ndarray, end: np.ndarray, open_fraction: float, duration_s: float) -> None:
        """Move the hand along a straight line (IK at every control tick, seeded with the last solution)."""
        n = round(duration_s / CONTROL_DT_S)
        for i in range(1, n + 1):
            ik = self.robot.solve_ik(topdown(start + (end - start) * i / n, self.yaw), self.q)
            assert ik.converged, f"IK failed at waypoint {i}/{n}: {ik.position_error_m:.4f} m"
            self.q = ik.q_arm_rad
            self.robot.command(SafeCommand(self.q, open_fraction, self.robot.time_s))
            self.robot.advance(CONTROL_DT_S)


def grasp_points(robot: SimRobot, name: str) -> tuple[float, np.ndarray, np.ndarray]:
    """Approach direction and hand positions (pre-grasp 15 cm above, grasp) for a top-down grasp."""
    spec = robot.scene.object(name)
    base = robot.object_pose(name).translation
    yaw = float(np.arctan2(base[1] - SHOULDER_BODY[1], base[0] - SHOULDER_BODY[0]))
    radial = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    # The fixed jaw's surface is the hand frame's x axis: put it 8 mm beside the object.
    p_grasp = base + spec.grasp_height_m * UP - radial * (spec.grasp_width_m / 2 + 0.008)
    return yaw, p_grasp + 0.15 * UP, p_grasp


def start_at_pregrasp(robot: SimRobot, name: str) -> tuple[Script, np.ndarray, np.ndarray]:
    yaw, p_pre, p_grasp = grasp_points(robot, name)
    ik = robot.solve_ik(topdown(p_pre, yaw), [yaw, -0.5, 1.8, 0.0, 0.3, 0.0])
    assert ik.converged
    robot.set_arm_qpos(ik.q_arm_rad, 1.0)
    script = Script(robot, yaw)
    script.hold(1.0, 0.2)
    return script, p_pre, p_grasp


@pytest.mark.parametrize(("scene", "name"), [
    ("tabletop", "chips_can"), ("tabletop", "bottle"), ("tabletop", "cup"), ("tabletop", "block"),
    ("cluttered", "bottle"),
])
def test_pick_lift_and_hold(scene, name):
    with SimRobot(SimConfig(scene=scene)) as robot:
        others = {o: robot.object_pose(o).translation for o in robot.object_names if o != name}
        start_z = robot.object_pose(name).translation[2]
        script, p_pre, p_grasp = start_at_pregrasp(robot, name)
        script.line(p_pre, p_grasp, 1.0, 1.0)  # descend, open
        assert robot.held_object() is None
        script.hold(0.0, 0.8)  # close
        state = robot.state()
        assert state.holding and robot.held_object() == name
        assert 0.02 < state.gripper_open_fraction < 0.9  # stopped on the object, not closed on air
        hand_0 = state.body_T_hand
        hand_T_obj_0 = hand_0.inverse() @ robot.object_pose(name)
        obj_0 = robot.object_pose(name).translation

        script.line(p_grasp, p_grasp + LIFT_M * UP, 0.0, 1.5)  # lift
        script.hold(0.0, 2.0)  # hold

        state = robot.state()
        hand_1 = state.body_T_hand
        obj_1 = robot.object_pose(name).translation
        hand_T_obj_1 = hand_1.inverse() @ robot.object_pose(name)
        assert state.holding and robot.held_object() == name
        hand_rise = hand_1.translation[2] - hand_0.translation[2]
        assert hand_rise > LIFT_M - 0.02  # the servos lag a little under the load
        assert obj_1[2] - obj_0[2] == pytest.approx(hand_rise, abs=0.01)
        assert obj_1[2] - start_z > LIFT_M - 0.025
        slip_m = np.linalg.norm(hand_T_obj_1.translation - hand_T_obj_0.translation)
        assert slip_m < 0.01
        for other, p in others.items():  # the gripper did not knock anything else over or away
            assert np.linalg.norm(robot.object_pose(other).translation - p) < 0.01, other


def test_an_open_jaw_lifts_nothing():
    """Control: the same motion without closing leaves the object on the table."""
    with SimRobot(SimConfig(scene="tabletop")) as robot:
        start_z = robot.object_pose("chips_can").translation[2]
        script, p_pre, p_grasp = start_at_pregrasp(robot, "chips_can")
        script.line(p_pre, p_grasp, 1.0, 1.0)
        script.hold(1.0, 0.3)
        script.line(p_grasp, p_grasp + LIFT_M * UP, 1.0, 1.5)
        assert not robot.state().holding
        assert abs(robot.object_pose("chips_can").translation[2] - start_z) < 0.005


def test_opening_releases_a_held_object():
    with SimRobot(SimConfig(scene="tabletop")) as robot:
        script, p_pre, p_grasp = start_at_pregrasp(robot, "block")
        script.line(p_pre, p_grasp, 1.0, 1.0)
        script.hold(0.0, 0.8)
        script.line(p_grasp, p_grasp + 0.15 * UP, 0.0, 1.0)
        assert robot.state().holding
        lifted_z = robot.object_pose("block").translation[2]
        script.hold(1.0, 1.0)
        assert not robot.state().holding
        assert robot.object_pose("block").translation[2] < lifted_z - 0.1  # it fell back to the table
