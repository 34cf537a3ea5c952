"""From the simulated hand camera to a grasp plan: SimDetector, object-top estimate, top-down plan, routine."""

from __future__ import annotations

import numpy as np
import pytest

from camteleop.autonomy.grasp import (
    OBJECT_MODELS,
    GraspPlan,
    GraspRoutine,
    GraspStage,
    locate_object_top,
    plan_topdown_grasp,
    topdown_hand,
)
from camteleop.autonomy.sim_detector import SimDetector
from camteleop.config import DetectionConfig, GraspConfig, SimConfig
from camteleop.control.shared import GraspStatus
from camteleop.geometry import Pose
from camteleop.robots.base import RobotState
from camteleop.robots.sim import SimRobot

pytest.importorskip("mujoco")


def _look_down_at(robot: SimRobot, name: str, height_m: float = 0.35) -> None:
    p = robot.object_pose(name).translation
    yaw = float(np.arctan2(p[1], p[0] - 0.292))
    ik = robot.solve_ik(topdown_hand(p + np.array([0.0, 0.0, height_m]), yaw), [yaw, -0.6, 1.8, 0.0, 0.4, 0.0])
    assert ik.converged
    robot.set_arm_qpos(ik.q_arm_rad, 1.0)


@pytest.mark.parametrize("name", ["chips_can", "bottle", "cup"])
def test_hand_camera_locates_the_object_top(name: str) -> None:
    with SimRobot(SimConfig(scene="tabletop")) as robot:
        _look_down_at(robot, name)
        detector = SimDetector(robot, DetectionConfig(confidence_noise=0.0))
        frame, detections = detector.detect()
        label = robot.scene.object(name).label
        mine = [d for d in detections if d.class_name == label]
        assert len(mine) == 1 and mine[0].mask is not None
        estimate = locate_object_top(mine[0], frame.depth_m, frame.intrinsics, robot.body_T_camera("hand"))
        assert estimate is not None
        spec = robot.scene.object(name)
        true_top_z = robot.object_pose(name).translation[2] + max(s.pos_m[2] + s.size[-1] for s in spec.shapes)
        assert estimate.p_top_body[2] == pytest.approx(true_top_z, abs=0.012)
        axis_xy = robot.object_pose(name).translation[:2]
        assert np.linalg.norm(estimate.p_top_body[:2] - axis_xy) < 0.015


def test_plan_puts_the_fixed_jaw_beside_the_object() -> None:
    cfg = GraspConfig()
    top = np.array([0.8, 0.1, 0.3])
    plan = plan_topdown_grasp("chips_can", top, OBJECT_MODELS["chips_can"], cfg)
    grasp = plan.body_T_grasp
    assert grasp.rotation[:, 0] == pytest.approx([0, 0, -1])  # pointing down
    # The object's axis is half a width plus the clearance along the hand's z (towards the moving jaw).
    p_axis_hand = grasp.inverse().apply(top - np.array([0.0, 0.0, OBJECT_MODELS["chips_can"].grasp_below_top_m]))
    assert p_axis_hand[2] == pytest.approx(0.075 / 2 + cfg.jaw_clearance_m)
    assert abs(p_axis_hand[1]) < 1e-9
    assert plan.body_T_pregrasp.translation[2] - grasp.translation[2] == pytest.approx(cfg.approach_height_m)
    assert plan.body_T_lift.translation[2] - grasp.translation[2] == pytest.approx(cfg.lift_m)


def _state(hand: Pose, fraction: float, holding: bool | None) -> RobotState:
    return RobotState(np.zeros(6), fraction, hand, 0.0, holding)


def test_routine_stages_and_timeouts() -> None:
    cfg = GraspConfig(approach_timeout_s=2.0, move_timeout_s=1.0, close_s=0.3)
    plan = plan_topdown_grasp("cup", np.array([0.8, 0.0, 0.2]), OBJECT_MODELS["cup"], cfg)
    routine = GraspRoutine(cfg)
    assert routine.status is GraspStatus.IDLE and routine.step(_state(plan.body_T_grasp, 1, None), 0.0) is None
    routine.start(plan, 0.0)
    far = Pose(np.eye(3), np.zeros(3))
    cmd = routine.step(_state(far, 1.0, False), 0.1)
    assert cmd is not None and cmd.planned and cmd.gripper_open_fraction == 1.0
    assert routine.stage is GraspStage.APPROACH and routine.status is GraspStatus.RUNNING
    routine.step(_state(plan.body_T_pregrasp, 1.0, False), 0.5)
    assert routine.stage is GraspStage.DESCEND
    routine.step(_state(plan.body_T_grasp, 1.0, False), 0.8)
    assert routine.stage is GraspStage.CLOSE
    cmd = routine.step(_state(plan.body_T_grasp, 0.5, None), 0.9)
    assert cmd is not None and cmd.gripper_open_fraction == 0.0
    routine.step(_state(plan.body_T_grasp, 0.3, True), 1.2)
    assert routine.stage is GraspStage.VERIFY
    routine.step(_state(plan.body_T_grasp, 0.3, True), 1.21)
    assert routine.stage is GraspStage.LIFT
    routine.step(_state(plan.body_T_lift, 0.3, True), 1.5)
    assert routine.stage is GraspStage.SUCCEEDED and routine.status is GraspStatus.SUCCEEDED

    # A closed jaw means the grasp missed; a pose never reached times out; an abort stops it.
    routine.start(plan, 10.0)
    routine.step(_state(plan.body_T_pregrasp, 1.0, False), 10.1)
    routine.step(_state(plan.body_T_grasp, 1.0, False), 10.2)
    routine.step(_state(plan.body_T_grasp, 0.0, False), 10.6)
    routine.step(_state(plan.body_T_grasp, 0.0, False), 10.7)
    assert routine.status is GraspStatus.FAILED and "nothing in the gripper" in routine.reason
    routine.start(plan, 20.0)
    for t in np.arange(20.0, 22.5, 0.1):
        routine.step(_state(far, 1.0, False), float(t))
    assert routine.status is GraspStatus.FAILED and "approach" in routine.reason
    routine.start(plan, 30.0)
    routine.abort(30.1)
    assert routine.status is GraspStatus.ABORTED and routine.step(_state(far, 1.0, None), 30.2) is None


def test_plan_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="3 finite numbers"):
        plan_topdown_grasp("x", np.array([np.nan, 0, 0]), OBJECT_MODELS["cup"], GraspConfig())
    assert isinstance(plan_topdown_grasp("x", np.array([0.8, 0, 0.2]), OBJECT_MODELS["cup"], GraspConfig()),
                      GraspPlan)
