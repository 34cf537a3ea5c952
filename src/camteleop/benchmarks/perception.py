"""``camteleop bench perception``: per-stage latency and frame rate of the camera-side pipeline at 640x480.

The model stages run real MediaPipe on a sequence made from a real photo of a person with a raised hand
(one of ../shared/data/hands/photos when present, else scikit-image's astronaut), shifted a few pixels per
frame so the trackers track rather than see a still image. The non-model stages (depth, filter, orientation,
gestures) are timed on the virtual operator, where every frame has a wrist and a hand.
"""

from __future__ import annotations

import dataclasses
import logging
import platform
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from camteleop.config import CameraConfig, Config, load_config
from camteleop.errors import InvalidInputError
from camteleop.perception.pipeline import PerceptionPipeline
from camteleop.types import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

NON_MODEL_STAGES = ("depth", "filter", "orientation", "gesture")
DEFAULT_PHOTO = "four_116292ef.jpg"  # the right hand raised, as tracking.side expects


def _photo(shared_photos: Path | None) -> tuple[np.ndarray, str]:
    if shared_photos is not None and (shared_photos / DEFAULT_PHOTO).is_file():
        bgr = cv2.imread(str(shared_photos / DEFAULT_PHOTO))
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), str(shared_photos / DEFAULT_PHOTO)
    import skimage.data

    return skimage.data.astronaut(), "skimage.data.astronaut"  # type: ignore[no-untyped-call]


def photo_sequence(image_rgb: np.ndarray, n_frames: int, width: int = 640, height: int = 480) -> list[RGBDFrame]:
    """Frames of ``width`` x ``height`` made from one photo: letterboxed, drifting a few pixels per frame."""
    if n_frames < 1:
        raise InvalidInputError(f"n_frames must be >= 1, got {n_frames}")
    scale = min(width / image_rgb.shape[1], height / image_rgb.shape[0]) * 0.95
    small = cv2.resize(image_rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    k = Intrinsics(width, height, 615.0, 615.0, (width - 1) / 2, (height - 1) / 2)
    depth = np.full((height, width), 1.5, np.float32)
    frames = []
    for i in range(n_frames):
        canvas = np.full((height, width, 3), 90, np.uint8)
        dx = round(8 * np.sin(i / 9.0)) + (width - small.shape[1]) // 2
        dy = round(5 * np.cos(i / 13.0)) + (height - small.shape[0]) // 2
        x0, y0 = max(dx, 0), max(dy, 0)
        x1, y1 = min(dx + small.shape[1], width), min(dy + small.shape[0], height)
        canvas[y0:y1, x0:x1] = small[y0 - dy:y1 - dy, x0 - dx:x1 - dx]
        frames.append(RGBDFrame(canvas, depth, k, i / 30.0, i))
    return frames


def _stats(values: list[float]) -> dict[str, float]:
    arr = np.asarray(values, dtype=np.float64)
    return {"p50": round(float(np.percentile(arr, 50)), 3), "p99": round(float(np.percentile(arr, 99)), 3),
            "mean": round(float(arr.mean()), 3)}


def _time_pipeline(pipeline: PerceptionPipeline, frames: list[RGBDFrame], warmup: int) -> dict[str, Any]:
    for frame in frames[:warmup]:
        pipeline.process(frame)
    per_stage: dict[str, list[float]] = {}
    non_model: list[float] = []
    detected = {"wrist": 0, "hand": 0}
    t0 = time.perf_counter()
    for frame in frames[warmup:]:
        obs = pipeline.process(frame)
        for name, ms in obs.stage_ms.items():
            per_stage.setdefault(name, []).append(ms)
        non_model.append(sum(obs.stage_ms.get(s, 0.0) for s in NON_MODEL_STAGES))
        detected["wrist"] += obs.flags.wrist_detected
        detected["hand"] += obs.flags.hand_detected
    wall_s = time.perf_counter() - t0
    n = len(frames) - warmup
    return {"frames": n, "fps": round(n / wall_s, 2), "stage_ms": {k: _stats(v) for k, v in per_stage.items()},
            "non_model_ms": _stats(non_model), "detected_fraction": {k: round(v / n, 3) for k, v in detected.items()}}


def _mediapipe_case(cfg: Config, frames: list[RGBDFrame], warmup: int, **tracking: Any) -> dict[str, Any]:
    cfg = dataclasses.replace(cfg, tracking=dataclasses.replace(cfg.tracking, **tracking))
    with PerceptionPipeline.with_mediapipe(cfg, None) as pipeline:
        return _time_pipeline(pipeline, frames, warmup)


def _virtual_case(cfg: Config, n_frames: int, warmup: int) -> dict[str, Any]:
    from camteleop.cameras.synthetic import SyntheticSource
    from camteleop.perception.session import calibration_for, pipeline_for

    source = SyntheticSource(CameraConfig(source="synthetic", realtime=False, loop=True))
    with source:
        calibration = calibration_for(cfg, source)
        frames = [source.read() for _ in range(n_frames)]
        with pipeline_for(cfg, source, calibration) as pipeline:
            return _time_pipeline(pipeline, frames, warmup)


def run(n_frames: int = 150, warmup: int = 10, shared_photos: Path | None = None) -> dict[str, Any]:
    """Run every case and return the figures.

    Args:
        n_frames: Timed frames per case (plus ``warmup``).
        warmup: Untimed frames first (model initialisation, tracker lock-on).
        shared_photos: Folder of the project's real hand photos, if present.
    """
    cfg = load_config()
    image, image_name = _photo(shared_photos)
    frames = photo_sequence(image, n_frames + warmup)
    results: dict[str, Any] = {
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": _cores(), "python":
                    platform.python_version()},
        "input": {"width": 640, "height": 480, "photo": image_name},
        "pose_hands_concurrent": _mediapipe_case(cfg, frames, warmup, concurrent=True),
        "pose_hands_sequential": _mediapipe_case(cfg, frames, warmup, concurrent=False),
        "hands_only": _mediapipe_case(cfg, frames, warmup, wrist_source="hand"),
        "pose_only": _mediapipe_case(cfg, frames, warmup, run_hands=False),
        "virtual_operator": _virtual_case(cfg, n_frames + warmup, warmup),
    }
    results["goals"] = {
        "non_model_p99_below_1ms": results["virtual_operator"]["non_model_ms"]["p99"] < 1.0,
        "pose_hands_at_least_25fps": results["pose_hands_concurrent"]["fps"] >= 25.0,
        "hands_only_at_least_50fps": results["hands_only"]["fps"] >= 50.0,
    }
    return results


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
