"""Intel RealSense color + depth, live from a camera or from a RealSense recording file (.db3, legacy .bag).

Live: ``cfg.width`` x ``cfg.height`` at ``cfg.fps`` (640x480 @ 30 Hz by default), color RGB8 and depth Z16,
depth aligned to color with ``rs.align``; the intrinsics are the color stream's, the depth unit the depth
sensor's. Playback (``cfg.path`` set): the streams as recorded, aligned the same way; ``cfg.realtime=False``
delivers every frame as fast as it is read, ``cfg.loop`` repeats the file. pyrealsense2 is imported on open.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from camteleop.cameras.base import EndOfStream, FrameSource
from camteleop.config import CameraConfig
from camteleop.errors import CameraError, CameraTimeoutError, DependencyError
from camteleop.types import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

_POLL_S = 0.1  # wait for frames in slices this long so the end of a recording is noticed quickly


def import_pyrealsense2() -> Any:
    """Import pyrealsense2, or raise a DependencyError that says what to install.

    Raises:
        DependencyError: pyrealsense2 is not installed, or the system libusb it needs is missing.
    """
    try:
        import pyrealsense2
    except ImportError as exc:
        hint = "install it with: pip install 'camteleop[realsense]'"
        if "libusb" in str(exc):
            hint = ("the system library libusb-1.0 is missing: install the apt package libusb-1.0-0 "
                    "(sudo apt-get install libusb-1.0-0); pyrealsense2 itself comes with "
                    "pip install 'camteleop[realsense]'")
        raise DependencyError(f"pyrealsense2 cannot be imported ({exc}); {hint}") from exc
    return pyrealsense2


def _intrinsics_from_rs(rs: Any, intr: Any) -> Intrinsics:
    """Convert ``rs.intrinsics`` of the color stream; Brown-Conrady coefficients map to OpenCV's order."""
    coeffs = tuple(float(c) for c in intr.coeffs)
    brown = (rs.distortion.none, rs.distortion.brown_conrady, rs.distortion.modified_brown_conrady,
             rs.distortion.inverse_brown_conrady)
    if intr.model not in brown and any(coeffs):
        log.warning("RealSense color distortion model %s has no OpenCV equivalent; ignoring it", intr.model)
        coeffs = (0.0,) * 5
    return Intrinsics(int(intr.width), int(intr.height), float(intr.fx), float(intr.fy), float(intr.ppx),
                      float(intr.ppy), coeffs[:5])


class RealSenseSource(FrameSource):
    """A RealSense camera (``cfg.serial`` or the first one) or a RealSense recording (``cfg.path``).

    Args:
        cfg: The camera section of the configuration.
    """

    def __init__(self, cfg: CameraConfig) -> None:
        super().__init__(cfg)
        self._rs: Any = None
        self._pipe: Any = None
        self._device: Any = None
        self._playback: Any = None
        self._align: Any = None
        self._depth_scale_m: float | None = None
        self._color_format: Any = None
        self._fps = float(cfg.fps)
        self._carry: Any = None  # a frameset read ahead while looking for a late depth frame
        self._last_color_number: int | None = None
        self._t_offset_s = 0.0
        self._last_raw_t_s: float | None = None

    @property
    def name(self) -> str:
        """The camera or file, for messages."""
        if self.cfg.path:
            return f"RealSense recording {self.cfg.path}"
        return f"RealSense camera {self.cfg.serial}" if self.cfg.serial else "RealSense camera"

    @property
    def device(self) -> Any:
        """The open ``pyrealsense2.device`` (for sensor options, or ``as_playback()``); None when closed."""
        return self._device

    @property
    def depth_scale_m(self) -> float | None:
        """Metres per raw depth unit (from the depth sensor); None without a depth stream or when closed."""
        return self._depth_scale_m

    def _open(self) -> Intrinsics:
        self._rs = import_pyrealsense2()
        try:
            return self._start()
        except BaseException:
            self._close()
            raise

    def _start(self) -> Intrinsics:
        rs = self._rs
        ctx = rs.context()
        self._pipe = rs.pipeline(ctx)
        config = rs.config()
        if self.cfg.path:
            path = Path(self.cfg.path).expanduser()
            if not path.is_file():
                raise CameraError(f"RealSense recording not found: {path} (camera.path: a .db3 or .bag file)")
            config.enable_device_from_file(str(path), repeat_playback=self.cfg.loop)
            try:
                resolved = config.resolve(rs.pipeline_wrapper(self._pipe))
                if not self.cfg.realtime:  # before frames start to flow, or the first ones may be dropped
                    resolved.get_device().as_playback().set_real_time(False)
            except RuntimeError as exc:
                raise CameraError(f"cannot play {path} as a RealSense recording: {exc}") from None
        else:
            self._select_camera(ctx, config)
            config.enable_stream(rs.stream.color, self.cfg.width, self.cfg.height, rs.format.rgb8, self.cfg.fps)
            config.enable_stream(rs.stream.depth, self.cfg.width, self.cfg.height, rs.format.z16, self.cfg.fps)
        try:
            profile = self._pipe.start(config)
        except RuntimeError as exc:
            if self.cfg.path:
                raise CameraError(f"cannot play {self.name}: {exc}") from None
            raise CameraError(f"cannot start {self.name} at {self.cfg.width}x{self.cfg.height} @ {self.cfg.fps} Hz: "
                              f"{exc}. Check camera.width/height/fps against the camera's modes") from None
        self._device = profile.get_device()
        if self._device.is_playback():
            self._playback = self._device.as_playback()
        streams = {s.stream_type(): s for s in profile.get_streams()}
        color = streams.get(rs.stream.color)
        if color is None:
            raise CameraError(f"{self.name} has no color stream (found: {sorted(str(s) for s in streams)})")
        self._color_format = color.format()
        if self._color_format not in (rs.format.rgb8, rs.format.bgr8, rs.format.rgba8, rs.format.bgra8):
            raise CameraError(f"{self.name}: color format {self._color_format} is not supported; "
                              f"record color as RGB8 or BGR8")
        if rs.stream.depth in streams:
            self._depth_scale_m = float(self._device.first_depth_sensor().get_depth_scale())
            self._align = rs.align(rs.stream.color)
        self._fps = float(color.fps()) or float(self.cfg.fps)
        self._carry, self._last_color_number = None, None
        self._t_offset_s, self._last_raw_t_s = 0.0, None
        intrinsics = _intrinsics_from_rs(rs, color.as_video_stream_profile().get_intrinsics())
        log.info("%s: %dx%d color%s", self.name, intrinsics.width, intrinsics.height,
                 f" + depth ({self._depth_scale_m:g} m/unit, aligned)" if self._align else " only")
        return intrinsics

    def _select_camera(self, ctx: Any, config: Any) -> None:
        rs = self._rs
        try:
            found = [(d.get_info(rs.camera_info.name), d.get_info(rs.camera_info.serial_number))
                     for d in ctx.query_devices()]
        except RuntimeError as exc:
            raise CameraError(f"cannot list RealSense cameras: {exc}") from None
        if not found:
            raise CameraError("no RealSense camera found: plug in a RealSense camera (USB 3 port and cable), "
                              "check its udev rules / permissions, or set camera.path to a .db3/.bag recording")
        listing = ", ".join(f"{name} (serial {serial})" for name, serial in found)
        if self.cfg.serial:
            if self.cfg.serial not in [serial for _, serial in found]:
                raise CameraError(f"no RealSense camera with serial {self.cfg.serial}; found: {listing}")
            config.enable_device(self.cfg.serial)
        log.info("RealSense cameras found: %s", listing)

    def _next_set(self, deadline: float) -> Any:
        """The next frameset with a color frame not delivered before; EndOfStream/CameraTimeoutError otherwise."""
        rs = self._rs
        while True:
            slice_ms = max(1, int(min(deadline - time.monotonic(), _POLL_S) * 1000))
            try:
                ok, frames = self._pipe.try_wait_for_frames(slice_ms)
            except RuntimeError as exc:
                raise CameraError(f"{self.name}: reading frames failed: {exc}") from None
            if ok:
                color = frames.get_color_frame()
                # The syncer re-sends a color frame when its depth partner arrives late: deliver each once.
                if color and color.get_frame_number() != self._last_color_number:
                    frames.keep()
                    return frames
            elif self._playback is not None and self._playback.current_status() == rs.playback_status.stopped:
                raise EndOfStream(f"{self.name}: end of recording after {self.seq} frames")
            if time.monotonic() >= deadline:
                raise CameraTimeoutError(f"{self.name}: no frame for {self.cfg.timeout_s:g} s; is the camera "
                                         f"unplugged or its USB link saturated? (camera.timeout_s)")

    def _depth_matches(self, frames: Any) -> bool:
        """Whether the set's depth frame was taken with its color frame (within half a frame period)."""
        depth = frames.get_depth_frame()
        if not depth:
            return False
        gap_ms = abs(depth.get_timestamp() - frames.get_color_frame().get_timestamp())
        return bool(gap_ms < 500.0 / self._fps)

    def _wait(self) -> tuple[Any, bool]:
        """The next new frameset and whether its depth belongs to its color frame."""
        deadline = time.monotonic() + self.cfg.timeout_s
        frames, self._carry = self._carry, None
        if frames is None:
            frames = self._next_set(deadline)
        if self._depth_scale_m is None or self._depth_matches(frames):
            return frames, True
        # Stale or missing depth: the same color frame usually follows at once with its own depth.
        try:
            later = self._next_set(min(deadline, time.monotonic() + 2.0 / self._fps))
        except (EndOfStream, CameraTimeoutError):
            return frames, False
        same_color = later.get_color_frame().get_frame_number() == frames.get_color_frame().get_frame_number()
        if same_color:
            return later, self._depth_matches(later)
        self._carry = later
        return frames, False

    def _read(self) -> RGBDFrame:
        rs = self._rs
        frames, depth_ok = self._wait()
        color_frame = frames.get_color_frame()
        self._last_color_number = color_frame.get_frame_number()
        raw = np.asanyarray(color_frame.get_data())
        if self._color_format == rs.format.bgr8:
            color: NDArray[np.uint8] = raw[..., ::-1]
        elif self._color_format == rs.format.bgra8:
            color = raw[..., 2::-1]
        else:
            color = raw[..., :3]
        depth_m: NDArray[np.float32] | None = None
        if self._depth_scale_m is not None:
            if depth_ok:
                aligned = self._align.process(frames).get_depth_frame()
                depth_m = np.asanyarray(aligned.get_data()).astype(np.float32) * np.float32(self._depth_scale_m)
            else:  # no depth taken with this color frame: no data, never another frame's depth
                depth_m = np.full(color.shape[:2], np.nan, dtype=np.float32)
        raw_t_s = float(color_frame.get_timestamp()) / 1000.0
        if self._last_raw_t_s is not None and raw_t_s < self._last_raw_t_s:
            # A looping recording restarts its clock; keep t_s increasing.
            self._t_offset_s += self._last_raw_t_s - raw_t_s + 1.0 / self._fps
        self._last_raw_t_s = raw_t_s
        return RGBDFrame(color, depth_m, self.intrinsics, self._t_offset_s + raw_t_s, self.seq)

    def _close(self) -> None:
        pipe, self._pipe = self._pipe, None
        self._device = self._playback = self._align = self._carry = None
        self._depth_scale_m = None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError as exc:  # stopping a pipeline that never started
                log.debug("%s: pipeline stop: %s", self.name, exc)
