"""`camteleop record`: save frames from any configured source as a folder recording (RecordedSource format)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
from typing import Any

from camteleop.cameras import EndOfStream, RecordingWriter, open_source
from camteleop.cli._common import add_config_args, config_from_args
from camteleop.errors import ConfigError

log = logging.getLogger(__name__)


def register(sub: Any) -> None:
    """Add the command's parser."""
    parser = sub.add_parser("record", help="record frames from a camera or file into a recording folder",
                            description=__doc__)
    add_config_args(parser)
    parser.add_argument("--source", help="frame source (shortcut for camera.source), e.g. realsense, webcam")
    parser.add_argument("--path", help="recording/video file to read (shortcut for camera.path)")
    parser.add_argument("--out", required=True, metavar="DIR", help="recording folder to create")
    parser.add_argument("--frames", type=int, default=300, metavar="N",
                        help="frames to record (default 300; fewer if the source ends first)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Record ``args.frames`` frames from the configured source into ``args.out``; returns 0 on success."""
    if args.frames < 1:
        raise ConfigError(f"--frames must be at least 1, got {args.frames}")
    cfg = config_from_args(args)
    camera = cfg.camera
    shortcuts = {k: v for k, v in (("source", args.source), ("path", args.path)) if v is not None}
    if shortcuts:
        try:
            camera = dataclasses.replace(camera, **shortcuts)  # re-validated by the section's __post_init__
        except ConfigError as exc:
            raise ConfigError(f"camera.{exc}") from None
    with open_source(camera) as source, RecordingWriter(args.out, source.intrinsics) as writer:
        try:
            for _ in range(args.frames):
                writer.write(source.read())
        except EndOfStream:
            log.info("the source ended after %d frames", writer.frames_written)
    log.info("recorded %d frames from %s to %s", writer.frames_written, camera.source, args.out)
    return 0
