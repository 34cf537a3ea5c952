"""``camteleop demo --robot spot`` against the simulated Spot: real bosdyn-client, real TLS, loopback only.

The short scenario (the chips can into the box) runs live on wall time through the CLI, once per mode, on one
in-process server that resets its objects for each new lease holder; which objects ended in the box comes from
the server's world object service, as it would for a separate ``camteleop sim-spot``.
"""

from __future__ import annotations

import json
import logging
import socket

import pytest

pytest.importorskip("bosdyn.client")
pytest.importorskip("mujoco")

from camteleop.cli import main
from camteleop.config import SimConfig
from camteleop.robots.spot_server import SimSpotOptions, SimSpotServer

PASSWORD = "correct horse"
# 320 x 240 hand images: the software renderer shares two cores with the operator's view and the loop.
OPTIONS = SimSpotOptions(sim=SimConfig(camera_width=320, camera_height=240), power_delay_s=0.1, stand_delay_s=0.1,
                         reset_objects_on_acquire=True)


@pytest.fixture(scope="module")
def server():
    with SimSpotServer(password=PASSWORD, options=OPTIONS) as srv:
        yield srv


@pytest.fixture
def credentials(monkeypatch):
    monkeypatch.setenv("BOSDYN_CLIENT_USERNAME", "user")
    monkeypatch.setenv("BOSDYN_CLIENT_PASSWORD", PASSWORD)


def demo_args(server: SimSpotServer, mode: str, out) -> list[str]:
    # A loaded 2-core CPU can leave the state poll 0.6 s behind (CI saw it): a state timeout that tolerates
    # that, so "robot unavailable" below means the link failed, not that the machine was slow.
    return ["demo", "--robot", "spot", "--hostname", "127.0.0.1", "--port", str(server.port), "--ca-cert",
            str(server.ca_cert), "--scenario", "short", "--mode", mode, "--out", str(out), "--set", "camera.fps=15",
            "--set", "spot.state_timeout_s=5"]


@pytest.mark.parametrize("mode", ["manual", "semi"])
def test_demo_on_spot_places_the_can(server, credentials, tmp_path, mode):
    main(demo_args(server, mode, tmp_path))  # exit 1 only for unmet timing/accuracy goals: judged below
    report = json.loads((tmp_path / "report.json").read_text())
    assert (tmp_path / "report.html").is_file()
    summary = report["modes"][mode]
    assert report["placed_source"].startswith("the robot's world object service")
    assert report["robot"] == "spot"
    live = report["live"][mode]
    assert live["ticks"] > 0 and live["frames"] > 0
    # Every command the safety layer refused was refused for a reason it checked (none here), and the robot
    # never refused one (that would have latched a fault and stopped the run).
    assert summary["commands_rejected"] == 0, summary
    assert live["safety"]["robot_unavailable"] == 0
    if mode == "semi":
        # Detection on the served segmentation, our check of the plan, then Spot's own PickObjectInImage.
        stages = [g["stage"] for g in summary["grasps"]]
        assert "spot_grasp" in stages and "succeeded" in stages, summary["grasps"]
    if summary["placed"] != ["chips_can"]:  # live on wall time: say where the can went (one manual run in 34 missed)
        can = server.robot.call(lambda sim: sim.object_pose("chips_can")).translation.round(3).tolist()
        pytest.fail(json.dumps({"can_body_m": can, **{k: summary[k] for k in (
            "duration_s", "operator_finished", "grasps", "mode_events", "ee_error_m", "commands_held")}}))
    assert report["success"]["overall"]
    assert server.robot.snapshot().stowed  # the session ended with the arm stowed


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_demo_on_spot_unreachable_is_one_line_and_exit_2(credentials, tmp_path, caplog):
    port = free_port()  # nothing listens there
    with caplog.at_level(logging.ERROR):
        code = main(["demo", "--robot", "spot", "--hostname", "127.0.0.1", "--port", str(port), "--scenario", "short",
                     "--mode", "manual", "--out", str(tmp_path), "--set", "spot.rpc_timeout_s=0.5"])
    assert code == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "\n" not in errors[0], errors
    assert f"127.0.0.1:{port}" in errors[0] and "reach" in errors[0], errors[0]
    assert not (tmp_path / "report.json").exists()


def test_demo_on_spot_wrong_password_exit_2(server, monkeypatch, tmp_path, caplog):
    monkeypatch.setenv("BOSDYN_CLIENT_USERNAME", "user")
    monkeypatch.setenv("BOSDYN_CLIENT_PASSWORD", "wrong")
    with caplog.at_level(logging.ERROR):
        code = main(demo_args(server, "manual", tmp_path))
    assert code == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "refused the login" in errors[0], errors
