"""Folder recordings: play them back (:class:`RecordedSource`) and write them (:class:`RecordingWriter`).

The format (one folder)::

    color/000000.png ...     RGB frames as PNG or JPEG (or instead one video file: color.mp4, color.avi, ...)
    depth/000000.png ...     optional, aligned to color: 16-bit PNG in units of camera.depth_scale_m (mm
                             by default), 0 = no data; or depth/000000.npy, float32 metres
    intrinsics.json          the color camera model (Intrinsics.to_dict())
    timestamps.txt           optional, one capture time in seconds per frame; else frame index / fps

Depth files pair with color frames by name (``color/000123.png`` with ``depth/000123.png``; frames of a color
video by index). A bare video file (any path cv2.VideoCapture reads) also plays, color only, with the
``intrinsics.json`` beside it if there is one (else a 60-degree field-of-view guess, with a warning).
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from types import TracebackType
from typing import Any, TextIO

import cv2
import numpy as np
from numpy.typing import NDArray

from camteleop.cameras.base import EndOfStream, FrameSource, bgr_to_rgb, guess_intrinsics
from camteleop.config import CameraConfig
from camteleop.errors import CameraError, ConfigError, InvalidInputError
from camteleop.types import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

COLOR_DIR = "color"
DEPTH_DIR = "depth"
INTRINSICS_FILE = "intrinsics.json"
TIMESTAMPS_FILE = "timestamps.txt"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm")
WRITER_DEPTH_SCALE_M = 0.001
"""RecordingWriter stores depth in millimetres (the RealSense D4xx native unit and the reader's default)."""


def _load_timestamps(path: Path) -> list[float]:
    times: list[float] = []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            t_s = float(line)
        except ValueError:
            raise InvalidInputError(f"{path}:{line_no}: expected a time in seconds, got {line.strip()!r}") from None
        if not math.isfinite(t_s) or (times and t_s < times[-1]):
            raise InvalidInputError(f"{path}:{line_no}: times must be finite and non-decreasing, got {t_s} "
                                    f"after {times[-1] if times else None}")
        times.append(t_s)
    return times


class RecordedSource(FrameSource):
    """Plays a folder recording or a video file (``cfg.path``).

    ``cfg.realtime`` sleeps so frames come at their recorded times; otherwise as fast as they are read.
    ``cfg.loop`` restarts at the end (``t_s`` keeps increasing). ``cfg.intrinsics_file`` overrides the
    folder's ``intrinsics.json``; ``cfg.depth_scale_m`` is the unit of 16-bit depth PNGs.

    Args:
        cfg: The camera section of the configuration.
    """

    def __init__(self, cfg: CameraConfig) -> None:
        super().__init__(cfg)
        self._color_files: list[Path] = []
        self._video: Any = None
        self._video_path: Path | None = None
        self._depth_dir: Path | None = None
        self._times: list[float] | None = None
        self._period_s = 1.0 / cfg.fps
        self._index = 0
        self._t_offset_s = 0.0
        self._wall_start: float | None = None
        self._t_start_s = 0.0

    @property
    def name(self) -> str:
        """The source and its path, for messages."""
        return f"RecordedSource({self.cfg.path})"

    def _open(self) -> Intrinsics:
        try:
            return self._open_recording()
        except BaseException:
            self._close()
            raise

    def _open_recording(self) -> Intrinsics:
        self._color_files, self._video_path, self._depth_dir, self._times = [], None, None, None
        self._period_s = 1.0 / self.cfg.fps
        if not self.cfg.path:
            raise ConfigError("camera.path: source 'recorded' needs the recording folder or video file")
        root = Path(self.cfg.path).expanduser()
        if not root.exists():
            raise CameraError(f"recording not found: {root}; camera.path must name a recording folder "
                              f"(color/, intrinsics.json) or a video file")
        if root.is_dir():
            folder = root
            color_dir = root / COLOR_DIR
            if color_dir.is_dir():
                self._color_files = sorted(p for p in color_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
                if not self._color_files:
                    raise CameraError(f"recording {root}: {color_dir} holds no .png/.jpg frames")
            else:
                videos = sorted(p for p in root.glob("color.*") if p.suffix.lower() in VIDEO_SUFFIXES)
                if not videos:
                    raise CameraError(f"recording {root}: found neither a {COLOR_DIR}/ folder of frames nor a "
                                      f"color video (color{'|'.join(VIDEO_SUFFIXES)})")
                self._video_path = videos[0]
        else:
            folder = root.parent
            self._video_path = root
        if self._video_path is not None:
            self._open_video(self._video_path)
        intrinsics = self._load_intrinsics(folder, bare_video=not root.is_dir())
        if self._video_path is not None:
            w = int(self._video.get(cv2.CAP_PROP_FRAME_WIDTH))
            h = int(self._video.get(cv2.CAP_PROP_FRAME_HEIGHT))
            if (w, h) != (intrinsics.width, intrinsics.height):
                raise InvalidInputError(f"{self._video_path} is {w}x{h} but the intrinsics are "
                                        f"{intrinsics.width}x{intrinsics.height}")
        if root.is_dir() and (root / DEPTH_DIR).is_dir():
            self._depth_dir = root / DEPTH_DIR
            self._check_depth_files()
        ts_path = root / TIMESTAMPS_FILE
        if root.is_dir() and ts_path.is_file():
            self._times = _load_timestamps(ts_path)
            if self._color_files and len(self._times) != len(self._color_files):
                raise InvalidInputError(f"{ts_path} has {len(self._times)} times for {len(self._color_files)} "
                                        f"frames; it needs one line per frame")
            if len(self._times) > 1:
                self._period_s = float(np.median(np.diff(self._times))) or self._period_s
        self._index = 0
        self._t_offset_s = 0.0
        self._wall_start = None
        log.info("playing %s (%s frames, depth: %s, %s)", root,
                 len(self._color_files) or "video", "yes" if self._depth_dir else "no",
                 "real time" if self.cfg.realtime else "as fast as possible")
        return intrinsics

    def _open_video(self, path: Path) -> None:
        video = cv2.VideoCapture(str(path))
        if not video.isOpened():
            video.release()
            raise CameraError(f"cannot open video {path}: OpenCV has no decoder for it or it is not a video")
        self._video = video
        fps = float(video.get(cv2.CAP_PROP_FPS))
        if math.isfinite(fps) and fps > 0:
            self._period_s = 1.0 / fps

    def _load_intrinsics(self, folder: Path, bare_video: bool) -> Intrinsics:
        if self.cfg.intrinsics_file:
            return Intrinsics.load(self.cfg.intrinsics_file)
        path = folder / INTRINSICS_FILE
        if path.is_file():
            return Intrinsics.load(path)
        if bare_video:
            w = int(self._video.get(cv2.CAP_PROP_FRAME_WIDTH))
            h = int(self._video.get(cv2.CAP_PROP_FRAME_HEIGHT))
            if w <= 0 or h <= 0:
                raise CameraError(f"cannot read the frame size of {self._video_path}")
            return guess_intrinsics(w, h, str(self._video_path))
        raise CameraError(f"recording {folder} has no {INTRINSICS_FILE}; add one (Intrinsics.save) or set "
                          f"camera.intrinsics_file")

    def _check_depth_files(self) -> None:
        assert self._depth_dir is not None
        if not self._color_files:
            return
        missing = [p.name for p in self._color_files if self._depth_file(p.stem) is None]
        if missing:
            raise InvalidInputError(f"{self._depth_dir} lacks depth for {len(missing)} of "
                                    f"{len(self._color_files)} frames (first: {missing[0]}); each color frame "
                                    f"needs depth/<same name>.png or .npy")

    def _depth_file(self, stem: str) -> Path | None:
        assert self._depth_dir is not None
        for suffix in (".png", ".npy"):
            path = self._depth_dir / f"{stem}{suffix}"
            if path.is_file():
                return path
        return None

    def _close(self) -> None:
        if self._video is not None:
            self._video.release()
            self._video = None

    def _next_color(self) -> tuple[NDArray[np.uint8], str] | None:
        """The next color image (RGB) and its frame name, or None at the end."""
        if self._video is not None:
            ok, bgr = self._video.read()
            if not ok:
                return None
            return bgr_to_rgb(bgr, str(self._video_path)), f"{self._index:06d}"
        if self._index >= len(self._color_files):
            return None
        path = self._color_files[self._index]
        bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if bgr is None:
            raise InvalidInputError(f"cannot read color frame {path}: not an image or corrupt")
        return bgr_to_rgb(bgr, str(path)), path.stem

    def _rewind(self) -> bool:
        """Go back to the first frame for looping; False if there is nothing to loop."""
        if self._index == 0:
            return False
        last_t_s = self._frame_time(self._index - 1)
        self._t_offset_s += last_t_s - self._frame_time(0) + self._period_s
        self._index = 0
        if self._video is not None:
            self._video.set(cv2.CAP_PROP_POS_FRAMES, 0)
        return True

    def _frame_time(self, index: int) -> float:
        if self._times is None:
            return index * self._period_s
        if index >= len(self._times):
            raise InvalidInputError(f"{TIMESTAMPS_FILE} of {self.cfg.path} has {len(self._times)} times but the "
                                    f"video has more frames; it needs one line per frame")
        return self._times[index]

    def _read_depth(self, stem: str, shape: tuple[int, int]) -> NDArray[np.float32] | None:
        if self._depth_dir is None:
            return None
        path = self._depth_file(stem)
        if path is None:
            raise InvalidInputError(f"{self._depth_dir} has no depth for frame {stem} (.png or .npy)")
        if path.suffix == ".npy":
            try:
                raw = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise InvalidInputError(f"cannot read depth {path}: {exc}") from None
            if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.floating):
                raise InvalidInputError(f"depth {path} must be a 2-D float array in metres, "
                                        f"got shape {raw.shape} dtype {raw.dtype}")
            depth_m = raw.astype(np.float32)
        else:
            raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
                got = "unreadable" if raw is None else f"shape {raw.shape} dtype {raw.dtype}"
                raise InvalidInputError(f"depth {path} must be a single-channel 16-bit PNG, got {got}")
            depth_m = raw.astype(np.float32) * np.float32(self.cfg.depth_scale_m)
        if depth_m.shape != shape:
            raise InvalidInputError(f"depth {path} is {depth_m.shape[1]}x{depth_m.shape[0]} but the color frame is "
                                    f"{shape[1]}x{shape[0]}; depth must be aligned to color")
        return depth_m

    def _read(self) -> RGBDFrame:
        item = self._next_color()
        if item is None and self.cfg.loop and self._rewind():
            item = self._next_color()
        if item is None:
            raise EndOfStream(f"{self.name}: end of recording after {self._index} frames")
        color, stem = item
        h, w = color.shape[:2]
        intr = self.intrinsics
        if (w, h) != (intr.width, intr.height):
            raise InvalidInputError(f"{self.name}: frame {stem} is {w}x{h} but the intrinsics are "
                                    f"{intr.width}x{intr.height}")
        depth_m = self._read_depth(stem, (h, w))
        t_s = self._t_offset_s + self._frame_time(self._index)
        self._index += 1
        if self.cfg.realtime:
            self._pace(t_s)
        return RGBDFrame(color, depth_m, intr, t_s, self.seq)

    def _pace(self, t_s: float) -> None:
        """Sleep until the wall-clock time that matches ``t_s`` (never drops frames when behind)."""
        now = time.monotonic()
        if self._wall_start is None:
            self._wall_start, self._t_start_s = now, t_s
            return
        delay_s = self._wall_start + (t_s - self._t_start_s) - now
        if delay_s > 0:
            time.sleep(delay_s)


class RecordingWriter:
    """Writes frames in the folder format :class:`RecordedSource` reads.

    Color goes to ``color/NNNNNN.png``, depth (if the frames have it) to 16-bit ``depth/NNNNNN.png`` in
    millimetres (0 = no data; depth beyond 65.535 m is stored as no data), plus ``intrinsics.json`` and
    ``timestamps.txt``. Use as a context manager or call :meth:`close`.

    Args:
        out_dir: The recording folder (created; must not already hold a recording).
        intrinsics: The camera model; None to take it from the first frame.

    Raises:
        InvalidInputError: ``out_dir`` already holds a recording or cannot be created.
    """

    def __init__(self, out_dir: str | Path, intrinsics: Intrinsics | None = None) -> None:
        self.path = Path(out_dir).expanduser()
        if (self.path / TIMESTAMPS_FILE).exists() or any((self.path / COLOR_DIR).glob("*")):
            raise InvalidInputError(f"{self.path} already holds a recording; choose another folder or delete it")
        try:
            (self.path / COLOR_DIR).mkdir(parents=True, exist_ok=True)
            self._times: TextIO | None = (self.path / TIMESTAMPS_FILE).open("w", buffering=1)
        except OSError as exc:
            raise InvalidInputError(f"cannot create the recording folder {self.path}: {exc}") from None
        self._intrinsics = intrinsics
        if intrinsics is not None:
            intrinsics.save(self.path / INTRINSICS_FILE)
        self._has_depth: bool | None = None
        self._last_t_s = -math.inf
        self.frames_written = 0

    def write(self, frame: RGBDFrame) -> None:
        """Append one frame.

        Raises:
            InvalidInputError: The writer is closed, or the frame does not match the recording (intrinsics,
                depth present or not, time going backwards), or a file cannot be written.
        """
        if self._times is None:
            raise InvalidInputError(f"RecordingWriter({self.path}) is closed")
        if self._intrinsics is None:
            self._intrinsics = frame.intrinsics
            frame.intrinsics.save(self.path / INTRINSICS_FILE)
        elif frame.intrinsics != self._intrinsics:
            raise InvalidInputError(f"frame {frame.seq}: intrinsics {frame.intrinsics} differ from the "
                                    f"recording's {self._intrinsics}")
        if self._has_depth is None:
            self._has_depth = frame.has_depth
            if frame.has_depth:
                (self.path / DEPTH_DIR).mkdir(exist_ok=True)
        elif frame.has_depth != self._has_depth:
            raise InvalidInputError(f"frame {frame.seq}: depth is {'present' if frame.has_depth else 'missing'} "
                                    f"but was {'present' if self._has_depth else 'missing'} in earlier frames")
        if frame.t_s < self._last_t_s:
            raise InvalidInputError(f"frame {frame.seq}: t_s {frame.t_s} is before the previous {self._last_t_s}")
        name = f"{self.frames_written:06d}.png"
        self._imwrite(self.path / COLOR_DIR / name, cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
        if frame.depth_m is not None:
            depth_units = np.round(frame.depth_m / WRITER_DEPTH_SCALE_M)
            depth_units[~np.isfinite(depth_units) | (depth_units > np.iinfo(np.uint16).max)] = 0
            self._imwrite(self.path / DEPTH_DIR / name, depth_units.astype(np.uint16))
        self._times.write(f"{frame.t_s!r}\n")
        self._last_t_s = frame.t_s
        self.frames_written += 1

    @staticmethod
    def _imwrite(path: Path, image: NDArray[Any]) -> None:
        if not cv2.imwrite(str(path), image):
            raise InvalidInputError(f"cannot write {path}; check that the folder is writable and has space")

    def close(self) -> None:
        """Finish the recording (safe to call twice)."""
        if self._times is not None:
            self._times.close()
            self._times = None
            log.info("wrote %d frames to %s", self.frames_written, self.path)

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
