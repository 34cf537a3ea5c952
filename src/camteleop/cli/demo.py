"""``camteleop demo``: the paper's pick-and-place in simulation, driven by a virtual operator seen by a camera.

For each mode (manual, semi-autonomous) the virtual operator stands in front of a simulated RGB-D camera with
an ArUco board; the whole system runs as it would live (calibration, wrist and hand tracking, gestures,
shared control, the grasp routine, the safety layer) against the simulated Spot, on simulated time. Writes
``DIR/report.json``, ``DIR/report.html`` with its plots and, with ``--video``, ``DIR/demo_<mode>.mp4``.

``--robot spot --hostname H --port P [--ca-cert FILE]`` runs the same task live, on wall time, against a Spot (in
practice ``camteleop sim-spot``; credentials from ``BOSDYN_CLIENT_USERNAME``/``BOSDYN_CLIENT_PASSWORD`` or a
prompt); the report says which objects the robot's world object service has in the box; ``--video`` puts Spot's
hand camera beside the operator's view.

``--perception-only`` runs just the camera half on the scripted operator and scores it against the truth
(``report.json``, ``observations.jsonl``, ``wrist.png``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from camteleop.cli._common import add_config_args, config_from_args

if TYPE_CHECKING:
    from camteleop.config import Config

log = logging.getLogger(__name__)


def register(sub: Any) -> None:
    """Add the command's parser."""
    p = sub.add_parser("demo", help="run the simulated demo and write its report", description=__doc__)
    add_config_args(p)
    p.add_argument("--out", type=Path, default=Path("out/demo"), metavar="DIR", help="output folder")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor, tracker and detector noise")
    p.add_argument("--mode", choices=("manual", "semi", "both"), default="both", help="which mode(s) to run")
    p.add_argument("--scenario", default="paper", help="paper (two objects), short (one object) or cluttered")
    p.add_argument("--video", action="store_true",
                   help="also write an annotated video per mode (--robot spot: beside Spot's hand camera)")
    p.add_argument("--robot", choices=("sim", "spot"), default="sim",
                   help="sim: the in-process simulation on simulated time (default); spot: live against a Spot")
    p.add_argument("--hostname", help="Spot's address (--robot spot; default spot.hostname)")
    p.add_argument("--port", type=int, help="Spot's secure gRPC port (--robot spot; default spot.port)")
    p.add_argument("--ca-cert", metavar="FILE", help="CA certificate of the robot (--robot spot; default spot.ca_cert)")
    p.add_argument("--perception-only", action="store_true",
                   help="only the camera half, scored against the scripted truth")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the demo; returns 0 when every goal is met, 1 otherwise."""
    if args.perception_only:
        return _perception_only(args)
    from camteleop.teleop.demo import MODES, run_demo

    cfg = config_from_args(args)
    modes = MODES if args.mode == "both" else (args.mode,)
    if args.robot == "spot":
        return _on_spot(args, cfg, modes)
    report = run_demo(cfg, modes, args.scenario, args.seed, args.out, args.video)
    return _summarise(report, args.out)


def _on_spot(args: argparse.Namespace, cfg: Config, modes: tuple[str, ...]) -> int:
    """The demo live against Spot; a robot that cannot be reached or started is one line and exit status 2."""
    import dataclasses

    from camteleop.robots.spot import SpotError
    from camteleop.teleop.spot_demo import run_spot_demo

    spot = cfg.spot
    spot = dataclasses.replace(spot, hostname=args.hostname or spot.hostname,
                               port=args.port if args.port is not None else spot.port,
                               ca_cert=args.ca_cert or spot.ca_cert)
    cfg = dataclasses.replace(cfg, spot=spot)
    try:
        report = run_spot_demo(cfg, modes, args.scenario, args.seed, args.out, args.video)
    except SpotError as exc:
        log.error("demo --robot spot: %s", exc)
        return 2
    return _summarise(report, args.out)


def _summarise(report: dict[str, Any], out: Path) -> int:
    for mode, summary in report["modes"].items():
        log.info("%s: %d/%d objects placed in %.1f s; end-effector error mean %s m; latency p50 %s ms", mode,
                 summary["objects_placed"], summary["objects_total"], summary["duration_s"],
                 summary["ee_error_m"]["mean"], summary["latency_ms"]["p50"])
    log.info("report: %s", out / "report.html")
    failed = [name for name, ok in report["goals"].items() if not ok]
    if failed:
        log.error("demo goals not met: %s", ", ".join(failed))
        return 1
    return 0


def _perception_only(args: argparse.Namespace) -> int:
    from camteleop.cameras.synthetic import SyntheticSource
    from camteleop.perception.pipeline import PerceptionPipeline
    from camteleop.perception.session import calibration_for, observe
    from camteleop.telemetry.evaluation import PerceptionScore
    from camteleop.telemetry.overlay import VideoWriter, draw_overlay
    from camteleop.telemetry.records import observation_record
    from camteleop.virtual.trackers import ScriptedBodyTracker, ScriptedHandTracker

    cfg = config_from_args(args, "camera.source=synthetic", "camera.realtime=false")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    source = SyntheticSource(cfg.camera, seed=args.seed)
    score = PerceptionScore()
    video = VideoWriter(out / "demo.mp4", cfg.camera.fps) if args.video else None
    with source, (out / "observations.jsonl").open("w") as lines:
        calibration = calibration_for(cfg, source)
        score.calibration(calibration.camera_T_marker, source.scene.camera_T_marker)
        body = ScriptedBodyTracker(source, seed=args.seed + 1)
        hands = ScriptedHandTracker(source, seed=args.seed + 2)
        with PerceptionPipeline(cfg, calibration.camera_T_marker, body, hands) as pipeline, tqdm(
                total=source.n_frames, unit="frame", desc="demo", file=sys.stderr, disable=None) as bar:
            for frame, obs in observe(source, pipeline):
                if frame is None:
                    continue
                score.add(obs, source.truth(frame.seq))
                lines.write(json.dumps(observation_record(obs)) + "\n")
                if video is not None:
                    video.write(draw_overlay(frame.color, obs, frame.intrinsics, calibration.camera_T_marker,
                                             cfg.marker.size_m))
                bar.update()
    if video is not None:
        video.close()
    report = score.report()
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    score.plot(out / "wrist.png")
    log.info("wrist error mean %.3f m (p95 %.3f m), gesture accuracy %.1f%%, report in %s",
             report["wrist_error_m"]["mean"], report["wrist_error_m"]["p95"],
             100 * report["gesture_accuracy"], out / "report.json")
    failed = [name for name, ok in report["goals"].items() if not ok]
    if failed:
        log.error("demo goals not met: %s", ", ".join(failed))
        return 1
    return 0
