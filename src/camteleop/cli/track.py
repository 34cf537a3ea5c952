"""``camteleop track SOURCE``: calibration + tracking + gestures on a frame source, one JSON line per frame."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from typing import Any

from tqdm import tqdm

from camteleop.cameras import open_source
from camteleop.cli._common import add_config_args, config_from_args
from camteleop.perception.session import calibration_for, camera_config_for, observe, pipeline_for
from camteleop.telemetry.overlay import VideoWriter, draw_overlay
from camteleop.telemetry.records import observation_record

log = logging.getLogger(__name__)


def register(sub: Any) -> None:
    """Add the command's parser."""
    p = sub.add_parser("track", help="run the perception pipeline on a camera or recording",
                       description=__doc__)
    p.add_argument("source", metavar="SOURCE",
                   help="synthetic | realsense | webcam | PATH (recording folder, video, .bag/.db3)")
    add_config_args(p)
    p.add_argument("--calibration", metavar="FILE", help="use this calibration instead of calibrating at start")
    p.add_argument("--json", action="store_true", help="print one JSON object per frame on stdout")
    p.add_argument("--video", metavar="OUT.mp4", help="write the annotated frames to a video")
    p.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Track and print; returns 0."""
    cfg = config_from_args(args)
    if args.calibration:
        cfg = dataclasses.replace(cfg, marker=dataclasses.replace(cfg.marker, calibration_file=args.calibration))
    camera = camera_config_for(args.source, cfg.camera)
    with open_source(camera) as source:
        calibration = calibration_for(cfg, source)
        total = getattr(source, "n_frames", None)
        video = VideoWriter(args.video, camera.fps) if args.video else None
        n = 0
        with pipeline_for(cfg, source, calibration) as pipeline, tqdm(
                total=args.max_frames or total, unit="frame", disable=None, file=sys.stderr) as bar:
            for frame, obs in observe(source, pipeline, args.max_frames):
                if args.json:
                    sys.stdout.write(json.dumps(observation_record(obs)) + "\n")
                if video is not None and frame is not None:
                    video.write(draw_overlay(frame.color, obs, frame.intrinsics, calibration.camera_T_marker,
                                             cfg.marker.size_m))
                n += 1
                bar.update()
        if video is not None:
            video.close()
    log.info("tracked %d frames", n)
    return 0
