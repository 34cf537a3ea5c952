"""Wiring for a perception run.

Pick the source, calibrate (or load the calibration), build the pipeline, and iterate observations with
camera timeouts turned into 'no observation'.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from camteleop.cameras import FrameSource
from camteleop.cameras.base import EndOfStream
from camteleop.config import CameraConfig, Config
from camteleop.errors import CameraTimeoutError
from camteleop.perception.calibration import ArucoCalibrator, Calibration
from camteleop.perception.pipeline import PerceptionPipeline
from camteleop.types import OperatorObservation, RGBDFrame

log = logging.getLogger(__name__)

_REALSENSE_FILES = (".bag", ".db3")


def camera_config_for(spec: str, camera: CameraConfig) -> CameraConfig:
    """The camera section for a CLI source spec: a source name, or a path to a recording.

    Args:
        spec: "synthetic", "realsense", "webcam", "recorded", or a path (folder or video -> recorded;
            .bag/.db3 -> RealSense playback).
        camera: The configured camera section, used for everything the spec does not set.
    """
    if spec in ("synthetic", "realsense", "webcam", "recorded"):
        return replace(camera, source=spec)
    kind = "realsense" if Path(spec).suffix.lower() in _REALSENSE_FILES else "recorded"
    return replace(camera, source=kind, path=spec)


def calibration_for(cfg: Config, source: FrameSource) -> Calibration:
    """Load ``marker.calibration_file`` if set, else calibrate on ``marker.frames`` frames of the source."""
    if cfg.marker.calibration_file:
        calib = Calibration.load(cfg.marker.calibration_file)
        log.info("calibration loaded from %s", cfg.marker.calibration_file)
        return calib
    calib = ArucoCalibrator(cfg.marker, source.intrinsics).calibrate_from_source(source)
    log.info("calibrated on %d frame(s): reprojection error %.2f px, camera-marker distance %.3f m",
             calib.frames_used, calib.reprojection_error_px, float(sum(calib.camera_T_marker.translation ** 2)) ** 0.5)
    return calib


def pipeline_for(cfg: Config, source: FrameSource, calibration: Calibration | None) -> PerceptionPipeline:
    """MediaPipe trackers for real images; the scripted trackers for the virtual operator's source."""
    camera_T_marker = None if calibration is None else calibration.camera_T_marker
    from camteleop.cameras.synthetic import SyntheticSource

    if isinstance(source, SyntheticSource):
        from camteleop.virtual.trackers import ScriptedBodyTracker, ScriptedHandTracker

        body = ScriptedBodyTracker(source) if cfg.tracking.wrist_source == "pose" else None
        return PerceptionPipeline(cfg, camera_T_marker, body, ScriptedHandTracker(source))
    return PerceptionPipeline.with_mediapipe(cfg, camera_T_marker)


def observe(source: FrameSource, pipeline: PerceptionPipeline, max_frames: int | None = None
            ) -> Iterator[tuple[RGBDFrame | None, OperatorObservation]]:
    """Yield (frame, observation) until the source ends; a camera timeout yields (None, no-frame observation).

    Args:
        source: An open frame source.
        pipeline: The pipeline to run.
        max_frames: Stop after this many observations (None: until the end of the stream).
    """
    n = 0
    last_t_s, last_seq = 0.0, -1
    t0_wall = time.monotonic()
    while max_frames is None or n < max_frames:
        try:
            frame = source.read()
        except EndOfStream:
            return
        except CameraTimeoutError as exc:
            log.warning("%s; holding (no observation) and retrying", exc)
            last_t_s = max(last_t_s, time.monotonic() - t0_wall)
            yield None, pipeline.no_frame(last_t_s, last_seq)
            n += 1
            continue
        last_t_s, last_seq = frame.t_s, frame.seq
        yield frame, pipeline.process(frame)
        n += 1

