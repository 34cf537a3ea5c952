"""SpotRobot (the real bosdyn-client 5.2) against the simulated Spot over real TLS on loopback.

Start-up and shutdown sequences, arm pose and gripper commands in body, flat_body and odom with state readback
(the simulated hand reaches the commanded pose), joint commands, the hand camera, and a grasp through the
Manipulation API that lifts an object of the tabletop scene. The robot clock runs 2.5 s ahead of the host, so
anything that skips time sync shows up.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("bosdyn.client")
pytest.importorskip("mujoco")

from camteleop.autonomy.grasp import topdown_hand
from camteleop.config import SpotConfig
from camteleop.errors import ConfigError, InvalidInputError
from camteleop.geometry import Pose, rotation_angle_rad, rotation_from_rotvec
from camteleop.robots.base import STOW_Q_RAD, RobotDisconnectedError, SafeCommand
from camteleop.robots.sim import READY_Q_RAD
from camteleop.robots.spot import (
    Credentials,
    SpotAuthError,
    SpotConnectionError,
    SpotRobot,
    credentials_from_environment,
)
from camteleop.robots.spot_server import SimSpotOptions, SimSpotServer

PASSWORD = "correct horse"
CREDS = Credentials("user", PASSWORD)
OPTIONS = SimSpotOptions(clock_offset_s=2.5, power_delay_s=0.1, stand_delay_s=0.1, joint_speed_rad_s=3.0)


@pytest.fixture(scope="module")
def server():
    with SimSpotServer(password=PASSWORD, options=OPTIONS) as srv:
        yield srv


def spot_config(server: SimSpotServer, **overrides) -> SpotConfig:
    return SpotConfig(**{"hostname": "127.0.0.1", "port": server.port, "ca_cert": str(server.ca_cert), **overrides})


def stream(robot: SpotRobot, target: Pose, q: np.ndarray, gripper: float, seconds: float) -> None:
    """Offer the same verified target at 100 Hz, as the safety loop would."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        robot.command(SafeCommand(q, gripper, time.time(), body_T_hand_target=target))
        time.sleep(0.01)


def wait_for(predicate, timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def test_startup_and_shutdown_sequences(server):
    assert server.robot.snapshot().power == "off" and server.robot.snapshot().stowed
    robot = SpotRobot(spot_config(server, power_off_on_exit=True), credentials=CREDS)
    with robot:
        assert robot.is_connected
        snap = server.robot.snapshot()
        assert snap.power == "on" and snap.standing and not snap.stowed
        assert server.leases.holder is not None and "camteleop" in server.leases.holder
        state = robot.state()
        np.testing.assert_allclose(state.q_arm_rad, READY_Q_RAD, atol=0.03)  # unstowed
        # t_s is local time although the robot clock runs 2.5 s ahead: time sync was used.
        assert abs(state.t_s - time.time()) < 0.3
        assert state.body_T_hand.translation[0] > 0.6
        assert robot.link_stats().states_read > 0
    assert not robot.is_connected
    snap = server.robot.snapshot()
    assert snap.stowed
    np.testing.assert_allclose(snap.q_rad, STOW_Q_RAD, atol=0.05)
    assert snap.power == "off"  # power_off_on_exit
    assert server.leases.holder is None  # the lease was returned
    robot.disconnect()  # idempotent
    with pytest.raises(RobotDisconnectedError):
        robot.state()


@pytest.mark.parametrize("frame", ["body", "flat_body", "odom"])
def test_pose_and_gripper_commands_in_each_frame(server, frame):
    with SpotRobot(spot_config(server, frame=frame, command_rate_hz=50.0), credentials=CREDS) as robot:
        start = robot.state()
        turn = rotation_from_rotvec([0.0, 0.3, 0.2])  # pitch down and yaw a little
        target = Pose(start.body_T_hand.rotation @ turn, start.body_T_hand.translation + np.array([-0.08, 0.12, -0.06]))
        stream(robot, target, start.q_arm_rad, 0.7, 2.0)
        state = robot.state()
        assert np.linalg.norm(state.body_T_hand.translation - target.translation) < 0.01
        assert rotation_angle_rad(state.body_T_hand.rotation, target.rotation) < 0.05
        assert state.gripper_open_fraction == pytest.approx(0.7, abs=0.03)
        # The simulation agrees with the client's readback (frame tree -> body_T_hand).
        sim_hand = server.robot.snapshot().body_T_hand
        assert np.linalg.norm(sim_hand.translation - state.body_T_hand.translation) < 0.005
        assert robot.link_stats().commands_sent > 20


def test_joint_commands_follow_the_verified_joints(server):
    with SpotRobot(spot_config(server, use_joint_commands=True), credentials=CREDS) as robot:
        q_target = np.array(READY_Q_RAD) + np.array([0.3, 0.1, -0.15, 0.2, 0.2, 0.4])
        # Joint mode ignores the pose: a wrong pose must not matter.
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            robot.command(SafeCommand(q_target, 0.2, time.time(), body_T_hand_target=Pose()))
            time.sleep(0.01)
        state = robot.state()
        np.testing.assert_allclose(state.q_arm_rad, q_target, atol=0.03)
        assert state.gripper_open_fraction == pytest.approx(0.2, abs=0.03)
        beyond = q_target.copy()
        beyond[0] = 3.0  # sh0 upper limit is 3.14159; wr0 at 2.0 is beyond 1.8326
        beyond[4] = 2.0
        sent = robot.command(SafeCommand(beyond, 0.2, time.time()))
        assert "spot_joint_limit:wr0" in sent.clamped and sent.q_arm_rad[4] == pytest.approx(1.8326)
        with pytest.raises(InvalidInputError):
            robot.command("not a command")  # type: ignore[arg-type]


def _project(image, p_body: np.ndarray) -> tuple[float, float, float]:
    p_cam = image.body_T_camera.inverse().apply(p_body)
    k = image.frame.intrinsics
    return k.fx * p_cam[0] / p_cam[2] + k.cx, k.fy * p_cam[1] / p_cam[2] + k.cy, float(p_cam[2])


def _look_down(robot: SpotRobot) -> None:
    start = robot.state()
    stream(robot, topdown_hand(np.array([0.62, 0.0, 0.30]), 0.0), start.q_arm_rad, 1.0, 2.0)


def test_hand_image_with_depth_intrinsics_and_pose(server):
    with SpotRobot(spot_config(server), credentials=CREDS) as robot:
        _look_down(robot)
        t_before = time.time()
        image = robot.hand_image()
        t_after = time.time()
        frame = image.frame
        assert frame.color.shape == (480, 640, 3) and frame.color.dtype == np.uint8
        assert frame.depth_m is not None and frame.depth_m.shape == (480, 640)
        assert np.isfinite(frame.depth_m).mean() > 0.9  # looking down at the table: depth nearly everywhere
        k_sim = server.robot.call(lambda sim: sim.camera_intrinsics("hand"))
        assert frame.intrinsics.fx == pytest.approx(k_sim.fx) and frame.intrinsics.cx == pytest.approx(k_sim.cx)
        sim_T_cam = server.robot.call(lambda sim: sim.body_T_camera("hand"))
        assert np.linalg.norm(image.body_T_camera.translation - sim_T_cam.translation) < 0.002
        assert image.frame_name_image_sensor == "hand_color_image_sensor"
        # Captured during the call, on the local clock (the robot's runs 2.5 s ahead), however slow the machine.
        assert t_before - 0.3 < frame.t_s < t_after + 0.3
        # The cup's top, projected with the reported pose and intrinsics, is where the depth says it is.
        cup = server.robot.call(lambda sim: sim.object_pose("cup").translation)
        u, v, dist = _project(image, cup + np.array([0.0, 0.0, 0.1]))
        assert 0 <= u < 640 and 0 <= v < 480
        assert float(frame.depth_m[round(v), round(u)]) == pytest.approx(dist, abs=0.01)
        # The color image shows the yellow cup there (red and green alike, little blue), not the brown table.
        r, g, b = frame.color[round(v), round(u)].astype(float)
        assert g > 0.85 * r and b < 0.7 * r
        tr, tg, _ = frame.color[5, 5].astype(float)  # a corner of the image sees the table
        assert tg < 0.8 * tr


def test_grasp_through_the_manipulation_api_lifts_the_cup(server):
    server.robot.reset_objects()  # the cup as the scene has it, whatever earlier tests did to it
    with SpotRobot(spot_config(server), credentials=CREDS) as robot:
        _look_down(robot)
        image = robot.hand_image()
        cup_before = server.robot.call(lambda sim: sim.object_pose("cup").translation)
        u, v, _ = _project(image, cup_before + np.array([0.0, 0.0, 0.1]))
        outcome = robot.grasp_at_pixel(image, (u, v))
        assert outcome.succeeded, outcome
        assert outcome.state == "MANIP_STATE_GRASP_SUCCEEDED"
        cup_after = server.robot.call(lambda sim: sim.object_pose("cup").translation)
        assert cup_after[2] - cup_before[2] > 0.1
        assert wait_for(lambda: robot.state().holding, 2.0)
        # Control is back with the operator: streaming works again and moves the held cup.
        state = robot.state()
        stream(robot, Pose(state.body_T_hand.rotation, state.body_T_hand.translation + np.array([0.0, -0.1, 0.0])),
               state.q_arm_rad, 0.0, 1.5)
        assert server.robot.call(lambda sim: sim.object_pose("cup").translation)[1] < cup_after[1] - 0.08
        # Open to release before disconnecting (a real Spot refuses to stow while holding).
        stream(robot, robot.state().body_T_hand, robot.state().q_arm_rad, 1.0, 1.0)
        assert wait_for(lambda: not robot.state().holding, 2.0)


def test_grasp_failure_states_are_reported(server):
    # The cup the test before dropped from a 10 cm lift may lie on its side; the grasp wanted here is on it upright.
    server.robot.reset_objects()
    with SpotRobot(spot_config(server), credentials=CREDS) as robot:
        image = robot.hand_image()  # at the ready pose the camera looks at the horizon: no depth at the top
        assert not np.isfinite(image.frame.depth_m[5, 320])
        outcome = robot.grasp_at_pixel(image, (320.0, 5.0))
        assert not outcome.succeeded and outcome.state == "MANIP_STATE_GRASP_FAILED_TO_RAYCAST_INTO_MAP"
        _look_down(robot)
        image = robot.hand_image()
        table_spot = np.array([0.50, -0.05, -0.12])  # bare table top, away from every object
        u, v, _ = _project(image, table_spot)
        outcome = robot.grasp_at_pixel(image, (u, v))
        assert not outcome.succeeded and outcome.state == "MANIP_STATE_GRASP_PLANNING_NO_SOLUTION"
        cup = server.robot.call(lambda sim: sim.object_pose("cup").translation)
        u, v, _ = _project(image, cup + np.array([0.0, 0.0, 0.1]))
        outcome = robot.grasp_at_pixel(image, (u, v), timeout_s=0.5)
        assert not outcome.succeeded and outcome.state == "timeout" and "hold" in outcome.message
        with pytest.raises(InvalidInputError):
            robot.grasp_at_pixel(image, (700.0, 10.0))
        # After every failure the operator has control again.
        state = robot.state()
        target = Pose(state.body_T_hand.rotation, state.body_T_hand.translation + np.array([0.0, 0.0, 0.05]))
        stream(robot, target, state.q_arm_rad, 1.0, 1.5)
        assert np.linalg.norm(robot.state().body_T_hand.translation - target.translation) < 0.01


def test_credentials_come_from_the_environment(server, monkeypatch):
    monkeypatch.setenv("BOSDYN_CLIENT_USERNAME", "user")
    monkeypatch.setenv("BOSDYN_CLIENT_PASSWORD", PASSWORD)
    creds = credentials_from_environment(prompt=False)
    assert creds == CREDS and PASSWORD not in repr(creds)
    with SpotRobot(spot_config(server, stand=False, stow_on_exit=False)) as robot:
        assert robot.state().q_arm_rad.shape == (6,)
    monkeypatch.delenv("BOSDYN_CLIENT_PASSWORD")
    with pytest.raises(SpotAuthError, match="BOSDYN_CLIENT_PASSWORD"):
        credentials_from_environment(prompt=False)


def test_configuration_mistakes_fail_before_any_network_use(server, tmp_path):
    with pytest.raises(ConfigError, match="hostname"):
        SpotRobot(SpotConfig(), credentials=CREDS).connect()
    with pytest.raises(ConfigError, match="not found"):
        SpotRobot(spot_config(server, ca_cert=str(tmp_path / "missing.pem")), credentials=CREDS).connect()
    robot = SpotRobot(spot_config(server), credentials=CREDS)
    with pytest.raises(SpotConnectionError, match="not connected"):
        robot.command(SafeCommand(READY_Q_RAD, 0.0, 0.0))
    with pytest.raises(ConfigError, match="retry_backoff_s"):
        SpotConfig(retry_backoff_s=(1.0, 0.1))


def test_sim_spot_command_serves_the_api(tmp_path, monkeypatch):
    """``camteleop sim-spot`` in its own process: prints port, CA and a generated password; a client connects."""
    import os
    import signal
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "CAMTELEOP_SIM_SPOT_PASSWORD"}
    proc = subprocess.Popen([sys.executable, "-m", "camteleop", "sim-spot", "--port", "0", "--certs-dir",
                             str(tmp_path), "--username", "pilot"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline() for _ in range(5)]
        ready = next(line for line in lines if line.startswith("sim-spot ready on 127.0.0.1:"))
        port = int(ready.split()[3].rsplit(":", 1)[1])
        password = next(line for line in lines if "password:" in line).split()[1]
        assert f"--set spot.port={port}" in "".join(lines)
        monkeypatch.setenv("BOSDYN_CLIENT_USERNAME", "pilot")
        monkeypatch.setenv("BOSDYN_CLIENT_PASSWORD", password)
        cfg = SpotConfig(hostname="127.0.0.1", port=port, ca_cert=str(tmp_path / "ca.pem"), stand=False,
                         stow_on_exit=False)
        with SpotRobot(cfg) as robot:
            np.testing.assert_allclose(robot.state().q_arm_rad, READY_Q_RAD, atol=0.03)
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C: a clean stop
        assert proc.wait(timeout=20) == 0
