"""The camera-side pipeline: one RGB-D frame in, one :class:`OperatorObservation` out.

Per frame, each model runs once: MediaPipe Pose (wrist) and MediaPipe Hands (landmarks) run side by side in
two threads; then depth sampling, the camera -> marker transform, the wrist filter, the palm orientation and
the gesture classifier and debouncer. Anything missing (no depth, no hand, a lost track, a camera timeout)
becomes a flag and a None, never a made-up value.
"""

from __future__ import annotations

import logging
import math
import time
from concurrent.futures import Future, ThreadPoolExecutor
from types import TracebackType

import numpy as np

from camteleop.config import Config
from camteleop.errors import TrackingError
from camteleop.geometry import Pose
from camteleop.perception.body import BodyTracker, MediaPipePoseTracker, WristDetection
from camteleop.perception.depth import measure_wrist
from camteleop.perception.gestures import GeometricGestureClassifier, GestureClassifier, GestureDebouncer
from camteleop.perception.hands import HandTracker, MediaPipeHandTracker
from camteleop.perception.orientation import RollHolder, palm_orientation
from camteleop.perception.wrist_filter import WristFilter
from camteleop.types import (
    GestureEstimate,
    HandLandmarks,
    HandOrientation,
    ObservationFlags,
    OperatorObservation,
    RGBDFrame,
    WristMeasurement,
)

log = logging.getLogger(__name__)


#: The hand belongs to the tracked wrist when its wrist landmark is this close to it, share of the image width.
SAME_WRIST_WIDTH_SHARE = 0.05


def _tuple3(p: np.ndarray | None) -> tuple[float, float, float] | None:
    return None if p is None else (float(p[0]), float(p[1]), float(p[2]))


def _same_wrist(hand: HandLandmarks | None, detection: WristDetection) -> bool:
    """Whether ``hand`` is the hand at the detected wrist (its knuckles may then correct the wrist's depth)."""
    if hand is None or hand.image_size is None:
        return False
    u, v = hand.pixels()[0]
    du, dv = u - detection.uv_px[0], v - detection.uv_px[1]
    return bool(math.hypot(du, dv) <= SAME_WRIST_WIDTH_SHARE * hand.image_size[0])


class PerceptionPipeline:
    """Turns frames into operator observations.

    Args:
        cfg: The configuration (tracking and gesture sections are used).
        camera_T_marker: The calibration; None leaves ``p_wrist_marker`` empty (``flags.calibrated`` False).
        body: Wrist tracker; None to take the wrist from hand landmark 0 (``tracking.wrist_source: hand``).
        hands: Hand tracker; None to run without gestures and roll.
        classifier: Gesture classifier; default the geometric one.
    """

    def __init__(self, cfg: Config, camera_T_marker: Pose | None, body: BodyTracker | None,
                 hands: HandTracker | None, classifier: GestureClassifier | None = None) -> None:
        self.cfg = cfg
        self.body = body
        self.hands = hands
        self.classifier = classifier or GeometricGestureClassifier(cfg.gestures.min_confidence)
        self.debouncer = GestureDebouncer(cfg.gestures.stable_frames)
        self.wrist_filter = WristFilter.from_config(cfg.tracking)
        self.roll = RollHolder()
        self._frames_without_hand = 0
        self._warned_no_depth = False
        self.camera_T_marker = camera_T_marker
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="hands") if (
            cfg.tracking.concurrent and body is not None and hands is not None) else None

    @classmethod
    def with_mediapipe(cls, cfg: Config, camera_T_marker: Pose | None) -> PerceptionPipeline:
        """A pipeline with MediaPipe Pose and/or Hands as the configuration asks."""
        t = cfg.tracking
        body = MediaPipePoseTracker.from_config(t) if t.wrist_source == "pose" else None
        hands = None
        if t.run_hands or t.wrist_source == "hand":
            hands = MediaPipeHandTracker(handedness=t.side, min_score=t.hand_score_min, mirrored=t.mirrored,
                                         max_hands=t.max_hands)
        return cls(cfg, camera_T_marker, body, hands)

    @property
    def camera_T_marker(self) -> Pose | None:
        """The calibration in use."""
        return self._camera_T_marker

    @camera_T_marker.setter
    def camera_T_marker(self, value: Pose | None) -> None:
        self._camera_T_marker = value
        self._marker_T_camera = None if value is None else value.inverse()
        self.wrist_filter.reset()

    # -- per frame -------------------------------------------------------------------------------------------

    def process(self, frame: RGBDFrame) -> OperatorObservation:
        """Run every stage on one frame."""
        t_start = time.perf_counter()
        if frame.depth_m is None and not self._warned_no_depth:
            log.warning("this source delivers no depth: the wrist position (and so arm control) needs depth; "
                        "gestures and palm roll still work. Use an RGB-D camera (RealSense) for teleoperation")
            self._warned_no_depth = True
        stage_ms: dict[str, float] = {}
        detection, hand = self._run_trackers(frame, stage_ms)
        t = self.cfg.tracking

        t0 = time.perf_counter()
        wrist: WristMeasurement | None = None
        if t.wrist_source == "hand" and hand is not None and hand.image_size is not None:
            u, v = hand.pixels()[0]
            detection = WristDetection((float(u), float(v)), float(hand.score), t.side)
        if detection is not None:
            wrist = measure_wrist(frame, detection, t.depth_window_px, t.depth_min_m, t.depth_max_m,
                                  source=t.wrist_source, surface_offset_m=t.wrist_surface_offset_m,
                                  hand=hand if _same_wrist(hand, detection) else None)
        p_marker = None
        if wrist is not None and wrist.p_camera is not None and self._marker_T_camera is not None:
            p_marker = self._marker_T_camera.apply(np.asarray(wrist.p_camera))
        stage_ms["depth"] = (time.perf_counter() - t0) * 1e3

        t0 = time.perf_counter()
        filtered = self.wrist_filter.update(p_marker, frame.t_s) if self._marker_T_camera is not None else None
        p_wrist_marker = None if filtered is None else filtered.p_filtered
        p_wrist_camera: np.ndarray | None
        if p_wrist_marker is not None and self._camera_T_marker is not None:
            p_wrist_camera = self._camera_T_marker.apply(p_wrist_marker)
        else:
            p_wrist_camera = None if wrist is None or wrist.p_camera is None else np.asarray(wrist.p_camera)
        stage_ms["filter"] = (time.perf_counter() - t0) * 1e3

        t0 = time.perf_counter()
        orientation: HandOrientation | None = None
        if hand is not None:
            self._frames_without_hand = 0
            orientation = palm_orientation(hand, t.roll_min_sin, t.mirrored)
        else:
            self._frames_without_hand += 1
            if self._frames_without_hand >= t.lost_after_frames:
                self.roll.reset()  # a new hand must show a good roll before one is used again
        roll = self.roll.update(orientation)
        stage_ms["orientation"] = (time.perf_counter() - t0) * 1e3

        t0 = time.perf_counter()
        raw = self.classifier.classify(hand)
        stable = self.debouncer.update(raw)
        stage_ms["gesture"] = (time.perf_counter() - t0) * 1e3
        stage_ms["total"] = (time.perf_counter() - t_start) * 1e3

        flags = ObservationFlags(
            frame_ok=True,
            calibrated=self._marker_T_camera is not None,
            wrist_detected=detection is not None,
            depth_valid=wrist is not None and wrist.depth_m is not None,
            wrist_accepted=filtered is not None and filtered.accepted,
            track_lost=filtered is None or filtered.lost,
            hand_detected=hand is not None,
            roll_valid=orientation is not None and orientation.well_conditioned,
        )
        return OperatorObservation(
            t_s=frame.t_s, seq=frame.seq, p_wrist_camera=_tuple3(p_wrist_camera),
            p_wrist_marker=_tuple3(p_wrist_marker), roll_quat_xyzw=roll, orientation=orientation,
            gesture=stable.gesture, finger_count=stable.count, raw_gesture=raw, flags=flags, wrist=wrist,
            hand=hand, stage_ms=stage_ms)

    def no_frame(self, t_s: float, seq: int) -> OperatorObservation:
        """The observation for a frame that never came (camera timeout): everything empty, flags say why.

        The filter and the debouncer count it as a missing frame, so a long outage loses the track.
        """
        filtered = self.wrist_filter.update(None, t_s)
        stable = self.debouncer.update(GestureEstimate.none())
        return OperatorObservation(
            t_s=t_s, seq=seq, p_wrist_camera=None, p_wrist_marker=_tuple3(filtered.p_filtered),
            roll_quat_xyzw=self.roll.value, orientation=None, gesture=stable.gesture, finger_count=stable.count,
            raw_gesture=GestureEstimate.none(),
            flags=ObservationFlags(frame_ok=False, calibrated=self._marker_T_camera is not None,
                                   track_lost=filtered.lost))

    def _run_trackers(self, frame: RGBDFrame,
                      stage_ms: dict[str, float]) -> tuple[WristDetection | None, HandLandmarks | None]:
        hand_future: Future[tuple[HandLandmarks | None, float]] | None = None
        if self.hands is not None and self._pool is not None:
            hand_future = self._pool.submit(self._timed_hands, frame)
        detection = None
        if self.body is not None:
            t0 = time.perf_counter()
            try:
                detection = self.body.detect_frame(frame)
            except TrackingError as exc:
                log.warning("pose tracker failed on frame %d, treating it as no wrist: %s", frame.seq, exc)
            stage_ms["pose"] = (time.perf_counter() - t0) * 1e3
        hand = None
        if hand_future is not None:
            hand, stage_ms["hands"] = hand_future.result()
        elif self.hands is not None:
            hand, stage_ms["hands"] = self._timed_hands(frame)
        return detection, hand

    def _timed_hands(self, frame: RGBDFrame) -> tuple[HandLandmarks | None, float]:
        assert self.hands is not None
        t0 = time.perf_counter()
        try:
            hand = self.hands.detect_frame(frame)
        except TrackingError as exc:
            log.warning("hand tracker failed on frame %d, treating it as no hand: %s", frame.seq, exc)
            hand = None
        return hand, (time.perf_counter() - t0) * 1e3

    # -- lifecycle -------------------------------------------------------------------------------------------

    def close(self) -> None:
        """Stop the worker thread and release the trackers."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        for tracker in (self.body, self.hands):
            if tracker is not None:
                tracker.close()

    def __enter__(self) -> PerceptionPipeline:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
