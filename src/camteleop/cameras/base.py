"""The frame-source interface: every camera, recording and simulator delivers :class:`RGBDFrame` through it.

Lifecycle: construct (cheap, nothing opened), ``open()`` (or ``with source:``), ``read()`` repeatedly or iterate,
``close()``. Reads fail in one of two distinct ways so callers can react differently:

* :class:`~camteleop.errors.CameraTimeoutError`: no frame within ``CameraConfig.timeout_s`` (stalled or
  unplugged camera) - the pipeline should hold the robot and maybe retry;
* :class:`EndOfStream`: a recording has no more frames - stop cleanly.
"""

from __future__ import annotations

import logging
from abc import ABC, abstractmethod
from collections.abc import Iterator
from types import TracebackType
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from camteleop.config import CameraConfig
from camteleop.errors import CameraError, InvalidInputError
from camteleop.types import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)


class EndOfStream(CameraError):  # noqa: N818 - it marks the normal end of a recording, not an error
    """A recording (folder, video file, RealSense file) has no more frames; not an error for the caller."""


class FrameSource(ABC):
    """One source of color (+ aligned depth) frames.

    Subclasses implement ``_open`` (returning the intrinsics), ``_read`` and ``_close``; this class keeps
    the open/closed state, the sequence counter and the error for reading a closed source.

    Args:
        cfg: The camera section of the configuration.
    """

    def __init__(self, cfg: CameraConfig) -> None:
        self.cfg = cfg
        self._intrinsics: Intrinsics | None = None
        self._is_open = False
        self._seq = 0

    # -- lifecycle ---------------------------------------------------------------------------------------

    def open(self) -> None:
        """Open the device or file; a second call does nothing.

        Raises:
            CameraError: The source cannot be opened (the message says why and what to do).
        """
        if self._is_open:
            return
        self._seq = 0
        self._intrinsics = self._open()
        self._is_open = True
        log.debug("%s opened (%dx%d)", self.name, self._intrinsics.width, self._intrinsics.height)

    def close(self) -> None:
        """Release the device or file; safe to call twice or on a source that never opened."""
        if not self._is_open:
            return
        try:
            self._close()
        finally:
            self._is_open = False
            log.debug("%s closed after %d frames", self.name, self._seq)

    @property
    def is_open(self) -> bool:
        """Whether the source is open and can be read."""
        return self._is_open

    @property
    def name(self) -> str:
        """A short name for messages."""
        return type(self).__name__

    @property
    def intrinsics(self) -> Intrinsics:
        """The color camera model (known once the source is open).

        Raises:
            CameraError: The source is not open.
        """
        if self._intrinsics is None:
            raise CameraError(f"{self.name}: intrinsics are known only after open(); open the source first")
        return self._intrinsics

    def read(self) -> RGBDFrame:
        """Return the next frame.

        Raises:
            CameraError: The source is closed, or reading failed.
            CameraTimeoutError: No frame arrived within ``cfg.timeout_s``.
            EndOfStream: A recording has ended (and does not loop).
        """
        if not self._is_open:
            raise CameraError(f"{self.name} is not open; call open() first or use 'with source:'")
        frame = self._read()
        self._seq += 1
        return frame

    def __enter__(self) -> FrameSource:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __iter__(self) -> Iterator[RGBDFrame]:
        """Yield frames until the end of the stream (a timeout still raises)."""
        while True:
            try:
                yield self.read()
            except EndOfStream:
                return

    # -- for subclasses ----------------------------------------------------------------------------------

    @property
    def seq(self) -> int:
        """Sequence number the next frame gets (0 for the first frame after open)."""
        return self._seq

    @abstractmethod
    def _open(self) -> Intrinsics:
        """Open the device or file and return the color intrinsics."""

    @abstractmethod
    def _read(self) -> RGBDFrame:
        """Return the next frame (with ``seq=self.seq``)."""

    @abstractmethod
    def _close(self) -> None:
        """Release everything ``_open`` acquired."""


GUESS_HFOV_DEG = 60.0
"""Horizontal field of view assumed for a camera without an intrinsics file (typical webcam)."""


def guess_intrinsics(width: int, height: int, what: str) -> Intrinsics:
    """Intrinsics from a 60-degree horizontal field of view, with a warning that they are a guess.

    Args:
        width: Image width, pixels.
        height: Image height, pixels.
        what: The source, named in the warning.
    """
    log.warning("%s: no intrinsics file; guessing a %.0f-degree horizontal field of view. Metric results "
                "(marker pose, wrist position) will be off; calibrate the camera and set camera.intrinsics_file",
                what, GUESS_HFOV_DEG)
    return Intrinsics.from_fov(width, height, GUESS_HFOV_DEG)


def bgr_to_rgb(image: NDArray[Any], what: str) -> NDArray[np.uint8]:
    """Convert an OpenCV image (BGR, BGRA or gray, 8-bit) to RGB.

    Raises:
        InvalidInputError: The image is not 8-bit or has an unusual channel count (``what`` names it).
    """
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3, 4)):
        raise InvalidInputError(f"{what}: expected an 8-bit gray, BGR or BGRA image, got shape {image.shape} "
                                f"dtype {image.dtype}")
    if image.ndim == 2 or image.shape[2] == 1:
        code = cv2.COLOR_GRAY2RGB
    else:
        code = cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return np.asarray(cv2.cvtColor(image, code), dtype=np.uint8)
