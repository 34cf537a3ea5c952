"""Color-only frames from an OpenCV capture: a webcam (``cfg.device``) or a video device/file/URL (``cfg.path``).

``cv2.VideoCapture.read`` can block forever on a stalled or unplugged camera, so a background thread reads
and :meth:`WebcamSource.read` waits on a queue with ``cfg.timeout_s``. A live camera keeps only the newest
frame (old ones are dropped, as a live pipeline wants); a video file is read without dropping and ends with
:class:`~camteleop.cameras.base.EndOfStream`.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2

from camteleop.cameras.base import EndOfStream, FrameSource, bgr_to_rgb, guess_intrinsics
from camteleop.config import CameraConfig
from camteleop.errors import CameraError, CameraTimeoutError, InvalidInputError
from camteleop.types import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

CaptureFactory = Callable[[int | str], Any]
"""Builds a capture with the cv2.VideoCapture interface (isOpened, read, set, get, release)."""

OPEN_TIMEOUT_S = 5.0
"""Webcams can take seconds to deliver their first frame; open() waits at least this long."""

_END = object()


def _video_capture(target: int | str) -> Any:
    return cv2.VideoCapture(target)
  # queue marker: the video file has ended


class WebcamSource(FrameSource):
    """Frames from a webcam or anything else cv2.VideoCapture opens; ``depth_m`` is always None.

    Intrinsics come from ``cfg.intrinsics_file``, else a 60-degree horizontal-FOV guess (with a warning).
    A camera index gets ``cfg.width``/``cfg.height``/``cfg.fps`` requested (the camera may choose others).

    Args:
        cfg: The camera section of the configuration.
        capture_factory: Opens the capture; ``cv2.VideoCapture`` by default.
    """

    def __init__(self, cfg: CameraConfig, capture_factory: CaptureFactory | None = None) -> None:
        super().__init__(cfg)
        self._factory: CaptureFactory = capture_factory or _video_capture
        self._target: int | str = str(Path(cfg.path).expanduser()) if cfg.path else cfg.device
        self._is_file = cfg.path is not None and Path(cfg.path).expanduser().is_file()
        self._capture: Any = None
        self._queue: queue.Queue[Any] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ended = False
        self._pending: Any = None  # the first frame, read by open() to learn the frame size

    @property
    def name(self) -> str:
        """The capture, for messages."""
        return f"webcam {self._target!r}" if self.cfg.path else f"webcam index {self._target}"

    def _open(self) -> Intrinsics:
        capture = self._factory(self._target)
        if not capture.isOpened():
            capture.release()
            if self.cfg.path:
                raise CameraError(f"cannot open {self.cfg.path!r} with OpenCV: no such file/device or no decoder")
            raise CameraError(f"cannot open webcam index {self.cfg.device}: no such camera or it is in use; "
                              f"plug one in or set camera.device (Linux: ls /dev/video*)")
        if not self.cfg.path:
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, self.cfg.width)
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, self.cfg.height)
            capture.set(cv2.CAP_PROP_FPS, self.cfg.fps)
        self._capture = capture
        self._stop.clear()
        self._ended = False
        # A file is read without dropping frames (small bounded queue); a live camera keeps the newest frame.
        self._queue = queue.Queue(maxsize=2 if self._is_file else 1)
        self._thread = threading.Thread(target=self._reader, name=f"camteleop-{self.name}", daemon=True)
        self._thread.start()
        try:
            first = self._get(max(self.cfg.timeout_s, OPEN_TIMEOUT_S))
            if first is _END:
                raise CameraError(f"{self.name} delivered no frame: the video is empty or unreadable")
            h, w = first[0].shape[:2]
            if self.cfg.intrinsics_file:
                intrinsics = Intrinsics.load(self.cfg.intrinsics_file)
                if (intrinsics.width, intrinsics.height) != (w, h):
                    raise InvalidInputError(f"{self.name} delivers {w}x{h} frames but {self.cfg.intrinsics_file} "
                                            f"is for {intrinsics.width}x{intrinsics.height}; set camera.width/height "
                                            f"or use matching intrinsics")
            else:
                intrinsics = guess_intrinsics(w, h, self.name)
        except BaseException:
            self._close()
            raise
        self._pending = first
        return intrinsics

    def _reader(self) -> None:
        """Background thread: capture frames into the queue until stopped (or the file ends)."""
        capture = self._capture
        while not self._stop.is_set():
            try:
                ok, image = capture.read()
            except Exception as exc:  # a backend failure must reach read(), not die silently in this thread
                self._put(CameraError(f"{self.name}: capture failed: {exc}"))
                return
            if not ok or image is None:
                if self._is_file:
                    self._put(_END)
                    return
                time.sleep(0.005)  # a live camera that returns nothing: retry; read() times out meanwhile
                continue
            t_s = capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0 if self._is_file else time.monotonic()
            self._put((image, t_s))

    def _put(self, item: Any) -> None:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.05)
                return
            except queue.Full:
                if not self._is_file:
                    with contextlib.suppress(queue.Empty):
                        self._queue.get_nowait()  # drop the stale frame

    def _get(self, timeout_s: float) -> Any:
        try:
            item = self._queue.get(timeout=timeout_s)
        except queue.Empty:
            raise CameraTimeoutError(f"{self.name}: no frame for {timeout_s:g} s; is the camera unplugged, "
                                     f"covered by another program, or too slow (camera.timeout_s)?") from None
        if isinstance(item, CameraError):
            raise item
        return item

    def _read(self) -> RGBDFrame:
        if self._ended:
            raise EndOfStream(f"{self.name}: end of video")
        item, self._pending = self._pending, None
        if item is None:
            item = self._get(self.cfg.timeout_s)
        if item is _END:
            self._ended = True
            raise EndOfStream(f"{self.name}: end of video after {self.seq} frames")
        image, t_s = item
        color = bgr_to_rgb(image, self.name)
        return RGBDFrame(color, None, self.intrinsics, t_s, self.seq)

    def _close(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=max(1.0, self.cfg.timeout_s))
            if thread.is_alive():
                # Releasing while the reader is stuck inside read() can crash some backends; leave it.
                log.warning("%s: the capture thread is stuck in read(); not releasing the device", self.name)
                self._capture = None
                return
        if self._capture is not None:
            self._capture.release()
            self._capture = None
