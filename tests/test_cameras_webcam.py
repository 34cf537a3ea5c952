"""WebcamSource with real OpenCV captures (a video file written here, a missing device) and, for the failure
modes no machine here can produce (a camera that stalls or is unplugged mid-stream), a scripted capture."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

import camteleop.cameras.webcam as webcam
from camteleop.cameras import EndOfStream, WebcamSource, open_source
from camteleop.config import CameraConfig
from camteleop.errors import CameraError, CameraTimeoutError, InvalidInputError
from camteleop.types import Intrinsics

W, H, N = 96, 64, 8


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An MJPG video: red background, a green bar that grows by 10 px per frame."""
    path = tmp_path_factory.mktemp("webcam") / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (W, H))
    assert writer.isOpened()
    for i in range(N):
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[..., 0] = 220
        rgb[:, : 10 * (i + 1), 1] = 200
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def test_video_file_frames_in_rgb_without_depth(video: Path, caplog: pytest.LogCaptureFixture) -> None:
    src = open_source(CameraConfig(source="webcam", path=str(video)))
    assert isinstance(src, WebcamSource) and not src.is_open
    with caplog.at_level(logging.WARNING), src:
        assert src.intrinsics == Intrinsics.from_fov(W, H, 60.0)
        frames = list(src)
        with pytest.raises(EndOfStream):
            src.read()
    assert "guessing a 60-degree" in caplog.text
    assert len(frames) == N  # a file is read without dropping frames
    for i, frame in enumerate(frames):
        assert frame.seq == i and frame.depth_m is None
        assert frame.color.shape == (H, W, 3)
        assert frame.color[:, :, 0].mean() > 180 and frame.color[:, :, 2].mean() < 40  # RGB, not BGR
        assert abs(int((frame.color[H // 2, :, 1] > 100).sum()) - 10 * (i + 1)) <= 2
    assert np.all(np.diff([f.t_s for f in frames]) > 0)


def test_intrinsics_file_is_used_and_checked(video: Path, tmp_path: Path) -> None:
    good = Intrinsics(W, H, 80.0, 81.0, 47.0, 31.0)
    good.save(tmp_path / "good.json")
    with WebcamSource(CameraConfig(source="webcam", path=str(video), intrinsics_file=str(tmp_path / "good.json"))) as s:
        assert s.intrinsics == good
        assert s.read().intrinsics == good
    Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0).save(tmp_path / "bad.json")
    src = WebcamSource(CameraConfig(source="webcam", path=str(video), intrinsics_file=str(tmp_path / "bad.json")))
    with pytest.raises(InvalidInputError, match="delivers 96x64 frames"):
        src.open()
    assert not src.is_open


def test_missing_device_and_path(tmp_path: Path) -> None:
    index = next(i for i in range(90, 100) if not Path(f"/dev/video{i}").exists())
    src = WebcamSource(CameraConfig(source="webcam", device=index))
    with pytest.raises(CameraError, match=f"cannot open webcam index {index}"):
        src.open()
    assert not src.is_open
    with pytest.raises(CameraError, match="cannot open"):
        WebcamSource(CameraConfig(source="webcam", path=str(tmp_path / "none.avi"))).open()
    with pytest.raises(CameraError, match="not open"):
        src.read()


class ScriptedCapture:
    """A capture with the cv2.VideoCapture interface that plays a script, for failures no test machine has.

    ``frames`` good frames are returned, then the capture either blocks until released ("stall") or keeps
    returning no frame ("unplug").
    """

    def __init__(self, frames: int, then: str) -> None:
        self.frames, self.then = frames, then
        self.reads = 0
        self.released = threading.Event()
        self.props: dict[int, float] = {}

    def isOpened(self) -> bool:
        return True

    def set(self, prop: int, value: float) -> bool:
        self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        return self.props.get(prop, 0.0)

    def read(self) -> tuple[bool, Any]:
        self.reads += 1
        if self.reads <= self.frames:
            return True, np.full((H, W, 3), self.reads, np.uint8)
        if self.then == "stall":
            self.released.wait()
        elif self.then == "raise":
            raise RuntimeError("backend exploded")
        time.sleep(0.001)
        return False, None

    def release(self) -> None:
        self.released.set()


def test_stalled_camera_times_out(caplog: pytest.LogCaptureFixture) -> None:
    capture = ScriptedCapture(frames=1, then="stall")
    src = WebcamSource(CameraConfig(source="webcam", device=3, timeout_s=0.2), capture_factory=lambda _: capture)
    src.open()
    assert capture.props[cv2.CAP_PROP_FRAME_WIDTH] == 640 and capture.props[cv2.CAP_PROP_FPS] == 30
    assert int(src.read().color[0, 0, 0]) == 1
    with pytest.raises(CameraTimeoutError, match=r"webcam index 3: no frame for 0\.2 s"):
        src.read()
    with caplog.at_level(logging.WARNING):
        src.close()  # must not hang although the reader is stuck inside read()
    assert "stuck" in caplog.text and not src.is_open
    capture.release()  # let the test's reader thread finish


def test_unplugged_camera_times_out_and_keeps_newest_frame() -> None:
    capture = ScriptedCapture(frames=5, then="unplug")
    with WebcamSource(CameraConfig(source="webcam", timeout_s=0.2), capture_factory=lambda _: capture) as src:
        deadline = time.monotonic() + 5.0
        while capture.reads <= 5 and time.monotonic() < deadline:  # let the reader capture all five
            time.sleep(0.01)
        # A live source keeps only the newest frame: 2, 3 and 4 were dropped.
        assert int(src.read().color[0, 0, 0]) == 1  # the first frame, read by open()
        assert int(src.read().color[0, 0, 0]) == 5
        with pytest.raises(CameraTimeoutError):
            src.read()
    assert capture.released.is_set()


def test_camera_that_never_delivers_fails_open(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(webcam, "OPEN_TIMEOUT_S", 0.2)
    capture = ScriptedCapture(frames=0, then="unplug")
    src = WebcamSource(CameraConfig(source="webcam", timeout_s=0.1), capture_factory=lambda _: capture)
    with pytest.raises(CameraTimeoutError):
        src.open()
    assert not src.is_open and capture.released.is_set()


def test_backend_error_reaches_the_reader() -> None:
    capture = ScriptedCapture(frames=1, then="raise")
    with WebcamSource(CameraConfig(source="webcam"), capture_factory=lambda _: capture) as src:
        src.read()
        with pytest.raises(CameraError, match="backend exploded"):
            src.read()
