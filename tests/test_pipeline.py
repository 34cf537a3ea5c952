"""The whole camera-side pipeline: virtual operator end to end, real MediaPipe on real photos, bad input."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from camteleop.cameras.base import FrameSource
from camteleop.cameras.synthetic import SyntheticSource
from camteleop.config import CameraConfig, Config, load_config
from camteleop.errors import CameraTimeoutError
from camteleop.geometry import Pose
from camteleop.perception.pipeline import PerceptionPipeline
from camteleop.perception.session import calibration_for, observe, pipeline_for
from camteleop.types import Gesture, Intrinsics, RGBDFrame
from camteleop.virtual.script import Keyframe, OperatorScript
from camteleop.virtual.trackers import ScriptedBodyTracker, ScriptedHandTracker, TrackerNoise

QUIET = TrackerNoise(pixel_sigma_px=0.5, dropout_prob=0.0, outlier_prob=0.0)


def _virtual_run(cfg: Config, script: OperatorScript | None = None, noise: TrackerNoise = QUIET,
                 calibrated: bool = True) -> tuple[SyntheticSource, list]:
    source = SyntheticSource(dataclasses.replace(cfg.camera, source="synthetic", realtime=False), script)
    out = []
    with source:
        calib = calibration_for(cfg, source) if calibrated else None
        body = ScriptedBodyTracker(source, noise) if cfg.tracking.wrist_source == "pose" else None
        pipeline = PerceptionPipeline(cfg, None if calib is None else calib.camera_T_marker, body,
                                      ScriptedHandTracker(source, noise))
        with pipeline:
            for frame, obs in observe(source, pipeline):
                assert frame is not None
                out.append((source.truth(frame.seq), obs))
    return source, out


def test_virtual_operator_is_recovered_end_to_end() -> None:
    _, run = _virtual_run(load_config())
    errors = [np.linalg.norm(np.array(o.p_wrist_marker) - t.p_wrist_marker) for t, o in run
              if o.p_wrist_marker is not None]
    assert len(errors) > 0.95 * len(run)
    assert np.mean(errors) < 0.02
    # Debounced gestures follow the script once stable (allow the debouncer's lag after each change).
    agree = [o.gesture is t.gesture for t, o in run]
    assert np.mean(agree) > 0.9
    assert all(o.flags.calibrated for _, o in run)
    # When the hand is hidden, the gesture goes to NONE, never to a command gesture.
    hidden = [o for t, o in run if t.gesture is Gesture.NONE]
    assert hidden and all(o.raw_gesture.gesture is Gesture.NONE for o in hidden)
    assert {o.gesture for o in hidden} <= {Gesture.NONE, Gesture.OPEN_PALM}  # OPEN_PALM only while debouncing out
    assert all(o.finger_count == 0 for o in hidden[-3:])


def test_hand_landmark_wrist_source() -> None:
    cfg = load_config(overrides=["tracking.wrist_source=hand"])
    _, run = _virtual_run(cfg)
    with_hand = [(t, o) for t, o in run if t.p_hand_camera is not None]
    errors = [np.linalg.norm(np.array(o.p_wrist_marker) - t.p_wrist_marker) for t, o in with_hand[5:]
              if o.p_wrist_marker is not None]
    assert np.mean(errors) < 0.03
    assert all(o.wrist is None or o.wrist.source == "hand" for _, o in run)


def test_uncalibrated_pipeline_gives_no_marker_frame_points() -> None:
    script = OperatorScript("s", (Keyframe(0.0, (0.4, 0.3, 0.1)), Keyframe(0.5, (0.4, 0.3, 0.1))))
    _, run = _virtual_run(load_config(), script, calibrated=False)
    assert all(o.p_wrist_marker is None and not o.flags.calibrated for _, o in run)
    assert all(o.p_wrist_camera is not None for _, o in run)


def test_jumps_are_rejected_and_a_long_loss_drops_the_track() -> None:
    # Outliers on every 7th frame are rejected by the jump gate; the filtered path stays smooth.
    noise = TrackerNoise(pixel_sigma_px=0.5, dropout_prob=0.0, outlier_prob=0.15, outlier_px=120.0)
    _, run = _virtual_run(load_config(), noise=noise)
    rejected = [o for _, o in run if o.flags.wrist_detected and not o.flags.wrist_accepted]
    assert rejected
    errors = [np.linalg.norm(np.array(o.p_wrist_marker) - t.p_wrist_marker) for t, o in run
              if o.p_wrist_marker is not None]
    assert max(errors) < 0.08


class _StallingSource(FrameSource):
    """A source whose camera stalls for a stretch of reads (a fake camera, for the pipeline's timeout path)."""

    def __init__(self, inner: SyntheticSource, stall: range) -> None:
        super().__init__(inner.cfg)
        self.inner = inner
        self.stall = stall
        self.reads = 0

    def _open(self) -> Intrinsics:
        self.inner.open()
        return self.inner.intrinsics

    def _read(self) -> RGBDFrame:
        self.reads += 1
        if self.reads - 1 in self.stall:
            raise CameraTimeoutError(f"no frame within {self.cfg.timeout_s} s")
        return self.inner.read()

    def _close(self) -> None:
        self.inner.close()


def test_camera_timeouts_become_no_observation_and_lose_the_track(caplog: pytest.LogCaptureFixture) -> None:
    cfg = load_config()
    inner = SyntheticSource(CameraConfig(source="synthetic", realtime=False))
    source = _StallingSource(inner, range(40, 50))
    with source:
        calib = calibration_for(cfg, inner)
        pipeline = PerceptionPipeline(cfg, calib.camera_T_marker, ScriptedBodyTracker(inner, QUIET),
                                      ScriptedHandTracker(inner, QUIET))
        results = list(observe(source, pipeline, max_frames=80))
        pipeline.close()
    missing = [obs for frame, obs in results if frame is None]
    assert len(missing) == 10
    assert all(not o.flags.frame_ok for o in missing)
    # Held for the first frames of the outage, then lost (lost_after_frames = 5) and empty.
    assert missing[0].p_wrist_marker is not None
    assert missing[-1].p_wrist_marker is None and missing[-1].flags.track_lost
    assert missing[-1].gesture is Gesture.NONE
    after = [obs for frame, obs in results[50:] if frame is not None]
    assert after[-1].p_wrist_marker is not None  # re-acquired
    assert "holding (no observation)" in caplog.text


def test_color_only_frames_say_that_depth_is_needed(caplog: pytest.LogCaptureFixture) -> None:
    cfg = load_config()
    with SyntheticSource(CameraConfig(source="synthetic", realtime=False)) as source:
        calib = calibration_for(cfg, source)
        pipeline = PerceptionPipeline(cfg, calib.camera_T_marker, ScriptedBodyTracker(source, QUIET),
                                      ScriptedHandTracker(source, QUIET))
        for _ in range(10):
            f = source.read()
            obs = pipeline.process(RGBDFrame(f.color, None, f.intrinsics, f.t_s, f.seq))
            assert obs.flags.wrist_detected and not obs.flags.depth_valid
            assert obs.p_wrist_marker is None and obs.p_wrist_camera is None
        assert obs.flags.hand_detected and obs.gesture is not Gesture.NONE  # gestures work without depth
        pipeline.close()
    assert "needs depth" in caplog.text


def test_nan_and_zero_depth_never_become_a_wrist() -> None:
    cfg = load_config()
    with SyntheticSource(CameraConfig(source="synthetic", realtime=False)) as source:
        calib = calibration_for(cfg, source)
        pipeline = PerceptionPipeline(cfg, calib.camera_T_marker, ScriptedBodyTracker(source, QUIET), None)
        for i in range(10):
            f = source.read()
            bad = np.full(f.depth_m.shape, np.nan if i % 2 else 0.0, np.float32)
            obs = pipeline.process(RGBDFrame(f.color, bad, f.intrinsics, f.t_s, f.seq))
            assert obs.wrist is not None and obs.wrist.depth_m is None
            assert not obs.flags.depth_valid
        assert obs.p_wrist_marker is None and obs.flags.track_lost
        pipeline.close()


def _photo_frame(path: Path) -> RGBDFrame:
    rgb = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    h, w = rgb.shape[:2]
    k = Intrinsics(w, h, 0.9 * w, 0.9 * w, w / 2, h / 2)
    return RGBDFrame(rgb, np.full((h, w), 1.8, np.float32), k, 0.0, 0)


def test_real_mediapipe_pipeline_on_real_photos(hand_photos: Path) -> None:
    # Right-hand photos (tracking.side defaults to right): both models run once, the wrist and the hand agree.
    cfg = load_config()
    camera_T_marker = Pose(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.3, 2.0]))
    rows = {r["file"]: r for r in csv.DictReader((hand_photos / "labels.csv").open())}
    checked = 0
    for name in ("four_116292ef.jpg", "one_0a0ef3d2.jpg", "rock_026fd791.jpg"):
        frame = _photo_frame(hand_photos / name)
        with PerceptionPipeline.with_mediapipe(cfg, camera_T_marker) as pipeline:
            obs = pipeline.process(frame)
        assert obs.flags.wrist_detected and obs.flags.hand_detected, name
        assert obs.wrist is not None and obs.hand is not None
        hand_wrist_px = obs.hand.pixels()[0]
        assert np.linalg.norm(np.array(obs.wrist.uv_px) - hand_wrist_px) < 0.15 * frame.intrinsics.width
        assert obs.wrist.depth_m == pytest.approx(1.8)
        assert obs.p_wrist_marker is not None
        expected = tuple(bool(int(rows[name][d])) for d in ("thumb", "index", "middle", "ring", "pinky"))
        assert obs.raw_gesture.digits == expected, name
        assert set(obs.stage_ms) >= {"pose", "hands", "depth", "filter", "orientation", "gesture", "total"}
        checked += 1
    assert checked == 3


def test_pipeline_for_picks_the_trackers() -> None:
    cfg = load_config()
    with SyntheticSource(CameraConfig(source="synthetic", realtime=False)) as source, \
            pipeline_for(cfg, source, None) as pipeline:
        assert isinstance(pipeline.body, ScriptedBodyTracker)
        assert isinstance(pipeline.hands, ScriptedHandTracker)
