"""Faults between SpotRobot (real bosdyn-client) and the simulated Spot, over real TLS on loopback.

Wrong password, wrong CA, nothing listening, the lease held by (or taken by) another real client, the e-stop
engaged mid-motion through a real e-stop endpoint, the server killed mid-command, and slow responses. Every
failure must surface as a CamTeleopError with a useful message; latched faults never clear by themselves; the
link recovers from slow responses with back-off.
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

pytest.importorskip("bosdyn.client")
pytest.importorskip("mujoco")

import bosdyn.client
from bosdyn.client.estop import EstopClient, EstopEndpoint, EstopKeepAlive
from bosdyn.client.lease import LeaseClient

from camteleop.config import SpotConfig
from camteleop.errors import CamTeleopError
from camteleop.geometry import Pose
from camteleop.robots.base import RobotDisconnectedError, SafeCommand
from camteleop.robots.spot import (
    Credentials,
    SpotAuthError,
    SpotConnectionError,
    SpotEstopError,
    SpotLeaseError,
    SpotRobot,
)
from camteleop.robots.spot_server import SimSpotOptions, SimSpotServer, make_tls_files

PASSWORD = "tr0ub4dor"
CREDS = Credentials("user", PASSWORD)
FAST = {"power_delay_s": 0.1, "stand_delay_s": 0.1, "joint_speed_rad_s": 3.0}


def make_server(**options) -> SimSpotServer:
    return SimSpotServer(password=PASSWORD, options=SimSpotOptions(**{**FAST, **options})).start()


@pytest.fixture
def server():
    srv = make_server()
    yield srv
    srv.stop(grace_s=0.0)


def spot_config(server: SimSpotServer, **overrides) -> SpotConfig:
    base = {"hostname": "127.0.0.1", "port": server.port, "ca_cert": str(server.ca_cert), "rpc_timeout_s": 0.5,
            "retry_backoff_s": (0.05, 0.4)}
    return SpotConfig(**{**base, **overrides})


def other_client(server: SimSpotServer, name: str):
    """A second, independent bosdyn client logged in to the same robot."""
    sdk = bosdyn.client.create_standard_sdk(name, cert_resource_glob=str(server.ca_cert))
    robot = sdk.create_robot("127.0.0.1")
    robot.update_secure_channel_port(server.port)
    robot.authenticate("user", PASSWORD, timeout=5)
    return robot


def offer(robot: SpotRobot, goal: Pose, q: np.ndarray, until, timeout_s: float = 5.0, speed_m_s: float = 0.2):
    """Stream targets at 100 Hz that walk from the hand towards ``goal`` at ``speed_m_s`` (as a speed-limited
    safety layer would), until ``until()`` holds or a command raises; returns the error or None."""
    start = robot.state().body_T_hand.translation if robot.fault is None and robot.link_stats().link_up else None
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < timeout_s:
        p = goal.translation
        if start is not None:
            step = goal.translation - start
            p = start + step * min(1.0, t * speed_m_s / max(float(np.linalg.norm(step)), 1e-9))
        try:
            robot.command(SafeCommand(q, 1.0, time.time(), body_T_hand_target=Pose(goal.rotation, p)))
        except CamTeleopError as exc:
            return exc
        if until():
            return None
        time.sleep(0.01)
    return None


def far_target(robot: SpotRobot) -> tuple[Pose, np.ndarray]:
    state = robot.state()
    target = Pose(state.body_T_hand.rotation, state.body_T_hand.translation + np.array([-0.15, 0.25, -0.1]))
    return target, state.q_arm_rad


def test_wrong_password_is_refused_clearly(server):
    robot = SpotRobot(spot_config(server), credentials=Credentials("user", "guess"))
    with pytest.raises(SpotAuthError, match="wrong username or password") as info:
        robot.connect()
    assert "guess" not in str(info.value)
    assert not robot.is_connected and server.leases.holder is None
    with pytest.raises(RobotDisconnectedError):
        robot.state()


def test_wrong_ca_and_nothing_listening(server, tmp_path):
    other_ca = make_tls_files(tmp_path).ca_cert
    with pytest.raises(SpotConnectionError, match="cannot reach"):
        SpotRobot(spot_config(server, ca_cert=str(other_ca)), credentials=CREDS).connect()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free_port = s.getsockname()[1]
    with pytest.raises(SpotConnectionError, match=r"cannot reach Spot at 127\.0\.0\.1"):
        SpotRobot(spot_config(server, port=free_port), credentials=CREDS).connect()


def test_lease_held_by_another_client_is_never_taken_by_default(server):
    other = other_client(server, "operator-tablet")
    lease_client = other.ensure_client(LeaseClient.default_service_name)
    lease_client.acquire()
    holder = server.leases.holder
    assert holder is not None and "operator-tablet" in holder
    robot = SpotRobot(spot_config(server), credentials=CREDS)
    with pytest.raises(SpotLeaseError, match=r"held by .*operator-tablet.*take_lease"):
        robot.connect()
    assert server.leases.holder == holder  # still theirs
    assert server.robot.snapshot().power == "off"  # nothing was powered or moved
    # With the explicit flag the lease is taken, and the other client is told on its next use.
    with SpotRobot(spot_config(server, take_lease=True), credentials=CREDS) as robot:
        assert "camteleop" in (server.leases.holder or "")
        with pytest.raises(Exception, match=r"LeaseUseError|STATUS_OLDER"):
            lease_client.retain_lease(lease_client.lease_wallet.get_lease())
        robot.state()
    other._shutdown()


def test_lease_taken_mid_motion_stops_commanding_for_good(server):
    other = other_client(server, "supervisor")
    with SpotRobot(spot_config(server), credentials=CREDS) as robot:
        target, q = far_target(robot)
        assert offer(robot, target, q, lambda: False, timeout_s=0.3) is None  # streaming fine
        other.ensure_client(LeaseClient.default_service_name).take()
        error = offer(robot, target, q, lambda: False, timeout_s=5.0)
        assert isinstance(error, SpotLeaseError), error
        assert "lease was lost" in str(error) and "supervisor" in str(error) + str(robot.fault)
        time.sleep(0.5)
        for call in (robot.state, lambda: robot.command(SafeCommand(q, 1.0, 0.0, body_T_hand_target=target))):
            with pytest.raises(SpotLeaseError):  # latched: never resumes by itself
                call()
        # Commanding stopped at once: the arm never got near the goal the operator was heading for.
        assert np.linalg.norm(server.robot.snapshot().body_T_hand.translation - target.translation) > 0.15
    assert "supervisor" in (server.leases.holder or "")  # we did not return (or stow with) their lease
    other._shutdown()


def test_estop_engaged_mid_motion_stops_at_once():
    server = make_server(require_estop_endpoint=True)
    try:
        with pytest.raises(SpotEstopError, match="e-stop"):  # no e-stop endpoint yet: refuse to start
            SpotRobot(spot_config(server), credentials=CREDS).connect()
        assert server.leases.holder is None
        estop_robot = other_client(server, "estop-button")
        endpoint = EstopEndpoint(estop_robot.ensure_client(EstopClient.default_service_name), "test-estop", 5.0)
        endpoint.force_simple_setup()
        keepalive = EstopKeepAlive(endpoint)
        try:
            with SpotRobot(spot_config(server), credentials=CREDS) as robot:
                target, q = far_target(robot)
                start = server.robot.snapshot().body_T_hand.translation
                moving = offer(robot, target, q, lambda: np.linalg.norm(
                    server.robot.snapshot().body_T_hand.translation - start) > 0.05)
                assert moving is None  # under way, not there yet
                keepalive.stop()  # the operator hits the e-stop (CUT)
                error = offer(robot, target, q, lambda: False, timeout_s=5.0)
                assert isinstance(error, SpotEstopError), error
                assert "e-stop was engaged" in str(error) and "test-estop" in str(error)
                deadline = time.monotonic() + 2.0  # the server cuts power on its own e-stop check (loaded CI)
                while server.robot.snapshot().power != "off" and time.monotonic() < deadline:
                    time.sleep(0.02)
                snap = server.robot.snapshot()
                assert snap.power == "off"
                time.sleep(0.5)
                after = server.robot.snapshot().body_T_hand.translation
                assert np.linalg.norm(after - snap.body_T_hand.translation) < 0.01  # the arm stopped where it was
                assert np.linalg.norm(after - target.translation) > 0.05  # and never finished the motion
                keepalive.allow()  # releasing the e-stop does not resume anything
                time.sleep(0.3)
                with pytest.raises(SpotEstopError):
                    robot.command(SafeCommand(q, 1.0, 0.0, body_T_hand_target=target))
            assert server.leases.holder is None  # the lease was still returned
        finally:
            keepalive.shutdown()
            estop_robot._shutdown()
        server.engage_estop("big red button")  # the robot's own button, before connecting
        with pytest.raises(SpotEstopError, match="e-stopped"):
            SpotRobot(spot_config(server), credentials=CREDS).connect()
    finally:
        server.stop(grace_s=0.0)


def test_server_killed_mid_command_is_reported_not_crashed():
    server = make_server()
    robot = SpotRobot(spot_config(server), credentials=CREDS)
    try:
        robot.connect()
        target, q = far_target(robot)
        assert offer(robot, target, q, lambda: False, timeout_s=0.3) is None
        server.kill()
        error = offer(robot, target, q, lambda: False, timeout_s=5.0)
        assert isinstance(error, SpotConnectionError), error
        assert isinstance(error, RobotDisconnectedError)
        assert "link down" in str(error)
        with pytest.raises(SpotConnectionError):
            robot.state()
        assert robot.link_stats().rpc_errors > 0 and not robot.link_stats().link_up
    finally:
        robot.disconnect()  # bounded: no stow or power-off attempts against a dead robot
        server.stop(grace_s=0.0)
    assert not robot.is_connected


def test_slow_responses_stop_commanding_then_recover(server):
    with SpotRobot(spot_config(server, rpc_timeout_s=0.3), credentials=CREDS) as robot:
        target, q = far_target(robot)
        server.rpc_delay_s = 0.1  # slow but within the timeout: still works
        assert offer(robot, target, q, lambda: False, timeout_s=0.5) is None
        server.rpc_delay_s = 0.6  # beyond the timeout
        error = offer(robot, target, q, lambda: False, timeout_s=5.0)
        assert isinstance(error, SpotConnectionError), error
        assert "link down" in str(error) and "TimedOutError" in str(error)
        errors_while_down = robot.link_stats().rpc_errors
        assert errors_while_down > 0
        server.rpc_delay_s = 0.0
        end = time.monotonic() + 10.0
        while time.monotonic() < end:  # back-off retries find the robot again
            try:
                robot.state()
                break
            except SpotConnectionError:
                time.sleep(0.05)
        assert robot.link_stats().link_up and robot.fault is None
        reached = offer(robot, target, q, lambda: np.linalg.norm(
            robot.state().body_T_hand.translation - target.translation) < 0.01, timeout_s=6.0)
        assert reached is None
        assert np.linalg.norm(robot.state().body_T_hand.translation - target.translation) < 0.01
