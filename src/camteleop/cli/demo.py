"""``camteleop demo``: the virtual operator through the whole perception pipeline, scored against the truth.

The operator is scripted and seen by a simulated RGB-D camera.

Until the simulated robot lands this is the perception half of the demo: it calibrates on the rendered
ArUco marker, tracks the scripted wrist and hand, and writes ``report.json``, ``observations.jsonl``,
``wrist.png`` (estimate vs truth per axis) and, with ``--video``, an annotated video.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

from tqdm import tqdm

from camteleop.cli._common import add_config_args, config_from_args

log = logging.getLogger(__name__)


def register(sub: Any) -> None:
    """Add the command's parser."""
    p = sub.add_parser("demo", help="run the simulated demo and write its report", description=__doc__)
    add_config_args(p)
    p.add_argument("--out", type=Path, default=Path("out/demo"), metavar="DIR", help="output folder")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor and tracker noise")
    p.add_argument("--video", action="store_true", help="also write an annotated video (demo.mp4)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the demo; returns 0 when every goal is met, 1 otherwise."""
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
