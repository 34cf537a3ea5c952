"""The operator window and the MuJoCo viewer on a real X display (Xvfb), in subprocesses.

Skipped where Xvfb is not installed (``.ci/run`` installs it). Each check runs in its own process so that no
window-system state leaks into the other tests.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

XVFB = shutil.which("Xvfb")
pytestmark = pytest.mark.skipif(XVFB is None, reason="Xvfb is not installed (apt-get install xvfb)")
CAMTELEOP = Path(sys.executable).with_name("camteleop")


@pytest.fixture(scope="module")
def display() -> Iterator[dict[str, str]]:
    """A private X server; yields the environment for processes that should use it."""
    assert XVFB is not None
    for number in range(97, 120):
        if not Path(f"/tmp/.X11-unix/X{number}").exists() and not Path(f"/tmp/.X{number}-lock").exists():
            break
    proc = subprocess.Popen([XVFB, f":{number}", "-screen", "0", "1280x1024x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10.0
    while not Path(f"/tmp/.X11-unix/X{number}").exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.skip(f"Xvfb :{number} did not start")
        time.sleep(0.05)
    env = {k: v for k, v in os.environ.items() if k != "WAYLAND_DISPLAY"}
    env["DISPLAY"] = f":{number}"
    try:
        yield env
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _python(code: str, env: dict[str, str], timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout_s,
                          check=False)


def test_operator_window_shows_the_view_and_notices_it_was_closed(display: dict[str, str]) -> None:
    code = """
import cv2, numpy as np
from camteleop.teleop.live import OperatorWindow
w = OperatorWindow("camteleop test")
image = np.zeros((240, 320, 3), np.uint8)
image[:, :, 0] = 200
for _ in range(5):
    w.show(image)
print("visible", cv2.getWindowProperty("camteleop test", cv2.WND_PROP_VISIBLE))
print("closed_while_open", w.closed)
cv2.destroyWindow("camteleop test")  # as the window manager does when the operator closes it
for _ in range(3):
    w.show(image)
print("closed_after", w.closed)
w.close()
"""
    out = _python(code, display)
    assert out.returncode == 0, out.stderr
    lines = dict(line.split(" ", 1) for line in out.stdout.splitlines())
    assert float(lines["visible"]) >= 1.0
    assert lines["closed_while_open"] == "False"
    assert lines["closed_after"] == "True"


def test_live_run_with_window_and_viewer_on_a_display(display: dict[str, str]) -> None:
    env = dict(display, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    out = subprocess.run([str(CAMTELEOP), "run", "--source", "synthetic", "--robot", "sim", "--duration-s", "4",
                          "--viewer", "--set", "camera.fps=10", "--json"], env=env, capture_output=True, text=True,
                         timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Traceback" not in out.stderr
    assert "no display" not in out.stderr  # it saw the display ...
    assert "cannot open the operator window" not in out.stderr  # ... and opened the window
    assert '"stop_reason": "duration"' in out.stdout


def test_viewer_opens_and_follows_the_simulation(display: dict[str, str]) -> None:
    code = """
from camteleop.config import SimConfig
from camteleop.robots.sim import SimRobot
with SimRobot(SimConfig(viewer=True, initial_pose="ready")) as robot:
    viewer = robot._viewer
    print("running", viewer is not None and viewer.is_running())
    for _ in range(50):
        robot.advance(0.01)
    print("time", robot.state().t_s)
print("closed", robot._viewer is None)
"""
    out = _python(code, dict(display, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl")))
    assert out.returncode == 0, out.stderr[-3000:]
    lines = dict(line.split(" ", 1) for line in out.stdout.splitlines())
    assert lines["running"] == "True"
    assert float(lines["time"]) >= 0.49
    assert lines["closed"] == "True"
