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
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from pathlib import Path
from typing import Any

from camteleop.cameras.base import FrameSource
from camteleop.cameras.synthetic import FrameTruth, SyntheticSource
from camteleop.config import Config
from camteleop.control.shared import SharedController
from camteleop.errors import CameraError
from camteleop.perception.pipeline import PerceptionPipeline
from camteleop.perception.session import calibration_for
from camteleop.robots.scenes import get_scene
from camteleop.safety.filter import SafetyLayer
from camteleop.telemetry.report import RunLog
from camteleop.teleop.demo import RunRecorder, demo_config, demo_goals, finish_run, placed_objects, scenario_objects
from camteleop.teleop.live import LiveStats, run_live
from camteleop.teleop.loop import TeleopLoop, TickRecord
from camteleop.teleop.tasks import manual_task, semi_task
from camteleop.types import OperatorObservation
from camteleop.virtual.operator import OperatorView, VirtualOperator
from camteleop.virtual.trackers import ScriptedBodyTracker, ScriptedHandTracker

log = logging.getLogger(__name__)

#: Where the report's placed objects come from.
PLACED_SOURCE = "the robot's world object service (sim-spot lists its simulation's objects there)"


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


def run_spot_mode(cfg: Config, mode: str, scenario: str, seed: int,
                  max_time_s: float = 300.0) -> tuple[RunLog, LiveStats]:
    """Run one mode of a scenario live against the Spot at ``spot.hostname``/``spot.port``.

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
            return OperatorView(state.body_T_hand, autonomy.routine.running, controller.mode)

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

        t0 = time.monotonic()
        try:
            stats = run_live(loop_for, source, robot, duration_s=max_time_s, stop_event=stop, on_tick=on_tick)
        finally:
            autonomy.close()
        run.duration_s = time.monotonic() - t0
        run.operator_done = operator.done
        run.objects_placed = placed_objects(scene, robot.world_object_poses(), objects)
    finish_run(run, controller, safety, autonomy)
    log.info("%s on Spot: %d/%d objects placed", mode, len(run.objects_placed), len(objects))
    return run, stats


def run_spot_demo(cfg: Config, modes: tuple[str, ...], scenario: str, seed: int, out: Path) -> dict[str, Any]:
    """Run the modes against Spot one after the other and write the report; returns it."""
    from camteleop.telemetry.report import write_report

    t0 = time.perf_counter()
    results = [run_spot_mode(cfg, mode, scenario, seed) for mode in modes]
    runs = [run for run, _ in results]
    wall_s = time.perf_counter() - t0
    live = {run.mode: stats.to_dict() for run, stats in results}
    return write_report(out, runs, {"scenario": scenario, "seed": seed, "robot": "spot",
                                    "spot": f"{cfg.spot.hostname}:{cfg.spot.port}", "wall_time_s": round(wall_s, 1),
                                    "placed_source": PLACED_SOURCE, "live": live, "goals": demo_goals(runs)})


__all__ = ["PLACED_SOURCE", "run_spot_demo", "run_spot_mode"]
