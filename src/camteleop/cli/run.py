"""``camteleop run``: live teleoperation, a camera watching the operator drives the simulated Spot arm.

The same loop as the demo (perception, shared control, the grasp routine, the safety layer) on wall time: the
camera is calibrated on the ArUco marker at start (or ``--calibration FILE`` from ``camteleop calibrate --out``),
the loop ticks at ``safety.rate_hz`` and the MuJoCo physics follows the wall clock. With a display the operator
view with overlays opens in a window (``q``, Esc or closing it stops the run) and ``--viewer`` opens the MuJoCo
viewer. Ctrl-C stops cleanly: the arm holds and the camera closes. ``--source synthetic`` is the demo's virtual
operator in real time, doing the short manual pick-and-place: no camera needed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

from camteleop.cli._common import add_config_args, config_from_args
from camteleop.errors import InvalidInputError

if TYPE_CHECKING:
    from camteleop.cameras.synthetic import SyntheticSource
    from camteleop.config import Config
    from camteleop.robots.sim import SimRobot
    from camteleop.safety.filter import SafetyLayer
    from camteleop.teleop.live import OperatorWindow
    from camteleop.teleop.loop import SimAutonomy
    from camteleop.virtual.operator import VirtualOperator

log = logging.getLogger(__name__)

ROBOTS = ("sim",)  # "spot" joins when SpotRobot is wired into the live loop
#: Objects the virtual operator places with ``--source synthetic`` (the demo's short scenario), if in the scene.
SYNTHETIC_OBJECTS = ("chips_can",)


def register(sub: Any) -> None:
    """Add the command's parser."""
    from camteleop.robots.scenes import scene_names

    p = sub.add_parser("run", help="teleoperate the robot live from a camera (or the virtual operator)",
                       description=__doc__)
    p.add_argument("--source", required=True, metavar="SOURCE",
                   help="realsense | webcam | synthetic | PATH (recording folder, video, .bag/.db3)")
    p.add_argument("--robot", choices=ROBOTS, default="sim", help="the robot to drive (default: sim)")
    p.add_argument("--scene", choices=scene_names(), default=None, help="simulated scene (default: sim.scene)")
    p.add_argument("--calibration", metavar="FILE", help="use this calibration (camteleop calibrate --out) "
                   "instead of calibrating on the marker at start")
    p.add_argument("--duration-s", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--no-window", action="store_true", help="no operator window even when a display exists")
    p.add_argument("--viewer", action="store_true", help="open the MuJoCo viewer of the simulated robot "
                   "(needs a display)")
    p.add_argument("--json", action="store_true", help="print the final summary as one JSON line on stdout")
    add_config_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run live until stopped; returns 0, or 1 when the camera failed mid-run."""
    from camteleop.cameras import FrameSource, open_source
    from camteleop.control.shared import SharedController
    from camteleop.perception.calibration import Calibration
    from camteleop.perception.session import calibration_for, camera_config_for, pipeline_for
    from camteleop.robots.sim import SimRobot
    from camteleop.safety.filter import SafetyLayer
    from camteleop.teleop.live import has_display, run_live
    from camteleop.teleop.loop import SimAutonomy, TeleopLoop, TickRecord

    if args.duration_s is not None and not args.duration_s > 0:
        raise InvalidInputError(f"--duration-s must be a positive number of seconds, got {args.duration_s}")
    cfg = config_from_args(args)
    scene = args.scene or cfg.sim.scene
    synthetic = args.source == "synthetic"
    if synthetic:
        from camteleop.teleop.demo import demo_config

        cfg = demo_config(dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, scene=scene)))
        cfg = dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, realtime=True))
    else:
        camera = camera_config_for(args.source, cfg.camera)
        if camera.path is not None and camera.source in ("recorded", "realsense") and not Path(camera.path).exists():
            raise InvalidInputError(f"--source {args.source}: no such file or folder; use realsense, webcam, "
                                    "synthetic or the path of a recording")
        cfg = dataclasses.replace(cfg, camera=camera)
    # A bad calibration file fails here, before the simulation is built.
    preloaded = Calibration.load(args.calibration) if args.calibration else None

    display = has_display()
    if not display and (args.viewer or not args.no_window):
        log.info("no display (DISPLAY/WAYLAND_DISPLAY unset): running headless, no operator window or viewer")
    sim_cfg = dataclasses.replace(cfg.sim, scene=scene, viewer=args.viewer and display)
    stop = threading.Event()
    with SimRobot(sim_cfg) as robot:
        safety = SafetyLayer(robot, robot.scene, cfg.safety, planner_seed=0)
        autonomy = SimAutonomy(robot, cfg)
        operator = None
        source: FrameSource
        if synthetic:
            operator, source = _virtual_operator(cfg, robot, safety, autonomy)
        else:
            source = open_source(cfg.camera)

        def loop_for(opened: FrameSource) -> TeleopLoop:
            calibration = preloaded if preloaded is not None else calibration_for(cfg, opened)
            pipeline = pipeline_for(cfg, opened, calibration)
            return TeleopLoop(cfg, pipeline, SharedController(cfg.control), safety, autonomy)

        def on_tick(loop: TeleopLoop, record: TickRecord) -> None:
            if operator is not None and operator.done:
                log.info("the virtual operator finished its task")
                stop.set()

        window = _window(f"camteleop run: {args.source}") if display and not args.no_window else None
        stats = run_live(loop_for, source, robot, physics=robot.advance, duration_s=args.duration_s,
                         stop_event=stop, window=window, on_tick=on_tick)
        hand = robot.state().body_T_hand.translation
    summary = {"source": args.source, "robot": args.robot, "scene": scene, **stats.to_dict(),
               "final_hand_body_m": [round(float(v), 4) for v in hand]}
    if operator is not None:
        summary["operator_done"] = operator.done
    if args.json:
        sys.stdout.write(json.dumps(summary) + "\n")
    return 1 if stats.stop_reason.startswith("camera failed") else 0


def _window(title: str) -> OperatorWindow | None:
    """The operator window, or None (logged) when this OpenCV build or display cannot open one."""
    import cv2

    from camteleop.teleop.live import OperatorWindow

    try:
        return OperatorWindow(title)
    except cv2.error as exc:
        log.warning("cannot open the operator window (%s); running without it", exc)
        return None


def _virtual_operator(cfg: Config, robot: SimRobot, safety: SafetyLayer,
                      autonomy: SimAutonomy) -> tuple[VirtualOperator, SyntheticSource]:
    """The demo's virtual operator doing the short manual task, seen by the synthetic camera in real time."""
    from camteleop.cameras.synthetic import SyntheticSource
    from camteleop.teleop.tasks import manual_task
    from camteleop.virtual.operator import OperatorView, VirtualOperator

    objects = tuple(n for n in SYNTHETIC_OBJECTS if n in robot.object_names)
    phases = manual_task(robot.scene, objects, cfg.grasp)
    initial = robot.state()

    def view() -> OperatorView:
        # Runs on the camera thread: read the safety layer's last state, never the simulation being stepped.
        state = safety.robot_state or initial
        return OperatorView(state.body_T_hand, autonomy.routine.running)

    operator = VirtualOperator(phases, cfg.control, view, name="live/manual")
    return operator, SyntheticSource(cfg.camera, operator, seed=0)
