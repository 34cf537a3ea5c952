"""The demo: the virtual operator performs the paper's pick-and-place task through the whole system.

Per mode (manual, semi-autonomous) a fresh simulation: the operator's RGB-D view is rendered, the ArUco marker
calibrated, the wrist and hand tracked, the shared controller maps the wrist to the robot, the safety layer
verifies every command, and the simulated Spot moves, grasps and carries for real. Time is simulated: the
loop ticks at the safety rate, a camera frame arrives every 1/fps, physics advances between ticks.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from camteleop.autonomy.grasp import SHOULDER_BODY_M
from camteleop.cameras.synthetic import FrameTruth, SyntheticSource
from camteleop.config import Config
from camteleop.control.mapping import axis_matrix
from camteleop.control.shared import SharedController
from camteleop.errors import ConfigError
from camteleop.geometry import Pose
from camteleop.perception.pipeline import PerceptionPipeline
from camteleop.perception.session import calibration_for
from camteleop.robots.scenes import SceneSpec
from camteleop.robots.sim import SimRobot
from camteleop.robots.spot_model import BODY_HEIGHT_M
from camteleop.safety.filter import SafetyLayer
from camteleop.telemetry.overlay import VideoWriter, draw_overlay
from camteleop.telemetry.report import RunLog
from camteleop.teleop.loop import Autonomy, SimAutonomy, TeleopLoop, TickRecord
from camteleop.teleop.tasks import manual_task, semi_task
from camteleop.types import CommandSource, ControlMode, OperatorObservation
from camteleop.virtual.operator import OperatorView, VirtualOperator
from camteleop.virtual.scene import SceneConfig
from camteleop.virtual.trackers import ScriptedBodyTracker, ScriptedHandTracker

log = logging.getLogger(__name__)

#: Scenarios: scene and the objects to place, in order.
SCENARIOS: dict[str, tuple[str, tuple[str, ...]]] = {
    "paper": ("tabletop", ("chips_can", "bottle")),
    "short": ("tabletop", ("chips_can",)),
    "cluttered": ("cluttered", ("chips_can", "bottle")),
}
MODES = ("manual", "semi")
#: The operator counts as holding still below this wrist speed, for at least SETTLED_S (end-effector error).
SETTLED_SPEED_M_S, SETTLED_S = 0.05, 0.5
#: The arm is held back by contact when its hand is this far from the hand pose it was commanded to, metres.
BLOCKED_M = 0.02


def demo_config(cfg: Config) -> Config:
    """The demo's settings on top of the user's: synthetic camera, the operator's shoulder, gripper pointing down.

    Grasping from above needs the gripper to point straight down; the operator's palm roll turns it about the
    vertical (the hand's x axis), so the IK tracks the full orientation.

    The mapping's offset is set so that the virtual operator's shoulder (not the marker origin) stands for the
    Spot shoulder, which the paper's mapping assumes.
    """
    scene = SceneConfig()
    a = axis_matrix(cfg.control.axis_map)
    offset = SHOULDER_BODY_M - cfg.control.scale * a @ np.asarray(scene.p_shoulder_marker)
    control = dataclasses.replace(cfg.control, nominal_rpy_deg=(0.0, 90.0, 0.0), track_orientation="full",
                                  offset_m=(float(offset[0]), float(offset[1]), float(offset[2])))
    # 320 x 240 (the D435's smallest 4:3 colour mode, the same field of view): rendering the operator's view is
    # most of the demo's time on a CPU, and the wrist error stays well inside its goal.
    camera = dataclasses.replace(cfg.camera, source="synthetic", realtime=False, loop=False, width=320, height=240)
    sim = dataclasses.replace(cfg.sim, initial_pose="ready")
    return dataclasses.replace(cfg, control=control, camera=camera, sim=sim)


def _placed(robot: SimRobot, names: tuple[str, ...]) -> list[str]:
    return placed_objects(robot.scene, {name: robot.object_pose(name) for name in names}, names)


def placed_objects(scene: SceneSpec, body_T_objects: dict[str, Pose], names: tuple[str, ...]) -> list[str]:
    """The objects among ``names`` whose pose (body frame) is inside the scene's storage box."""
    box = next(o for o in scene.obstacles if o.kind == "storage_box")
    floor = next(s for s in box.shapes if s.part == "floor")
    hx, hy = floor.size[0], floor.size[1]
    out = []
    for name in names:
        if name not in body_T_objects:
            continue
        p_world = body_T_objects[name].translation + np.array([0.0, 0.0, BODY_HEIGHT_M])
        d = p_world[:2] - np.asarray(box.pos_m[:2])
        if abs(d[0]) < hx and abs(d[1]) < hy and p_world[2] < box.pos_m[2] + 0.2:
            out.append(name)
    return out


def run_mode(cfg: Config, mode: str, scenario: str, seed: int, video_dir: Path | None = None,
             max_time_s: float = 150.0) -> RunLog:
    """Run one mode of a scenario and return its log."""
    scene_name, objects = scenario_objects(mode, scenario)
    cfg = demo_config(dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, scene=scene_name)))
    cfg = dataclasses.replace(cfg, detection=dataclasses.replace(cfg.detection, seed=seed))
    run = RunLog(mode=mode, objects_total=len(objects))
    with SimRobot(cfg.sim) as robot:
        safety = SafetyLayer(robot, robot.scene, cfg.safety, planner_seed=seed)
        autonomy = SimAutonomy(robot, cfg)  # the operator may switch modes at any time
        phases = (manual_task if mode == "manual" else semi_task)(robot.scene, objects, cfg.grasp)
        controller = SharedController(cfg.control)

        def view() -> OperatorView:
            state = safety.robot_state or robot.state()
            # A person sees the objects and whether the gripper holds one (and aims again when a grasp slipped).
            return OperatorView(state.body_T_hand, autonomy.routine.running, controller.mode, state.holding,
                                {name: robot.object_pose(name).translation for name in objects})

        operator = VirtualOperator(phases, cfg.control, view, name=f"{scenario}/{mode}")
        source = SyntheticSource(cfg.camera, operator, seed=seed)
        with source:
            calibration = calibration_for(cfg, source)
            pipeline = PerceptionPipeline(cfg, calibration.camera_T_marker, ScriptedBodyTracker(source, seed=seed + 1),
                                          ScriptedHandTracker(source, seed=seed + 2))
            loop = TeleopLoop(cfg, pipeline, controller, safety, autonomy)
            _simulate(cfg, loop, robot, source, operator, run, video_dir, max_time_s)
            pipeline.close()
        run.objects_placed = _placed(robot, objects)
        finish_run(run, controller, safety, autonomy)
    return run


def scenario_objects(mode: str, scenario: str) -> tuple[str, tuple[str, ...]]:
    """The scene and the objects to place of a scenario, after checking the mode and the scenario's names.

    Raises:
        ConfigError: Unknown mode or scenario.
    """
    if mode not in MODES:
        raise ConfigError(f"--mode: {mode!r} is not allowed; choose one of {', '.join(MODES)} or both")
    if scenario not in SCENARIOS:
        raise ConfigError(f"--scenario: {scenario!r} is not allowed; choose one of {', '.join(SCENARIOS)}")
    return SCENARIOS[scenario]


def finish_run(run: RunLog, controller: SharedController, safety: SafetyLayer, autonomy: Autonomy) -> None:
    """Copy the controller's events, the grasps (semi-autonomous mode) and the safety counters into the log."""
    run.events = [(e.t_s, e.name, str(e.mode)) for e in controller.events]
    if run.mode == "semi":
        run.grasps = [{"t_s": round(t, 2), "stage": s, "why": w} for t, s, w in autonomy.routine.history]
    counters = safety.counters
    run.commands_rejected = counters.commands_rejected
    run.commands_clamped = counters.commands_clamped


class RunRecorder:
    """Fills a :class:`RunLog` from the loop's frames and ticks; the simulated and the live demo share it.

    Args:
        cfg: The demo's configuration (mapping and speed limit).
        run: The log to fill.
    """

    def __init__(self, cfg: Config, run: RunLog) -> None:
        self.run = run
        self._a = axis_matrix(cfg.control.axis_map)
        self._scale, self._offset = cfg.control.scale, np.asarray(cfg.control.offset_m)
        self._max_speed = cfg.safety.max_linear_speed_m_s
        self._last_gesture: object = None
        self._slow_since = self._catch_up_s = 0.0

    def _body(self, p_wrist_marker: Any) -> np.ndarray:
        return self._scale * self._a @ np.asarray(p_wrist_marker) + self._offset

    def frame(self, t_s: float, obs: OperatorObservation, truth: FrameTruth, mode: ControlMode) -> None:
        """A perceived frame and the operator's truth for it."""
        run = self.run
        run.frame_t_s.append(t_s)
        run.wrist_true.append(np.asarray(truth.p_wrist_marker))
        run.wrist_est.append(None if obs.p_wrist_marker is None else np.asarray(obs.p_wrist_marker))
        run.wrist_speed_mps.append(truth.speed_mps)
        if obs.gesture != self._last_gesture:
            run.gestures.append((t_s, obs.gesture.value, mode.value))
            self._last_gesture = obs.gesture

    def tick(self, loop: TeleopLoop, record: TickRecord, truth: FrameTruth | None,
             latency_ms: float | None = None) -> None:
        """Record a control tick.

        Args:
            loop: The loop that ticked.
            record: What the tick did.
            truth: The operator's truth of the latest frame (None: none yet).
            latency_ms: Frame to command, when this tick was the first after a frame.
        """
        run, t, decision = self.run, record.t_s, record.decision
        if latency_ms is not None:
            run.latency_ms.append(latency_ms)
        if decision.sent is not None and not decision.rejected and np.isfinite(decision.min_clearance_m):
            # a refused configuration was not sent (the hold re-sent the last verified one)
            run.min_clearance_m = min(run.min_clearance_m, decision.min_clearance_m)
        run.commands_sent += decision.sent is not None
        run.commands_held += decision.held
        state = loop.safety.robot_state
        if state is None or truth is None:
            return
        run.tick_t_s.append(t)
        run.target_true_body.append(self._body(truth.p_wrist_marker))
        est = loop.latest.p_wrist_marker if loop.latest is not None else None
        run.target_est_body.append(None if est is None else self._body(est))
        run.hand_body.append(state.body_T_hand.translation.copy())
        if truth.speed_mps >= SETTLED_SPEED_M_S:
            # Still moving: once it stops, the arm needs the time to cover its lag at its speed limit.
            self._slow_since = t
            self._catch_up_s = float(np.linalg.norm(run.target_true_body[-1] - run.hand_body[-1])) / self._max_speed
        # The end-effector error is the steady-state error while the arm follows the operator: the operator has
        # held still for a moment (and for as long as the arm needs to catch up at its speed limit) and the arm is
        # not re-engaging (the lag behind a moving wrist and the slow catch-up after a loss are the speed limits'
        # doing, plotted separately).
        # Nor is it held back by contact (the object it holds standing on the box floor, the jaws set down on an
        # object's top): the hand is then short of the pose the safety layer commanded, which it would reach free.
        cmd, sent = record.command, decision.sent
        blocked = bool(sent is not None and sent.body_T_hand_target is not None and float(np.linalg.norm(
            sent.body_T_hand_target.translation - run.hand_body[-1])) > BLOCKED_M)
        following = bool(cmd is not None and cmd.source in (CommandSource.MANUAL, CommandSource.ASSIST)
                         and decision.action == "follow" and not decision.clamped_workspace
                         and not decision.converging and t - self._slow_since >= SETTLED_S + self._catch_up_s)
        run.blocked_ticks += following and blocked
        run.following.append(following and not blocked)


def demo_goals(runs: list[RunLog]) -> dict[str, bool]:
    """The demo's goals over its runs (issue 4)."""
    summaries = [r.summary() for r in runs]
    ee = [s["ee_error_m"]["mean"] for s in summaries]
    lat = [s["latency_ms"]["p50"] for s in summaries]
    return {
        "all_objects_placed": all(s["success"] for s in summaries),
        "ee_error_mean_below_0.03m": all(e is not None and e < 0.03 for e in ee),
        "latency_p50_below_50ms": all(v is not None and v < 50.0 for v in lat),
        "no_collision": all(r.min_clearance_m >= 0.0 for r in runs),
    }


def _simulate(cfg: Config, loop: TeleopLoop, robot: SimRobot, source: SyntheticSource, operator: VirtualOperator,
              run: RunLog, video_dir: Path | None, max_time_s: float) -> None:
    dt = 1.0 / cfg.safety.rate_hz
    frame_dt = 1.0 / cfg.camera.fps
    recorder = RunRecorder(cfg, run)
    video = None
    if video_dir is not None:
        video = VideoWriter(video_dir / f"demo_{run.mode}.mp4", cfg.camera.fps)
    t, next_frame = 0.0, 0.0
    pending_latency: float | None = None
    truth = None
    with tqdm(total=int(max_time_s), unit="s", desc=f"demo {run.mode}", file=sys.stderr, disable=None,
              bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} sim s") as bar:
        while t < max_time_s and not operator.done:
            if t >= next_frame:
                next_frame += frame_dt
                frame = source.read()
                truth = source.truth(frame.seq)
                t0 = time.perf_counter()
                obs = loop.observe(frame, t)
                pending_latency = (time.perf_counter() - t0) * 1e3
                recorder.frame(t, obs, truth, loop.controller.mode)
                if video is not None:
                    left = draw_overlay(frame.color, obs, frame.intrinsics, loop.pipeline.camera_T_marker)
                    right, _ = robot.render("scene")
                    video.write(np.concatenate([left, right], axis=1))
            record = loop.tick(t)
            recorder.tick(loop, record, truth, None if pending_latency is None else pending_latency + record.tick_ms)
            pending_latency = None
            robot.advance(dt)
            t += dt
            if int(t) > bar.n:
                bar.update(int(t) - bar.n)
    if video is not None:
        video.close()
    run.duration_s = t
    run.operator_done = operator.done


def run_demo(cfg: Config, modes: tuple[str, ...], scenario: str, seed: int, out: Path,
             video: bool) -> dict[str, Any]:
    """Run the modes and write the report; returns it."""
    from camteleop.telemetry.report import write_report

    t0 = time.perf_counter()
    runs = [run_mode(cfg, mode, scenario, seed, out if video else None) for mode in modes]
    wall_s = time.perf_counter() - t0
    return write_report(out, runs, {"scenario": scenario, "seed": seed, "wall_time_s": round(wall_s, 1),
                                    "goals": demo_goals(runs)})
