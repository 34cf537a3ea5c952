"""``camteleop run`` and the live driver: the real loop on wall time with the virtual operator as the camera.

Nothing is mocked: the synthetic camera renders the operator with MuJoCo, the simulated Spot runs its physics,
the safety layer verifies every command. Timings are asserted loosely (a loaded 2-core CI machine renders the
operator at a few frames per second); behaviour is asserted exactly.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from camteleop.cameras.base import FrameSource
from camteleop.cameras.synthetic import SyntheticSource
from camteleop.config import Config, load_config
from camteleop.control.shared import SharedController
from camteleop.errors import CameraTimeoutError
from camteleop.perception.pipeline import PerceptionPipeline
from camteleop.perception.session import calibration_for
from camteleop.robots.sim import SimRobot
from camteleop.safety.filter import SafetyLayer
from camteleop.teleop.demo import demo_config
from camteleop.teleop.live import LiveStats, run_live
from camteleop.teleop.loop import SimAutonomy, TeleopLoop, TickRecord
from camteleop.teleop.tasks import manual_task
from camteleop.types import Intrinsics, RGBDFrame
from camteleop.virtual.operator import OperatorView, VirtualOperator
from camteleop.virtual.trackers import ScriptedBodyTracker, ScriptedHandTracker

#: Longest a live run in these tests may take before it is cut off (it normally stops much earlier), seconds.
CAP_S = 30.0


def _config() -> Config:
    # 10 fps: the software renderer manages about that on a CI core, so the operator's script keeps wall time.
    cfg = demo_config(load_config(None, ["camera.fps=10", "camera.timeout_s=0.5", "marker.frames=3"]))
    return dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, realtime=True))


class StallingSource(FrameSource):
    """The inner source's frames until :attr:`stall` is set, then only camera timeouts (an unplugged camera)."""

    def __init__(self, inner: FrameSource) -> None:
        super().__init__(inner.cfg)
        self.inner = inner
        self.stall = threading.Event()

    def _open(self) -> Intrinsics:
        self.inner.open()
        return self.inner.intrinsics

    def _read(self) -> RGBDFrame:
        if self.stall.is_set():
            time.sleep(self.cfg.timeout_s)
            raise CameraTimeoutError(f"no frame within {self.cfg.timeout_s} s (test stall)")
        return self.inner.read()

    def _close(self) -> None:
        self.inner.close()


def _run(cfg: Config, on_tick: Callable[[TeleopLoop, TickRecord], None], stop: threading.Event,
         wrap: Callable[[SyntheticSource], FrameSource] | None = None) -> tuple[LiveStats, list[dict[str, Any]]]:
    """The virtual operator doing the manual task, live; returns the stats and one row per tick."""
    rows: list[dict[str, Any]] = []
    with SimRobot(cfg.sim) as robot:
        safety = SafetyLayer(robot, robot.scene, cfg.safety, planner_seed=0)
        autonomy = SimAutonomy(robot, cfg)
        initial = robot.state()
        operator = VirtualOperator(manual_task(robot.scene, ("chips_can",), cfg.grasp), cfg.control,
                                   lambda: OperatorView((safety.robot_state or initial).body_T_hand))
        synthetic = SyntheticSource(cfg.camera, operator)
        source = wrap(synthetic) if wrap is not None else synthetic

        def loop_for(opened: FrameSource) -> TeleopLoop:
            calibration = calibration_for(cfg, opened)
            pipeline = PerceptionPipeline(cfg, calibration.camera_T_marker, ScriptedBodyTracker(synthetic),
                                          ScriptedHandTracker(synthetic))
            return TeleopLoop(cfg, pipeline, SharedController(cfg.control), safety, autonomy)

        def record(loop: TeleopLoop, rec: TickRecord) -> None:
            state = loop.safety.robot_state
            assert state is not None
            d = rec.decision
            rows.append({"t": time.monotonic(), "action": d.action, "held_stale": d.held_stale,
                         "target": None if d.target is None else d.target.translation.copy(),
                         "hand": state.body_T_hand.translation.copy(),
                         "q_sent": None if d.sent is None else d.sent.q_arm_rad.copy(),
                         "gripper_sent": None if d.sent is None else d.sent.gripper_open_fraction})
            on_tick(loop, rec)

        sim_t0 = robot.time_s
        stats = run_live(loop_for, source, robot, physics=robot.advance, duration_s=CAP_S, stop_event=stop,
                         on_tick=record)
        rows.append({"sim_s": robot.time_s - sim_t0})
    return stats, rows


def test_live_loop_follows_the_operator_on_wall_time() -> None:
    cfg = _config()
    stop = threading.Event()
    follows = [0]

    def on_tick(loop: TeleopLoop, rec: TickRecord) -> None:
        follows[0] += rec.decision.action == "follow"
        if follows[0] >= 100:  # a second of following at 100 Hz
            stop.set()

    stats, rows = _run(cfg, on_tick, stop)
    sim_s = rows.pop()["sim_s"]
    assert stats.stop_reason == "stop requested", stats.summary()
    assert stats.ticks == len(rows) > 0
    # The physics kept with the wall clock (less what a too-slow simulation had to skip, counted).
    assert sim_s + stats.physics_dropped_s == pytest.approx(stats.duration_s, abs=0.05)
    assert stats.tick_rate_hz > 30.0, stats.summary()  # 100 Hz asked; loose for a loaded machine
    assert stats.frames > 5 and stats.timeouts == 0
    assert stats.safety["commands_sent"] > 0 and stats.safety["commands_rejected"] == 0
    assert stats.safety["followed"] >= 100
    hands = np.array([r["hand"] for r in rows])
    assert np.linalg.norm(hands[-1] - hands[0]) > 0.05, "the arm did not move"
    # While following, the hand closes in on the mapped wrist (the safety layer's target) of 0.1 s before; the
    # speed limit may keep it a few centimetres behind an operator who moves fast.
    k = 10
    closer = [float(np.linalg.norm(later["hand"] - r["target"])) < float(np.linalg.norm(r["hand"] - r["target"]))
              for r, later in zip(rows, rows[k:], strict=False)
              if r["action"] == "follow" and r["target"] is not None
              and float(np.linalg.norm(r["hand"] - r["target"])) > 0.01]
    assert len(closer) > 20 and np.mean(closer) > 0.8, (len(closer), np.mean(closer))


def test_camera_that_stops_holds_the_arm_and_the_gripper(caplog: pytest.LogCaptureFixture) -> None:
    cfg = _config()
    stop = threading.Event()
    holder: dict[str, Any] = {"source": None, "follows": 0, "stall_t": None}

    def wrap(inner: SyntheticSource) -> FrameSource:
        holder["source"] = StallingSource(inner)
        return holder["source"]

    def on_tick(loop: TeleopLoop, rec: TickRecord) -> None:
        holder["follows"] += rec.decision.action == "follow"
        if holder["stall_t"] is None and holder["follows"] >= 30:  # the arm follows the operator: unplug
            holder["source"].stall.set()
            holder["stall_t"] = time.monotonic()
        elif holder["stall_t"] is not None and time.monotonic() - holder["stall_t"] > 2.5:
            stop.set()

    caplog.set_level("INFO")
    stats, rows = _run(cfg, on_tick, stop, wrap)
    rows.pop()
    assert holder["stall_t"] is not None, f"the arm never followed: {stats.summary()}"
    assert stats.stop_reason == "stop requested" and stats.timeouts >= 3, stats.summary()
    stall_t = holder["stall_t"]
    # A frame being rendered when the camera stalled still arrives; after it the command goes stale.
    after = [r for r in rows if r["t"] > stall_t + 1.0]
    assert len(after) > 50
    assert all(r["action"] == "hold" for r in after), {r["action"] for r in after}
    assert any(r["held_stale"] for r in after)  # between timeouts (0.5 s) the command goes stale (0.3 s)
    before = [r for r in rows if r["t"] <= stall_t and r["gripper_sent"] is not None]
    assert {r["gripper_sent"] for r in after} == {before[-1]["gripper_sent"]}, "the gripper changed"
    q = np.array([r["q_sent"] for r in after])
    assert np.ptp(q, axis=0).max() < 1e-9, "the held joint targets changed"
    hands = np.array([r["hand"] for r in after if r["t"] > stall_t + 1.5])
    assert np.linalg.norm(hands - hands[0], axis=1).max() < 0.01
    assert "camera stopped delivering" in caplog.text


def _no_constant(name: str) -> None:
    raise AssertionError(f"not strict JSON: {name}")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "camteleop", "run", *args]


def _env() -> dict[str, str]:
    return {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def test_cli_synthetic_run_prints_its_summary() -> None:
    proc = subprocess.run(_cli("--source", "synthetic", "--robot", "sim", "--duration-s", "5", "--no-window",
                               "--json"), capture_output=True, text=True, timeout=120, env=_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1], parse_constant=_no_constant)
    assert summary["stop_reason"] == "duration" and summary["source"] == "synthetic"
    assert summary["ticks"] > 100 and summary["frames"] > 0
    assert summary["safety"]["commands_sent"] > 0
    assert "live run stopped (duration)" in proc.stderr


def test_cli_stops_cleanly_on_sigint() -> None:
    proc = subprocess.Popen(_cli("--source", "synthetic", "--no-window", "--json"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env())
    lines: list[str] = []
    ticking = threading.Event()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            if "live: ticking" in line:
                ticking.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert ticking.wait(90), "".join(lines)[-3000:]
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(5)
    assert proc.stdout is not None
    out = proc.stdout.read()
    err = "".join(lines)
    assert rc in (0, 130), err[-3000:]
    assert "Traceback" not in err, err[-3000:]
    if rc == 0:
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["stop_reason"] == "interrupted" and summary["ticks"] > 0


def test_cli_plays_a_recording_to_its_end(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    made = subprocess.run([sys.executable, "-m", "camteleop", "record", "--source", "synthetic", "--out", str(rec),
                           "--frames", "12", "--set", "camera.width=320", "--set", "camera.height=240"],
                          capture_output=True, text=True, timeout=120, env=_env())
    assert made.returncode == 0, made.stderr[-3000:]
    proc = subprocess.run(_cli("--source", str(rec), "--no-window", "--json", "--set", "marker.frames=3"),
                          capture_output=True, text=True, timeout=120, env=_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1], parse_constant=_no_constant)
    assert summary["stop_reason"] == "source ended" and summary["frames"] > 0, summary
    assert summary["safety"]["commands_rejected"] == 0


@pytest.mark.parametrize("args, message", [
    (("--source", "/nonexistent/recording"), "no such file or folder"),
    (("--source", "synthetic", "--calibration", "/nonexistent/calib.yaml"), "calibration file not found"),
    (("--source", "synthetic", "--set", "marker.marker_id=49", "--set", "marker.frames=2"), "marker id 49"),
])
def test_cli_bad_input_is_one_line_and_exit_2(args: tuple[str, ...], message: str, tmp_path: Path) -> None:
    proc = subprocess.run(_cli(*args, "--no-window", "--duration-s", "5"), capture_output=True, text=True,
                          timeout=120, env=_env())
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("ERROR")]
    assert len(errors) == 1 and message in errors[0], proc.stderr[-3000:]
