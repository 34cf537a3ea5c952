"""The perception commands end to end: track, demo, bench (tiny), via camteleop.cli.main."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from camteleop.benchmarks.perception import photo_sequence
from camteleop.cameras import RecordingWriter
from camteleop.cli import main
from camteleop.types import RGBDFrame


def test_track_synthetic_prints_one_json_line_per_frame(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["track", "synthetic", "--json", "--max-frames", "25", "--set", "camera.realtime=false"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 25
    records = [json.loads(line) for line in lines]
    assert {"t", "wrist_camera", "wrist_marker", "roll_quat_xyzw", "gesture", "count", "flags", "stage_ms"} <= set(
        records[0])
    assert sum(r["wrist_marker"] is not None for r in records) >= 20
    assert all(r["stage_ms"]["total"] >= 0 for r in records)
    t = [r["t"] for r in records]
    assert t == sorted(t)


def test_track_a_recording_with_real_mediapipe_and_a_video(tmp_path: Path, hand_photos: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    photo = cv2.cvtColor(cv2.imread(str(hand_photos / "four_116292ef.jpg")), cv2.COLOR_BGR2RGB)
    frames = photo_sequence(photo, 6)
    rec = tmp_path / "rec"
    with RecordingWriter(rec, frames[0].intrinsics) as writer:
        for f in frames:
            writer.write(f)
    # A calibration file, so the recording (which has no marker) can be tracked in the marker frame.
    calib = tmp_path / "calib.yaml"
    calib.write_text("camera_T_marker: [[1,0,0,0],[0,-1,0,0.3],[0,0,-1,2.0],[0,0,0,1]]\n"
                     "reprojection_error_px: 0.1\nframes_used: 1\nframes_rejected: 0\nmarker_id: 0\n"
                     "dictionary: DICT_4X4_50\nsize_m: 0.2\ncreated: '2026-12-13T00:00:00'\n")
    video = tmp_path / "track.mp4"
    code = main(["track", str(rec), "--json", "--calibration", str(calib), "--video", str(video),
                 "--set", "camera.realtime=false"])
    assert code == 0
    records = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert len(records) == 6
    assert all(r["flags"]["wrist_detected"] and r["flags"]["hand_detected"] for r in records)
    assert records[-1]["gesture"] == "open_palm" and records[-1]["count"] == 4  # "four": thumb folded
    assert all(abs(r["wrist_depth_m"] - 1.5) < 1e-3 for r in records)
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 6
    cap.release()


def test_track_reports_user_mistakes_without_a_traceback(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    assert main(["track", str(tmp_path / "missing"), "--set", "camera.realtime=false"]) == 2
    assert main(["track", "synthetic", "--set", "tracking.ema_alpha=3"]) == 2
    assert "tracking.ema_alpha" in caplog.text
    bad = tmp_path / "bad.yaml"
    bad.write_text("marker: {size_m: [1, 2}\n")
    assert main(["track", "synthetic", "--config", str(bad)]) == 2
    assert "malformed" in caplog.text


def test_demo_writes_a_report_that_meets_its_goals(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--perception-only", "--out", str(out), "--seed", "3"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["wrist_error_m"]["mean"] < 0.03
    assert report["gesture_accuracy"] >= 0.95
    assert all(report["goals"].values())
    assert (out / "wrist.png").stat().st_size > 10_000
    lines = (out / "observations.jsonl").read_text().splitlines()
    assert len(lines) == report["frames"]


def test_bench_perception_prints_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "perception", "--frames", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    for case in ("pose_hands_concurrent", "pose_hands_sequential", "hands_only", "pose_only", "virtual_operator"):
        assert result[case]["frames"] == 3
        assert result[case]["fps"] > 0
    assert set(result["virtual_operator"]["stage_ms"]) >= {"depth", "filter", "orientation", "gesture"}
    assert isinstance(result["goals"]["non_model_p99_below_1ms"], bool)


def test_photo_sequence_moves_and_keeps_size() -> None:
    img = (np.random.default_rng(0).random((300, 200, 3)) * 255).astype(np.uint8)
    frames = photo_sequence(img, 4)
    assert all(isinstance(f, RGBDFrame) and f.color.shape == (480, 640, 3) for f in frames)
    assert not np.array_equal(frames[0].color, frames[3].color)
