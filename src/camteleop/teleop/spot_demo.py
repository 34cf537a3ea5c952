"""The demo on Spot: the virtual operator does the pick-and-place through the live loop, on wall time.

``camteleop demo --robot spot`` runs each mode as a live session against a Spot (in practice ``camteleop
sim-spot``): the virtual operator is a real-time :class:`~camteleop.cameras.synthetic.SyntheticSource`, the loop
runs in :func:`~camteleop.teleop.live.run_live` with no physics of its own (it runs on the robot), every command
goes through the :class:`~camteleop.safety.filter.SafetyLayer` to :class:`~camteleop.robots.spot.SpotRobot`, and
semi-autonomous grasps use :class:`~camteleop.autonomy.spot_autonomy.SpotAutonomy` (Spot's Manipulation API).

Each mode is one robot session (connect, power, stand, unstow ... stow, return the lease). ``sim-spot`` resets
its objects for each new lease holder, so the modes run one after the other on one server, each on a fresh
table. Which objects ended in the box comes from the robot's world object service: ``sim-spot`` lists its
simulation's objects there (the truth, never read by the control side); a robot that does not list them gets
no placed objects, and the report says where the figure came from (``placed_source``).

``video_dir`` writes ``demo_<mode>.mp4`` per mode, as the simulated demo does: the operator's view with overlays
beside the robot's. A Spot has no camera on the whole scene (the simulated demo renders one), so the robot half is
Spot's hand camera, read every :data:`HAND_VIEW_PERIOD_S` (each read is a render on ``sim-spot``).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from camteleop.cameras.base import FrameSource
from camteleop.cameras.synthetic import FrameTruth, SyntheticSource
from camteleop.config import Config
from camteleop.control.shared import SharedController
from camteleop.errors import CameraError
from camteleop.perception.pipeline import PerceptionPipeline
from camteleop.perception.session import calibration_for
from camteleop.robots.scenes import get_scene
from camteleop.safety.filter import SafetyLayer
from camteleop.telemetry.overlay import VideoWriter
from camteleop.telemetry.report import RunLog
from camteleop.teleop.demo import RunRecorder, demo_config, demo_goals, finish_run, placed_objects, scenario_objects
from camteleop.teleop.live import LiveStats, run_live
from camteleop.teleop.loop import TeleopLoop, TickRecord
from camteleop.teleop.tasks import manual_task, semi_task
from camteleop.types import OperatorObservation
from camteleop.virtual.operator import OperatorView, VirtualOperator
from camteleop.virtual.trackers import ScriptedBodyTracker, ScriptedHandTracker

if TYPE_CHECKING:
    from camteleop.robots.spot import SpotRobot

log = logging.getLogger(__name__)

#: Where the report's placed objects come from.
PLACED_SOURCE = "the robot's world object service (sim-spot lists its simulation's objects there)"
#: The video's robot half (Spot's hand camera) is read this often, seconds.
HAND_VIEW_PERIOD_S = 0.5


class _SpotVideo:
    """A Spot run's annotated video: each operator view with overlays beside the latest image of Spot's hand camera.

    Frames are written on the camera thread as they are perceived; a worker thread reads the hand camera.
    """

    def __init__(self, path: Path, fps: float, robot: SpotRobot) -> None:
        self.writer = VideoWriter(path, fps)
        self.robot = robot
        self._hand: np.ndarray | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, name="spot-video", daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        from camteleop.robots.spot import SpotError

        while not self._stop.is_set():
            try:
                color = self.robot.hand_image().frame.color
            except SpotError as exc:  # the run itself reports a failing robot
                log.debug("video: no hand camera image: %s", exc)
            else:
                with self._lock:
                    self._hand = color
            self._stop.wait(HAND_VIEW_PERIOD_S)

    def write(self, view_rgb: np.ndarray) -> None:
        """Append one frame: the operator view and, scaled to its height, Spot's hand camera (black before one)."""
        with self._lock:
            hand = self._hand
            if self._stop.is_set():
                return
            h = view_rgb.shape[0]
            if hand is None:
                right = np.zeros_like(view_rgb)
            else:
                right = cv2.resize(hand, (round(hand.shape[1] * h / hand.shape[0]), h))
            self.writer.write(np.concatenate([view_rgb, right], axis=1))

    def close(self) -> None:
        """Stop reading the hand camera and finish the file."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        with self._lock:
            self.writer.close()


class _Recorder(RunRecorder):
    """The shared recorder fed from the live loop's ticks: a tick after a new perceived frame records it too."""

    def __init__(self, cfg: Config, source: SyntheticSource, run: RunLog) -> None:
        super().__init__(cfg, run)
        self.source = source
        self._obs: OperatorObservation | None = None
        self._truth: FrameTruth | None = None

    def on_tick(self, loop: TeleopLoop, record: TickRecord) -> None:
        obs = loop.latest
        latency_ms = None
        if obs is not None and obs is not self._obs:  # a new frame was perceived since the last tick
            self._obs = obs
            try:
                self._truth = self.source.truth(obs.seq)
            except CameraError:  # read long ago (the tick fell far behind): no truth to compare with
                self._truth = None
            if self._truth is not None:
                self.frame(record.t_s, obs, self._truth, loop.controller.mode)
            # Perception's own time plus the tick that used it, as the simulated demo counts it.
            latency_ms = float(sum(obs.stage_ms.values())) + record.tick_ms
        self.tick(loop, record, self._truth, latency_ms)


def run_spot_mode(cfg: Config, mode: str, scenario: str, seed: int, max_time_s: float = 300.0,
                  video_dir: Path | None = None) -> tuple[RunLog, LiveStats]:
    """Run one mode of a scenario live against the Spot at ``spot.hostname``/``spot.port``.

    ``video_dir``: also write ``demo_<mode>.mp4`` there (the operator view beside Spot's hand camera).

    Returns:
        The run's log (as the simulated demo's) and the live loop's statistics (tick and frame rates).

    Raises:
        ConfigError: Unknown mode or scenario.
        SpotError: The robot could not be reached or started (the message says what happened).
    """
    from camteleop.autonomy.spot_autonomy import SpotAutonomy
    from camteleop.robots.spot import SpotRobot

    scene_name, objects = scenario_objects(mode, scenario)
    cfg = demo_config(dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, scene=scene_name)))
    cfg = dataclasses.replace(cfg, detection=dataclasses.replace(cfg.detection, seed=seed),
                              camera=dataclasses.replace(cfg.camera, realtime=True))
    scene = get_scene(scene_name)  # the scene the robot stands in (sim-spot: its --scene / sim.scene)
    run = RunLog(mode=mode, objects_total=len(objects))
    with SpotRobot(cfg.spot) as robot:
        safety = SafetyLayer(robot, scene, cfg.safety, planner_seed=seed)
        autonomy = SpotAutonomy(robot, safety, cfg, scene)
        phases = (manual_task if mode == "manual" else semi_task)(scene, objects, cfg.grasp)
        initial = robot.state()
        controller = SharedController(cfg.control)

        def view() -> OperatorView:
            # Runs on the camera thread: the safety layer's last state, never a robot read of its own.
            state = safety.robot_state or initial
            return OperatorView(state.body_T_hand, autonomy.routine.running, controller.mode, state.holding)

        operator = VirtualOperator(phases, cfg.control, view, name=f"{scenario}/{mode} on Spot")
        source = SyntheticSource(cfg.camera, operator, seed=seed)
        recorder = _Recorder(cfg, source, run)
        stop = threading.Event()

        def loop_for(opened: FrameSource) -> TeleopLoop:
            calibration = calibration_for(cfg, opened)
            pipeline = PerceptionPipeline(cfg, calibration.camera_T_marker, ScriptedBodyTracker(source, seed=seed + 1),
                                          ScriptedHandTracker(source, seed=seed + 2))
            return TeleopLoop(cfg, pipeline, controller, safety, autonomy)

        def on_tick(loop: TeleopLoop, record: TickRecord) -> None:
            recorder.on_tick(loop, record)
            if operator.done:
                stop.set()

        video = None if video_dir is None else _SpotVideo(video_dir / f"demo_{mode}.mp4", cfg.camera.fps, robot)
        t0 = time.monotonic()
        try:
            stats = run_live(loop_for, source, robot, duration_s=max_time_s, stop_event=stop, on_tick=on_tick,
                             on_view=None if video is None else video.write)
        finally:
            autonomy.close()
            if video is not None:
                video.close()
        run.duration_s = time.monotonic() - t0
        run.operator_done = operator.done
        run.objects_placed = placed_objects(scene, robot.world_object_poses(), objects)
    finish_run(run, controller, safety, autonomy)
    log.info("%s on Spot: %d/%d objects placed", mode, len(run.objects_placed), len(objects))
    return run, stats


def run_spot_demo(cfg: Config, modes: tuple[str, ...], scenario: str, seed: int, out: Path,
                  video: bool = False) -> dict[str, Any]:
    """Run the modes against Spot one after the other and write the report (and a video per mode); returns it."""
    from camteleop.telemetry.report import write_report

    t0 = time.perf_counter()
    results = [run_spot_mode(cfg, mode, scenario, seed, video_dir=out if video else None) for mode in modes]
    runs = [run for run, _ in results]
    wall_s = time.perf_counter() - t0
    live = {run.mode: stats.to_dict() for run, stats in results}
    return write_report(out, runs, {"scenario": scenario, "seed": seed, "robot": "spot",
                                    "spot": f"{cfg.spot.hostname}:{cfg.spot.port}", "wall_time_s": round(wall_s, 1),
                                    "placed_source": PLACED_SOURCE, "live": live, "goals": demo_goals(runs)})


__all__ = ["PLACED_SOURCE", "run_spot_demo", "run_spot_mode"]
