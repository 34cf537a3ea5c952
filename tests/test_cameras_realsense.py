"""RealSenseSource against real librealsense: synthetic frames from a software device, recorded to a .db3 file
by librealsense's recorder, played back through the source (no camera needed)."""

from __future__ import annotations

import importlib.abc
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from camteleop.cameras import EndOfStream, RealSenseSource, RecordedSource, open_source
from camteleop.cameras.realsense import import_pyrealsense2
from camteleop.cli import main
from camteleop.config import CameraConfig
from camteleop.errors import CameraError, CameraTimeoutError, DependencyError
from camteleop.types import Intrinsics

rs = pytest.importorskip("pyrealsense2")

# Color at twice the depth resolution (like the D435's wider color FOV, the depth must be resampled onto the
# color grid): aligned depth must come out at color size.
CW, CH, DW, DH = 64, 48, 32, 24
COLOR_F, DEPTH_F = 60.0, 30.0
DEPTH_UNIT_M = 0.0001  # a non-default unit: the source must read it from the depth sensor
N_FRAMES = 5


def _rs_intrinsics(w: int, h: int, f: float) -> Any:
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy = w, h, f, f
    intr.ppx, intr.ppy = (w - 1) / 2, (h - 1) / 2
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    return intr


def color_pattern(i: int) -> np.ndarray:
    """RGB frame i: red = 10 i, green = column, blue = 100."""
    rgb = np.zeros((CH, CW, 3), np.uint8)
    rgb[..., 0] = 10 * i
    rgb[..., 1] = np.arange(CW, dtype=np.uint8)[None, :]
    rgb[..., 2] = 100
    return rgb


def depth_units(i: int) -> np.ndarray:
    """Depth frame i in DEPTH_UNIT_M units: (0.5 + 0.1 i) m everywhere, no data in the top-left 4x4."""
    raw = np.full((DH, DW), 5000 + 1000 * i, np.uint16)
    raw[:4, :4] = 0
    return raw


def record_db3(path: Path, n: int = N_FRAMES, color_format: Any = None, with_depth: bool = True,
               period_s: float = 0.0) -> Path:
    """Record n synthetic frames (color, and depth unless with_depth=False) with librealsense's recorder.

    The file keeps the wall-clock times at which the recorder received the frames (real-time playback
    follows them), so ``period_s`` spaces them out like a camera would.
    """
    color_format = rs.format.rgb8 if color_format is None else color_format
    device = rs.software_device()
    color_sensor = device.add_sensor("Color")

    def stream(kind: Any, uid: int, w: int, h: int, f: float, bpp: int, fmt: Any) -> Any:
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = kind, 0, uid, w, h, 30, bpp, fmt
        vs.intrinsics = _rs_intrinsics(w, h, f)
        return vs

    color_profile = color_sensor.add_video_stream(stream(rs.stream.color, 0, CW, CH, COLOR_F, 3, color_format), True)
    sensors = [(color_sensor, color_profile)]
    if with_depth:
        depth_sensor = device.add_sensor("Depth")
        depth_profile = depth_sensor.add_video_stream(
            stream(rs.stream.depth, 1, DW, DH, DEPTH_F, 2, rs.format.z16), True)
        depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNIT_M)
        identity = rs.extrinsics()
        identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        depth_profile.register_extrinsics_to(color_profile, identity)
        sensors.append((depth_sensor, depth_profile))
    recorder = rs.recorder(str(path), device)
    recorded = recorder.query_sensors()  # the recorder's wrappers of our sensors: starting them records
    for rec_sensor, (_, profile) in zip(recorded, sensors, strict=True):
        rec_sensor.open(profile)
        rec_sensor.start(lambda frame: None)
    keep_alive = []
    for i in range(n):
        color = color_pattern(i)
        if color_format == rs.format.bgr8:
            color = np.ascontiguousarray(color[..., ::-1])
        images = [color, depth_units(i)][: len(sensors)]
        for (sensor, profile), pixels in zip(sensors, images, strict=True):
            frame = rs.software_video_frame()
            bpp = pixels.itemsize * (pixels.shape[2] if pixels.ndim == 3 else 1)
            frame.pixels, frame.bpp, frame.stride = pixels, bpp, pixels.shape[1] * bpp
            frame.timestamp, frame.frame_number = 1000.0 + i * 1000 / 30, i
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.profile = profile.as_video_stream_profile()
            if pixels.dtype == np.uint16:
                frame.depth_units = DEPTH_UNIT_M
            keep_alive.append(pixels)
            sensor.on_video_frame(frame)
        time.sleep(period_s)
    for rec_sensor in recorded:
        rec_sensor.stop()
        rec_sensor.close()
    del recorded, recorder  # releasing the recorder finishes the file
    assert path.is_file()
    return path


@pytest.fixture(scope="module")
def db3(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_db3(tmp_path_factory.mktemp("rs") / "synthetic.db3", period_s=1 / 30)


def playback_cfg(path: Path, **kw: Any) -> CameraConfig:
    kw.setdefault("realtime", False)
    return CameraConfig(source="realsense", path=str(path), **kw)


def test_playback_pixels_depth_intrinsics_and_end(db3: Path) -> None:
    src = open_source(playback_cfg(db3))
    assert isinstance(src, RealSenseSource) and not src.is_open
    with src:
        assert src.intrinsics == Intrinsics(CW, CH, COLOR_F, COLOR_F, (CW - 1) / 2, (CH - 1) / 2)
        assert src.depth_scale_m == pytest.approx(DEPTH_UNIT_M)
        frames = list(src)
        with pytest.raises(EndOfStream):
            src.read()
    assert src.device is None and not src.is_open
    assert len(frames) == N_FRAMES
    for i, frame in enumerate(frames):
        assert frame.seq == i
        assert frame.t_s == pytest.approx(1.0 + i / 30, abs=1e-6)  # recorded timestamps (ms -> s)
        np.testing.assert_array_equal(frame.color, color_pattern(i))
        depth = frame.depth_m
        assert depth is not None and depth.shape == (CH, CW)  # aligned onto the color grid
        # The 4x4 no-data corner of the depth image covers 8x8 color pixels; everything else has the depth.
        assert np.all(np.isnan(depth[:8, :8]))
        valid = np.ones((CH, CW), bool)
        valid[:8, :8] = False
        np.testing.assert_allclose(depth[valid], 0.5 + 0.1 * i, rtol=1e-6)


def test_bgr_recording_becomes_rgb(tmp_path: Path) -> None:
    path = record_db3(tmp_path / "bgr.db3", n=2, color_format=rs.format.bgr8)
    with RealSenseSource(playback_cfg(path)) as src:
        frames = list(src)
    assert len(frames) == 2
    np.testing.assert_array_equal(frames[1].color, color_pattern(1))


def test_color_only_recording_has_no_depth(tmp_path: Path) -> None:
    path = record_db3(tmp_path / "color.db3", n=3, with_depth=False)
    with RealSenseSource(playback_cfg(path)) as src:
        assert src.depth_scale_m is None
        frames = list(src)
    assert [f.depth_m for f in frames] == [None, None, None]
    np.testing.assert_array_equal(frames[2].color, color_pattern(2))


def test_realtime_playback_ends_cleanly(db3: Path) -> None:
    with RealSenseSource(playback_cfg(db3, realtime=True)) as src:
        frames = list(src)
    # Real-time playback may drop frames the reader is late for, but never invents or reorders them.
    assert 1 <= len(frames) <= N_FRAMES
    assert np.all(np.diff([f.t_s for f in frames]) > 0)
    reds = [int(f.color[0, 0, 0]) for f in frames]
    assert reds == sorted(reds) and set(reds) <= {10 * i for i in range(N_FRAMES)}


def test_looping_playback_keeps_time_increasing(db3: Path) -> None:
    with RealSenseSource(playback_cfg(db3, loop=True)) as src:
        frames = [src.read() for _ in range(N_FRAMES + 3)]
    assert np.all(np.diff([f.t_s for f in frames]) > 0)
    assert int(frames[N_FRAMES].color[0, 0, 0]) == 0  # back at the first frame


def test_paused_playback_times_out(db3: Path) -> None:
    # A paused playback device delivers nothing, exactly like a stalled camera. (Real-time, looping: pausing a
    # non-real-time playback can block for seconds inside librealsense.)
    with RealSenseSource(playback_cfg(db3, realtime=True, loop=True, timeout_s=0.3)) as src:
        src.read()
        src.device.as_playback().pause()
        with pytest.raises(CameraTimeoutError, match=r"no frame for 0\.3 s"):
            for _ in range(N_FRAMES):  # frames already queued before the pause still come out
                src.read()
        src.device.as_playback().resume()
        assert src.read().seq <= N_FRAMES


def test_bad_recording_paths(tmp_path: Path) -> None:
    with pytest.raises(CameraError, match="recording not found"):
        RealSenseSource(playback_cfg(tmp_path / "missing.db3")).open()
    junk = tmp_path / "junk.db3"
    junk.write_bytes(b"this is not a rosbag")
    src = RealSenseSource(playback_cfg(junk))
    with pytest.raises(CameraError, match="cannot play"):
        src.open()
    assert not src.is_open
    with pytest.raises(CameraError, match="not open"):
        src.read()


def test_live_without_camera_says_plug_one_in() -> None:
    if len(rs.context().query_devices()) > 0:
        pytest.skip("a RealSense camera is connected")
    src = RealSenseSource(CameraConfig(source="realsense"))
    with pytest.raises(CameraError, match="plug in a RealSense camera"):
        src.open()
    assert not src.is_open


class _FailingImport(importlib.abc.MetaPathFinder):
    def __init__(self, message: str) -> None:
        self.message = message

    def find_spec(self, name: str, path: Any, target: Any = None) -> None:
        if name == "pyrealsense2":
            raise ImportError(self.message)
        return None


def test_missing_pyrealsense2_or_libusb(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # how Python marks a module as absent
    with pytest.raises(DependencyError, match=r"pip install 'camteleop\[realsense\]'"):
        import_pyrealsense2()
    with pytest.raises(DependencyError):
        RealSenseSource(CameraConfig(source="realsense")).open()
    monkeypatch.delitem(sys.modules, "pyrealsense2")
    monkeypatch.setattr(sys, "meta_path", [_FailingImport(
        "libusb-1.0.so.0: cannot open shared object file: No such file or directory"), *sys.meta_path])
    with pytest.raises(DependencyError, match=r"libusb-1\.0-0"):
        import_pyrealsense2()


def test_record_cli_from_realsense_recording(db3: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert main(["record", "--source", "realsense", "--path", str(db3), "--set", "camera.realtime=false",
                 "--out", str(out), "--frames", "10"]) == 0
    with RecordedSource(CameraConfig(source="recorded", path=str(out), realtime=False)) as recorded:
        frames = list(recorded)
    assert len(frames) == N_FRAMES
    np.testing.assert_array_equal(frames[3].color, color_pattern(3))
    assert frames[3].depth_m is not None
    assert np.all(np.isnan(frames[3].depth_m[:8, :8]))
    assert frames[3].depth_m[20, 30] == pytest.approx(0.8)  # stored in mm, read back in metres
