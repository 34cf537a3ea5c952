"""Folder recordings (RecordingWriter -> RecordedSource), the source registry and `camteleop record`."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from camteleop.cameras import (
    EndOfStream,
    FrameSource,
    RecordedSource,
    RecordingWriter,
    open_source,
    register_source,
    registered_sources,
)
from camteleop.cli import main
from camteleop.config import CameraConfig
from camteleop.errors import CameraError, CameraTimeoutError, ConfigError, InvalidInputError
from camteleop.types import Intrinsics, RGBDFrame

W, H = 40, 30
INTR = Intrinsics(W, H, 45.0, 46.0, 19.5, 14.5, (0.1, -0.05, 0.001, 0.002, 0.01))


def make_frame(i: int, depth: bool = True, t_s: float | None = None) -> RGBDFrame:
    """A frame whose pixels encode the index: red = 10 i, green = column, blue = row; depth 0.5 m + i cm."""
    color = np.zeros((H, W, 3), np.uint8)
    color[..., 0] = 10 * i
    color[..., 1] = np.arange(W, dtype=np.uint8)[None, :]
    color[..., 2] = np.arange(H, dtype=np.uint8)[:, None]
    depth_m = None
    if depth:
        depth_m = np.full((H, W), 0.5 + 0.01 * i, np.float32)
        depth_m[:, W // 2:] += np.arange(W - W // 2, dtype=np.float32) * 0.003  # a ramp in mm steps
        depth_m[:3, :3] = np.nan  # no data
    return RGBDFrame(color, depth_m, INTR, i / 30.0 if t_s is None else t_s, i)


def write_recording(folder: Path, n: int = 5, depth: bool = True) -> list[RGBDFrame]:
    frames = [make_frame(i, depth) for i in range(n)]
    with RecordingWriter(folder, INTR) as writer:
        for frame in frames:
            writer.write(frame)
    assert writer.frames_written == n
    return frames


def cfg_for(path: Path | str | None, **kw: object) -> CameraConfig:
    return CameraConfig(source="recorded", path=None if path is None else str(path), realtime=False, **kw)


def read_all(source: FrameSource) -> list[RGBDFrame]:
    with source:
        return list(source)


# -- round trips -----------------------------------------------------------------------------------------


def test_round_trip_png_depth(tmp_path: Path) -> None:
    written = write_recording(tmp_path / "rec")
    assert sorted(p.name for p in (tmp_path / "rec").iterdir()) == ["color", "depth", "intrinsics.json",
                                                                    "timestamps.txt"]
    raw = cv2.imread(str(tmp_path / "rec" / "depth" / "000002.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[10, 0] == 520 and raw[0, 0] == 0  # millimetres, 0 = no data

    src = RecordedSource(cfg_for(tmp_path / "rec"))
    assert not src.is_open
    with src:
        assert src.is_open
        assert src.intrinsics == INTR
        frames = list(src)
        with pytest.raises(EndOfStream):
            src.read()
    assert not src.is_open
    assert len(frames) == len(written)
    for i, (got, want) in enumerate(zip(frames, written, strict=True)):
        assert got.seq == i
        assert got.t_s == want.t_s
        np.testing.assert_array_equal(got.color, want.color)  # PNG is lossless, RGB order kept
        assert got.depth_m is not None and want.depth_m is not None
        np.testing.assert_array_equal(np.isnan(got.depth_m), np.isnan(want.depth_m))
        np.testing.assert_allclose(got.depth_m, want.depth_m, atol=0.0005, equal_nan=True)  # mm resolution


def test_npy_depth_in_metres_and_color_only(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    write_recording(rec, n=3, depth=False)
    assert not (rec / "depth").exists()
    frames = read_all(RecordedSource(cfg_for(rec)))
    assert [f.depth_m for f in frames] == [None, None, None]

    (rec / "depth").mkdir()
    truth = []
    for i in range(3):
        d = np.linspace(0.3, 2.0 + i, W * H, dtype=np.float32).reshape(H, W)
        d[5, 5] = 0.0  # zero -> NaN
        np.save(rec / "depth" / f"{i:06d}.npy", d)
        truth.append(d)
    frames = read_all(RecordedSource(cfg_for(rec)))
    for frame, d in zip(frames, truth, strict=True):
        assert frame.depth_m is not None
        assert np.isnan(frame.depth_m[5, 5])
        mask = np.ones_like(d, bool)
        mask[5, 5] = False
        np.testing.assert_array_equal(frame.depth_m[mask], d[mask])


def test_depth_scale_applies_to_png_depth(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    write_recording(rec, n=2)  # depth PNGs in mm
    frames = read_all(RecordedSource(cfg_for(rec, depth_scale_m=0.0001)))  # read as 0.1 mm units
    assert frames[1].depth_m is not None
    assert frames[1].depth_m[10, 0] == pytest.approx(0.051, abs=1e-6)


def write_video(path: Path, n: int, fps: float = 25.0, fourcc: str = "mp4v") -> list[np.ndarray]:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (W * 4, H * 4))
    assert writer.isOpened(), f"OpenCV cannot write {fourcc} here"
    frames = []
    for i in range(n):
        rgb = np.zeros((H * 4, W * 4, 3), np.uint8)
        rgb[..., 0] = 200  # strong red, weak blue: a BGR/RGB swap would show
        rgb[..., 2] = 30
        rgb[:, : (i + 1) * 10, 1] = 160
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        frames.append(rgb)
    writer.release()
    return frames


def test_folder_with_color_video_and_depth(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    rec.mkdir()
    truth = write_video(rec / "color.mp4", n=6)
    intr = Intrinsics.from_fov(W * 4, H * 4, 70.0)
    intr.save(rec / "intrinsics.json")
    (rec / "depth").mkdir()
    for i in range(6):
        cv2.imwrite(str(rec / "depth" / f"{i:06d}.png"), np.full((H * 4, W * 4), 1000 + i, np.uint16))
    frames = read_all(RecordedSource(cfg_for(rec)))
    assert len(frames) == 6
    for i, (frame, rgb) in enumerate(zip(frames, truth, strict=True)):
        assert frame.intrinsics == intr
        assert frame.t_s == pytest.approx(i / 25.0)  # no timestamps.txt: index / the video's fps
        assert np.abs(frame.color.astype(int) - rgb).mean() < 6  # lossy codec
        assert frame.color[..., 0].mean() > 150 and frame.color[..., 2].mean() < 80
        assert frame.depth_m is not None
        assert frame.depth_m[0, 0] == pytest.approx(1.0 + 0.001 * i)


def test_bare_video_file_guesses_intrinsics(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    video = tmp_path / "clip.avi"
    write_video(video, n=4, fps=10.0, fourcc="MJPG")
    with caplog.at_level(logging.WARNING):
        frames = read_all(RecordedSource(cfg_for(video)))
    assert "no intrinsics file" in caplog.text
    assert len(frames) == 4
    assert frames[0].depth_m is None
    assert frames[0].intrinsics == Intrinsics.from_fov(W * 4, H * 4, 60.0)
    assert [f.t_s for f in frames] == pytest.approx([0.0, 0.1, 0.2, 0.3])


def test_loop_keeps_time_increasing(tmp_path: Path) -> None:
    write_recording(tmp_path / "rec", n=3)
    with RecordedSource(cfg_for(tmp_path / "rec", loop=True)) as src:
        frames = [src.read() for _ in range(8)]
    assert [f.seq for f in frames] == list(range(8))
    assert [int(f.color[0, 0, 0]) for f in frames] == [0, 10, 20, 0, 10, 20, 0, 10]
    t = np.array([f.t_s for f in frames])
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(np.diff(t), 1 / 30.0, atol=1e-9)


def test_loop_on_video(tmp_path: Path) -> None:
    write_video(tmp_path / "clip.avi", n=3, fourcc="MJPG")
    with RecordedSource(cfg_for(tmp_path / "clip.avi", loop=True)) as src:
        frames = [src.read() for _ in range(7)]
    green_width = [int((f.color[0, :, 1] > 80).sum()) for f in frames]
    assert green_width[:3] == green_width[3:6]  # the second pass shows the same frames
    assert np.all(np.diff([f.t_s for f in frames]) > 0)


def test_realtime_pacing_reads_every_frame_in_order(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    with RecordingWriter(rec) as writer:  # intrinsics taken from the first frame
        for i in range(4):
            writer.write(make_frame(i, t_s=100.0 + 0.01 * i))
    cfg = CameraConfig(source="recorded", path=str(rec), realtime=True)
    frames = read_all(RecordedSource(cfg))
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert [f.t_s for f in frames] == pytest.approx([100.0, 100.01, 100.02, 100.03])
    assert [int(f.color[0, 0, 0]) for f in frames] == [0, 10, 20, 30]


# -- bad inputs ------------------------------------------------------------------------------------------


def test_missing_path_and_folder(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"camera\.path"):
        RecordedSource(cfg_for(None)).open()
    with pytest.raises(CameraError, match="recording not found"):
        RecordedSource(cfg_for(tmp_path / "nope")).open()
    (tmp_path / "empty").mkdir()
    with pytest.raises(CameraError, match="neither"):
        RecordedSource(cfg_for(tmp_path / "empty")).open()
    (tmp_path / "empty" / "color").mkdir()
    with pytest.raises(CameraError, match=r"no \.png"):
        RecordedSource(cfg_for(tmp_path / "empty")).open()


def test_missing_and_malformed_intrinsics(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    write_recording(rec, n=2)
    (rec / "intrinsics.json").unlink()
    src = RecordedSource(cfg_for(rec))
    with pytest.raises(CameraError, match=r"no intrinsics\.json"):
        src.open()
    assert not src.is_open
    (rec / "intrinsics.json").write_text("{not json")
    with pytest.raises(InvalidInputError, match="not valid JSON"):
        RecordedSource(cfg_for(rec)).open()
    (rec / "intrinsics.json").write_text(json.dumps({"width": W, "height": H, "fx": 40.0}))
    with pytest.raises(InvalidInputError, match="missing field"):
        RecordedSource(cfg_for(rec)).open()
    # An explicit intrinsics file overrides the folder's.
    INTR.save(tmp_path / "good.json")
    assert len(read_all(RecordedSource(cfg_for(rec, intrinsics_file=str(tmp_path / "good.json"))))) == 2


def test_intrinsics_size_must_match_frames(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    write_recording(rec, n=2)
    Intrinsics(W * 2, H * 2, 45.0, 45.0, W, H).save(rec / "intrinsics.json")
    with RecordedSource(cfg_for(rec)) as src, pytest.raises(InvalidInputError, match="40x30 but the intrinsics"):
        src.read()


def test_depth_size_mismatch_and_missing_depth(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    write_recording(rec, n=3)
    cv2.imwrite(str(rec / "depth" / "000001.png"), np.full((H, W + 2), 700, np.uint16))
    with RecordedSource(cfg_for(rec)) as src:
        src.read()
        with pytest.raises(InvalidInputError, match="depth must be aligned"):
            src.read()
    cv2.imwrite(str(rec / "depth" / "000001.png"), np.full((H, W), 70, np.uint8))
    with RecordedSource(cfg_for(rec)) as src:
        src.read()
        with pytest.raises(InvalidInputError, match="16-bit"):
            src.read()
    (rec / "depth" / "000002.png").unlink()
    with pytest.raises(InvalidInputError, match="lacks depth for 1 of 3 frames"):
        RecordedSource(cfg_for(rec)).open()


def test_bad_timestamps(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    write_recording(rec, n=3)
    (rec / "timestamps.txt").write_text("0.0\n0.1\n")
    with pytest.raises(InvalidInputError, match="2 times for 3 frames"):
        RecordedSource(cfg_for(rec)).open()
    (rec / "timestamps.txt").write_text("0.0\nsoon\n0.2\n")
    with pytest.raises(InvalidInputError, match=r"timestamps\.txt:2"):
        RecordedSource(cfg_for(rec)).open()
    (rec / "timestamps.txt").write_text("0.0\n0.2\n0.1\n")
    with pytest.raises(InvalidInputError, match="non-decreasing"):
        RecordedSource(cfg_for(rec)).open()


def test_corrupt_color_frame(tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    write_recording(rec, n=2)
    (rec / "color" / "000001.png").write_bytes(b"not a png")
    with RecordedSource(cfg_for(rec)) as src:
        src.read()
        with pytest.raises(InvalidInputError, match="cannot read color frame"):
            src.read()


def test_reading_a_closed_source(tmp_path: Path) -> None:
    write_recording(tmp_path / "rec", n=2)
    src = RecordedSource(cfg_for(tmp_path / "rec"))
    with pytest.raises(CameraError, match="not open"):
        src.read()
    with pytest.raises(CameraError, match="only after open"):
        _ = src.intrinsics
    src.open()
    src.read()
    src.close()
    src.close()  # twice is fine
    with pytest.raises(CameraError, match="not open"):
        src.read()
    src.open()  # reopening starts from the beginning
    assert src.read().seq == 0
    assert int(src.read().color[0, 0, 0]) == 10
    src.close()


def test_writer_rejects_inconsistent_frames(tmp_path: Path) -> None:
    write_recording(tmp_path / "rec", n=1)
    with pytest.raises(InvalidInputError, match="already holds a recording"):
        RecordingWriter(tmp_path / "rec")
    with RecordingWriter(tmp_path / "w", INTR) as writer:
        writer.write(make_frame(0, t_s=1.0))
        other = RGBDFrame(make_frame(1).color, None, Intrinsics(W, H, 10, 10, 1, 1), 2.0, 1)
        with pytest.raises(InvalidInputError, match="intrinsics"):
            writer.write(other)
        with pytest.raises(InvalidInputError, match="depth is missing"):
            writer.write(make_frame(1, depth=False, t_s=2.0))
        with pytest.raises(InvalidInputError, match="before the previous"):
            writer.write(make_frame(1, t_s=0.5))
        writer.write(make_frame(1, t_s=2.0))
    with pytest.raises(InvalidInputError, match="closed"):
        writer.write(make_frame(2, t_s=3.0))
    assert (tmp_path / "w" / "timestamps.txt").read_text().split() == ["1.0", "2.0"]


def test_writer_drops_unrepresentable_depth(tmp_path: Path) -> None:
    frame = make_frame(0)
    assert frame.depth_m is not None
    depth = frame.depth_m.copy()
    depth[4, 4] = 70.0  # beyond 65.535 m: stored as "no data", never clipped to a wrong value
    with RecordingWriter(tmp_path / "w") as writer:
        writer.write(RGBDFrame(frame.color, depth, INTR, 0.0, 0))
    (got,) = read_all(RecordedSource(cfg_for(tmp_path / "w")))
    assert got.depth_m is not None and np.isnan(got.depth_m[4, 4]) and got.depth_m[4, 5] == pytest.approx(0.5)


# -- registry --------------------------------------------------------------------------------------------


class CountingSource(FrameSource):
    """A test-only source: frames whose red channel is the sequence number, ending after cfg.fps frames."""

    def _open(self) -> Intrinsics:
        return INTR

    def _read(self) -> RGBDFrame:
        if self.seq >= self.cfg.fps:
            raise EndOfStream("done")
        if self.cfg.timeout_s > 30:
            raise CameraTimeoutError("stalled on purpose")
        color = np.full((H, W, 3), self.seq, np.uint8)
        return RGBDFrame(color, None, INTR, self.seq * 0.1, self.seq)

    def _close(self) -> None:
        pass


def forced_source(name: str, **kw: object) -> CameraConfig:
    cfg = CameraConfig(**kw)  # type: ignore[arg-type]
    object.__setattr__(cfg, "source", name)  # bypass the config's choices to reach the registry itself
    return cfg


def test_registry_builds_unopened_sources(tmp_path: Path) -> None:
    assert {"recorded", "realsense", "webcam"} <= set(registered_sources())
    write_recording(tmp_path / "rec", n=2)
    src = open_source(cfg_for(tmp_path / "rec"))
    assert isinstance(src, RecordedSource) and not src.is_open
    register_source("test-counting", CountingSource)
    register_source("test-counting", CountingSource)  # same factory again: fine
    with pytest.raises(ConfigError, match="already registered"):
        register_source("test-counting", RecordedSource)
    with pytest.raises(ConfigError, match="non-empty"):
        register_source(" ", CountingSource)
    with open_source(forced_source("test-counting", fps=3)) as counting:
        assert [int(f.color[0, 0, 0]) for f in counting] == [0, 1, 2]
    with open_source(forced_source("test-counting", timeout_s=40.0)) as stalled, pytest.raises(CameraTimeoutError):
        list(stalled)  # iteration stops at the end of a stream, not on a timeout


def test_registry_unknown_name_lists_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"no frame source named 'no_such_cam'.*known: .*realsense, recorded.*webcam"):
        open_source(forced_source("no_such_cam"))
    with pytest.raises(ConfigError, match="not allowed"):
        CameraConfig(source="no_such_cam")


# -- camteleop record ------------------------------------------------------------------------------------


def test_record_cli_copies_a_recording(tmp_path: Path) -> None:
    written = write_recording(tmp_path / "src", n=5)
    out = tmp_path / "out"
    rc = main(["record", "--source", "recorded", "--path", str(tmp_path / "src"), "--set", "camera.realtime=false",
               "--out", str(out), "--frames", "3"])
    assert rc == 0
    frames = read_all(RecordedSource(cfg_for(out)))
    assert len(frames) == 3
    for got, want in zip(frames, written[:3], strict=True):
        np.testing.assert_array_equal(got.color, want.color)
        np.testing.assert_allclose(got.depth_m, want.depth_m, atol=0.0005, equal_nan=True)  # type: ignore[arg-type]
        assert got.t_s == want.t_s
    # Asking for more frames than the source has records what there is.
    assert main(["record", "--path", str(tmp_path / "src"), "--source", "recorded", "--out", str(tmp_path / "all"),
                 "--set", "camera.realtime=false", "--frames", "50"]) == 0
    assert len(list((tmp_path / "all" / "color").iterdir())) == 5


def test_record_cli_config_file_and_errors(tmp_path: Path) -> None:
    write_recording(tmp_path / "src", n=2)
    config = tmp_path / "cam.yaml"
    config.write_text(f"camera:\n  source: recorded\n  path: {tmp_path / 'src'}\n  realtime: false\n")
    assert main(["record", "--config", str(config), "--out", str(tmp_path / "o1"), "--frames", "2"]) == 0
    assert (tmp_path / "o1" / "color" / "000001.png").is_file()
    # User mistakes end as exit code 2 with a logged message, not a traceback.
    assert main(["record", "--config", str(config), "--out", str(tmp_path / "o1"), "--frames", "1"]) == 2
    assert main(["record", "--source", "recorded", "--path", str(tmp_path / "missing"),
                 "--out", str(tmp_path / "o2")]) == 2
    assert main(["record", "--source", "bogus", "--out", str(tmp_path / "o3")]) == 2
    assert main(["record", "--config", str(config), "--out", str(tmp_path / "o4"), "--frames", "0"]) == 2

