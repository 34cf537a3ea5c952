"""The ``synthetic`` frame source: the virtual operator seen by a simulated RGB-D camera.

Registered as ``camera.source: synthetic``. It needs no camera and no data files, so the demo, the
benchmarks of the non-model stages and end-to-end tests run anywhere. Ground truth for every frame is kept
(:meth:`SyntheticSource.truth`) and read by the scripted trackers in :mod:`camteleop.virtual.trackers`.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from camteleop.cameras import register_source
from camteleop.cameras.base import EndOfStream, FrameSource
from camteleop.config import CameraConfig
from camteleop.errors import CameraError
from camteleop.geometry import FloatArray, rotation_from_rotvec
from camteleop.types import Gesture, Intrinsics, RGBDFrame
from camteleop.virtual.hand_model import gesture_landmarks_m
from camteleop.virtual.scene import SceneConfig, SceneRenderer
from camteleop.virtual.script import ScriptLike, demo_script

_TRUTH_KEPT = 256  # frames of ground truth kept for the trackers and evaluation


@dataclass(frozen=True, eq=False)
class FrameTruth:
    """What the virtual operator really did in one frame.

    Attributes:
        seq: Frame sequence number.
        t_s: Frame time, seconds.
        p_wrist_marker: Wrist, marker frame, metres.
        p_wrist_camera: Wrist, camera frame, metres.
        camera_R_hand: Hand frame (x: wrist to middle knuckle, z: out of the palm) in the camera frame.
        p_hand_camera: The 21 hand landmarks, camera frame, metres (None when the hand is hidden).
        gesture: The scripted gesture (``Gesture.NONE`` when the hand is hidden).
        roll_rad: Scripted forearm roll, radians.
        speed_mps: Wrist speed, metres per second.
    """

    seq: int
    t_s: float
    p_wrist_marker: FloatArray
    p_wrist_camera: FloatArray
    camera_R_hand: FloatArray
    p_hand_camera: FloatArray | None
    gesture: Gesture
    roll_rad: float
    speed_mps: float


class SyntheticSource(FrameSource):
    """Renders the virtual operator following a script.

    Args:
        cfg: Camera section (fps, realtime, loop, width/height are used).
        script: The operator's motion; default :func:`demo_script`.
        scene: Scene geometry and sensor model; default a D435-like camera at ``cfg.width`` x ``cfg.height``.
        seed: Seed of the depth noise.
    """

    def __init__(self, cfg: CameraConfig, script: ScriptLike | None = None, scene: SceneConfig | None = None,
                 seed: int = 0) -> None:
        super().__init__(cfg)
        self.script = script or demo_script()
        if scene is None:
            scale = cfg.width / 640.0
            k = Intrinsics(cfg.width, cfg.height, 615.0 * scale, 615.0 * scale, (cfg.width - 1) / 2.0,
                           (cfg.height - 1) / 2.0)
            scene = SceneConfig(intrinsics=k)
        self.scene = scene
        self.seed = seed
        self._renderer: SceneRenderer | None = None
        self._truth: OrderedDict[int, FrameTruth] = OrderedDict()
        self._t0_wall = 0.0
        self._loop_offset = 0

    @property
    def n_frames(self) -> int:
        """Frames in one pass of the script."""
        return int(np.floor(self.script.duration_s * self.cfg.fps)) + 1

    def _open(self) -> Intrinsics:
        if self._renderer is None:
            self._renderer = SceneRenderer(self.scene, seed=self.seed)
        self._truth.clear()
        self._t0_wall = time.monotonic()
        self._loop_offset = 0
        return self.scene.intrinsics

    def _close(self) -> None:
        self._truth.clear()

    def _read(self) -> RGBDFrame:
        assert self._renderer is not None
        index = self.seq - self._loop_offset
        if index >= self.n_frames:
            if not self.cfg.loop:
                raise EndOfStream(f"synthetic script {self.script.name!r} ended after {self.n_frames} frames")
            self._loop_offset = self.seq
            index = 0
        t_s = self.seq / self.cfg.fps
        if self.cfg.realtime:
            delay = self._t0_wall + t_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        truth = self._truth_at(self.seq, t_s, index / self.cfg.fps)
        color, depth = self._renderer.render(truth.p_wrist_camera, truth.p_hand_camera)
        self._truth[self.seq] = truth
        while len(self._truth) > _TRUTH_KEPT:
            self._truth.popitem(last=False)
        return RGBDFrame(color, depth, self.scene.intrinsics, t_s, self.seq)

    def truth(self, seq: int) -> FrameTruth:
        """Ground truth of a recently read frame.

        Raises:
            CameraError: The frame was not read, or is too old (only the last 256 are kept).
        """
        try:
            return self._truth[seq]
        except KeyError:
            raise CameraError(f"no ground truth kept for frame {seq}") from None

    def _truth_at(self, seq: int, t_s: float, t_script_s: float) -> FrameTruth:
        op = self.script.at(t_script_s)
        camera_T_marker = self.scene.camera_T_marker
        p_wrist_camera = camera_T_marker.apply(op.p_wrist_marker)
        assert self._renderer is not None
        forearm = p_wrist_camera - self._renderer.p_shoulder_camera
        x = forearm / np.linalg.norm(forearm)
        down = camera_T_marker.rotation @ np.array([0.0, -1.0, 0.0])
        if op.palm_phi_rad is not None and abs(x[2]) > 0.2:
            # Turn the palm so its normal's image-plane direction is phi (what the paper's roll measures).
            c, s = np.cos(op.palm_phi_rad), np.sin(op.palm_phi_rad)
            z = np.array([c, s, -(c * x[0] + s * x[1]) / x[2]])
            z /= np.linalg.norm(z)
        else:
            z0 = down - (down @ x) * x
            z0 /= np.linalg.norm(z0)
            z = rotation_from_rotvec(x * op.roll_rad) @ z0
        camera_R_hand = np.column_stack([x, np.cross(z, x), z])
        hand = None
        if op.gesture is not Gesture.NONE and op.gesture in (Gesture.OPEN_PALM, Gesture.FIST, Gesture.ONE,
                                                             Gesture.TWO):
            hand = p_wrist_camera + gesture_landmarks_m(op.gesture, "right") @ camera_R_hand.T
        return FrameTruth(seq, t_s, op.p_wrist_marker, p_wrist_camera, camera_R_hand, hand, op.gesture,
                          op.roll_rad, op.speed_mps)


register_source("synthetic", SyntheticSource)
