"""ArUco camera-to-marker calibration on markers rendered into real photos at known poses."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from numpy.typing import NDArray
from skimage import data

from camteleop.cli import main
from camteleop.config import MarkerConfig
from camteleop.errors import (
    CalibrationError,
    CameraError,
    CameraTimeoutError,
    InvalidInputError,
    MarkerNotFoundError,
)
from camteleop.geometry import Pose, rotation_angle_rad, rotation_from_rotvec
from camteleop.perception.calibration import (
    ArucoCalibrator,
    Calibration,
    marker_corners_m,
    render_marker,
)
from camteleop.types import Intrinsics, RGBDFrame

# A D435-like 640x480 color camera; the principal point is off-centre on purpose.
K = Intrinsics(640, 480, 615.3, 615.9, 322.4, 237.8)
FACING = np.diag([1.0, -1.0, -1.0])  # marker facing the camera squarely, upright


def marker_pose(t_m: tuple[float, float, float], tilt_x_deg: float = 0.0, tilt_y_deg: float = 0.0,
                spin_deg: float = 0.0) -> Pose:
    """camera_T_marker for a marker at t_m, tilted about its own x then y axis, spun about its normal."""
    r = (FACING @ rotation_from_rotvec([math.radians(tilt_x_deg), 0, 0])
         @ rotation_from_rotvec([0, math.radians(tilt_y_deg), 0])
         @ rotation_from_rotvec([0, 0, math.radians(spin_deg)]))
    return Pose(r, t_m)


def photo(name: str) -> NDArray[np.uint8]:
    if name == "noise":
        return np.random.default_rng(7).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    image = {"astronaut": data.astronaut, "coffee": data.coffee}[name]()
    return cv2.resize(image, (640, 480), interpolation=cv2.INTER_AREA)


def camera_shot(image: NDArray[np.uint8], rng: np.random.Generator, blur_px: float = 0.8,
                noise: float = 3.0) -> NDArray[np.uint8]:
    """What a real camera adds: optical blur and sensor noise."""
    blurred = cv2.GaussianBlur(image.astype(np.float32), (0, 0), blur_px)
    return np.clip(blurred + rng.normal(0.0, noise, image.shape), 0, 255).astype(np.uint8)


def shots(pose: Pose, n: int, seed: int, background: str = "astronaut", **render: object) -> list[NDArray[np.uint8]]:
    clean = render_marker(photo(background), K, pose, **render)  # type: ignore[arg-type]
    rng = np.random.default_rng(seed)
    return [camera_shot(clean, rng) for _ in range(n)]


def pose_error(a: Pose, b: Pose) -> tuple[float, float]:
    """(translation error in mm, rotation error in degrees)."""
    return (float(np.linalg.norm(a.translation - b.translation)) * 1000.0,
            math.degrees(rotation_angle_rad(a.rotation, b.rotation)))


POSES = {
    "near-face-on-0.5m": (marker_pose((0.02, -0.01, 0.5), tilt_x_deg=8, spin_deg=10), "astronaut"),
    "tilt30-0.8m": (marker_pose((0.08, -0.05, 0.8), tilt_x_deg=30, spin_deg=-20), "coffee"),
    "tilt45-1.0m-offaxis": (marker_pose((-0.22, 0.12, 1.0), tilt_y_deg=45, spin_deg=95), "noise"),
    "tilt60-0.7m": (marker_pose((0.1, 0.05, 0.7), tilt_x_deg=40, tilt_y_deg=45), "astronaut"),
    "distant-tilt35-1.5m": (marker_pose((0.3, -0.2, 1.5), tilt_x_deg=35, spin_deg=170), "coffee"),
    "distant-face-on-1.5m": (marker_pose((0.0, 0.05, 1.5), tilt_y_deg=5, spin_deg=-60), "astronaut"),
}


@pytest.mark.parametrize("name", list(POSES))
def test_calibration_recovers_known_pose(name: str) -> None:
    truth, background = POSES[name]
    calibrator = ArucoCalibrator(MarkerConfig(), K)
    calibration = calibrator.calibrate(shots(truth, 5, seed=len(name), background=background))
    t_err_mm, r_err_deg = pose_error(calibration.camera_T_marker, truth)
    assert t_err_mm < 5.0, f"{name}: translation off by {t_err_mm:.2f} mm"
    assert r_err_deg < 1.0, f"{name}: rotation off by {r_err_deg:.3f} deg"
    assert calibration.frames_used == 5 and calibration.frames_rejected == 0
    assert 0.0 <= calibration.reprojection_error_px < 0.5
    assert (calibration.marker_id, calibration.dictionary, calibration.size_m) == (0, "DICT_4X4_50", 0.20)


@pytest.mark.parametrize("name", ["tilt30-0.8m", "tilt45-1.0m-offaxis", "distant-tilt35-1.5m"])
def test_detected_corners_match_the_projected_marker(name: str) -> None:
    # Same frame convention in render and detection: corner i of the detector is corner i of marker_corners_m.
    truth, background = POSES[name]
    image = render_marker(photo(background), K, truth)
    obs = ArucoCalibrator(MarkerConfig(), K).detect(image)
    p_camera = truth.apply(marker_corners_m(0.20))
    expected_px = K.project(p_camera)
    assert np.max(np.linalg.norm(obs.corners_px - expected_px, axis=1)) < 0.15
    t_err_mm, r_err_deg = pose_error(obs.camera_T_marker, truth)
    assert t_err_mm < 2.0 and r_err_deg < 0.3
    assert not obs.corners_px.flags.writeable


def test_single_noisy_frame_is_close_and_reports_small_reprojection_error() -> None:
    truth = marker_pose((0.05, 0.0, 0.9), tilt_x_deg=25, tilt_y_deg=-20)
    obs = ArucoCalibrator(MarkerConfig(), K).detect(shots(truth, 1, seed=3)[0])
    t_err_mm, r_err_deg = pose_error(obs.camera_T_marker, truth)
    assert t_err_mm < 5.0 and r_err_deg < 1.0
    assert obs.reprojection_error_px < 0.5


def test_other_sizes_ids_and_dictionaries() -> None:
    truth = marker_pose((-0.05, 0.03, 0.6), tilt_y_deg=30)
    marker = MarkerConfig(dictionary="DICT_6X6_250", marker_id=123, size_m=0.1)
    image = render_marker(photo("coffee"), K, truth, dictionary="DICT_6X6_250", marker_id=123, size_m=0.1)
    obs = ArucoCalibrator(marker, K).detect(image)
    t_err_mm, r_err_deg = pose_error(obs.camera_T_marker, truth)
    assert t_err_mm < 2.0 and r_err_deg < 0.5


def test_lens_distortion_is_modelled() -> None:
    distorted = Intrinsics(640, 480, K.fx, K.fy, K.cx, K.cy, (-0.12, 0.05, 0.001, -0.001, 0.0))
    truth = marker_pose((0.25, 0.15, 1.0), tilt_x_deg=30, spin_deg=10)
    frames = [camera_shot(render_marker(photo("coffee"), distorted, truth), np.random.default_rng(i)) for i in range(3)]
    calibration = ArucoCalibrator(MarkerConfig(), distorted).calibrate(frames)
    t_err_mm, r_err_deg = pose_error(calibration.camera_T_marker, truth)
    assert t_err_mm < 2.0 and r_err_deg < 0.5
    # The same images read as an undistorted camera land centimetres off: the coefficients are really used.
    assert pose_error(ArucoCalibrator(MarkerConfig(), K).calibrate(frames).camera_T_marker, truth)[0] > 10.0


@pytest.mark.parametrize("z_m", [0.8, 1.5])
def test_a_marker_cut_by_the_image_border_is_refused(z_m: float) -> None:
    for left_px in (2, 6, 10):  # where the marker's left edge would be, tilted 20 deg
        x_m = 0.1 + (left_px - K.cx) * z_m / K.fx
        image = render_marker(photo("coffee"), K, marker_pose((x_m, 0.0, z_m), tilt_y_deg=20))
        with pytest.raises(CalibrationError):  # not found, or "touches the image border": never a wrong pose
            ArucoCalibrator(MarkerConfig(), K).detect(image)


def test_wrong_id_names_the_ids_seen_and_the_configured_one() -> None:
    image = render_marker(photo("astronaut"), K, marker_pose((0, 0, 0.7), tilt_x_deg=20), marker_id=7)
    with pytest.raises(MarkerNotFoundError, match=r"marker id 0 .*id\(s\) \[7\]"):
        ArucoCalibrator(MarkerConfig(marker_id=0), K).detect(image)


@pytest.mark.parametrize("background", ["astronaut", "coffee", "noise"])
def test_no_marker_says_so_with_hints(background: str) -> None:
    with pytest.raises(MarkerNotFoundError, match="no ArUco marker found") as info:
        ArucoCalibrator(MarkerConfig(), K).detect(photo(background))
    assert "lighting" in str(info.value) and "dictionary" in str(info.value)


def test_only_the_configured_id_counts() -> None:
    truth = marker_pose((0.15, 0.0, 0.9), tilt_y_deg=-30)
    image = render_marker(photo("coffee"), K, marker_pose((-0.2, 0.0, 0.8), tilt_y_deg=20), marker_id=3)
    image = render_marker(image, K, truth, marker_id=11)
    obs = ArucoCalibrator(MarkerConfig(marker_id=11), K).detect(image)
    assert pose_error(obs.camera_T_marker, truth)[0] < 2.0


def test_two_copies_of_the_marker_are_refused() -> None:
    image = render_marker(photo("coffee"), K, marker_pose((-0.2, 0.0, 0.8)))
    image = render_marker(image, K, marker_pose((0.2, 0.0, 0.8)))
    with pytest.raises(CalibrationError, match="appears 2 times") as info:
        ArucoCalibrator(MarkerConfig(), K).detect(image)
    assert not isinstance(info.value, MarkerNotFoundError)


@pytest.mark.parametrize("bad", [np.zeros((480, 640), np.float32), np.zeros((240, 320, 3), np.uint8),
                                 np.zeros((480, 640, 4), np.uint8)])
def test_bad_images_are_clear_errors(bad: NDArray[np.generic]) -> None:
    with pytest.raises(InvalidInputError):
        ArucoCalibrator(MarkerConfig(), K).detect(bad)  # type: ignore[arg-type]


def test_render_rejects_a_marker_behind_the_camera_and_unknown_ids() -> None:
    with pytest.raises(InvalidInputError, match="behind the camera"):
        render_marker(photo("noise"), K, marker_pose((0, 0, -0.5)))
    with pytest.raises(InvalidInputError, match="not in DICT_4X4_50"):
        render_marker(photo("noise"), K, marker_pose((0, 0, 0.5)), marker_id=50)


def test_outlier_frames_are_rejected() -> None:
    truth = marker_pose((0.05, -0.02, 0.9), tilt_x_deg=35, spin_deg=15)
    moved = marker_pose((0.15, -0.02, 0.95), tilt_x_deg=35, spin_deg=15)  # 10 cm away
    turned = marker_pose((0.05, -0.02, 0.9), tilt_x_deg=50, spin_deg=15)  # same place, 15 deg more tilt
    frames = shots(truth, 3, seed=1) + shots(moved, 2, seed=2) + shots(truth, 3, seed=3) + shots(turned, 1, seed=4)
    frames.append(photo("astronaut"))  # no marker at all
    calibration = ArucoCalibrator(MarkerConfig(), K).calibrate(frames)
    assert (calibration.frames_used, calibration.frames_rejected) == (6, 4)
    t_err_mm, r_err_deg = pose_error(calibration.camera_T_marker, truth)
    assert t_err_mm < 5.0 and r_err_deg < 1.0


def test_frames_with_high_reprojection_error_are_rejected() -> None:
    truth = marker_pose((0.05, 0.02, 0.8), spin_deg=17)
    # A frame from a camera with 20 % taller pixels: no square under K projects to that quadrilateral.
    stretched = Intrinsics(K.width, K.height, K.fx, 1.2 * K.fy, K.cx, K.cy)
    bad = render_marker(photo("coffee"), stretched, truth)
    calibrator = ArucoCalibrator(MarkerConfig(max_reprojection_px=1.0), K)
    assert calibrator.detect(bad).reprojection_error_px > 1.0
    calibration = calibrator.calibrate([*shots(truth, 3, seed=5, background="coffee"), bad])
    assert (calibration.frames_used, calibration.frames_rejected) == (3, 1)
    assert pose_error(calibration.camera_T_marker, truth)[0] < 5.0
    with pytest.raises(CalibrationError, match="reprojection error above"):
        calibrator.calibrate([bad, bad])


def test_no_usable_frame_says_why() -> None:
    calibrator = ArucoCalibrator(MarkerConfig(), K)
    with pytest.raises(MarkerNotFoundError, match="in all 2 frame"):
        calibrator.calibrate([photo("astronaut"), photo("coffee")])
    with pytest.raises(CalibrationError, match="no images"):
        calibrator.calibrate([])
    a = shots(marker_pose((0.0, 0.0, 0.8)), 1, seed=1)[0]
    b = shots(marker_pose((0.2, 0.0, 0.8)), 1, seed=2)[0]
    with pytest.raises(CalibrationError, match="disagree"):
        calibrator.calibrate([a, b])


def _calibration(truth: Pose | None = None) -> Calibration:
    truth = truth or marker_pose((0.05, -0.02, 0.9), tilt_x_deg=35, spin_deg=15)
    return ArucoCalibrator(MarkerConfig(), K).calibrate(shots(truth, 3, seed=11))


def test_save_load_round_trip(tmp_path: Path) -> None:
    calibration = _calibration()
    path = tmp_path / "calib.yaml"
    calibration.save(path)
    raw = yaml.safe_load(path.read_text())
    assert np.array(raw["camera_T_marker"]).shape == (4, 4)  # nested lists
    loaded = Calibration.load(path)
    np.testing.assert_allclose(loaded.camera_T_marker.matrix, calibration.camera_T_marker.matrix, atol=1e-12)
    for name in ("reprojection_error_px", "frames_used", "frames_rejected", "marker_id", "dictionary", "size_m",
                 "created"):
        assert getattr(loaded, name) == getattr(calibration, name)


GOOD = {"camera_T_marker": np.eye(4).tolist(), "reprojection_error_px": 0.1, "frames_used": 3, "frames_rejected": 0,
        "marker_id": 0, "dictionary": "DICT_4X4_50", "size_m": 0.2, "created": "2025-01-01T00:00:00+00:00"}


@pytest.mark.parametrize(("text", "problem"), [
    (None, "not found"),
    ("camera_T_marker: [1, 2\n  nope: ]", "not valid YAML"),
    ("- just\n- a list\n", "expected a mapping"),
    (yaml.safe_dump({k: v for k, v in GOOD.items() if k != "size_m"}), r"missing field\(s\) \['size_m'\]"),
    (yaml.safe_dump({**GOOD, "camera_T_marker": np.eye(3).tolist()}), "4x4 rigid transform"),
    (yaml.safe_dump({**GOOD, "camera_T_marker": (2 * np.eye(4)).tolist()}), "4x4 rigid transform"),
    (yaml.safe_dump({**GOOD, "camera_T_marker": [["a"] * 4] * 4}), "4x4 list of numbers"),
    (yaml.safe_dump({**GOOD, "frames_used": "three"}), "frames_used must be a int"),
])
def test_malformed_calibration_file(tmp_path: Path, text: str | None, problem: str) -> None:
    path = tmp_path / "broken.yaml"
    if text is not None:
        path.write_text(text)
    with pytest.raises(CalibrationError, match=problem) as info:
        Calibration.load(path)
    assert str(path) in str(info.value)


def test_recheck_flags_a_moved_camera_and_not_an_unmoved_one(caplog: pytest.LogCaptureFixture) -> None:
    truth = marker_pose((0.05, -0.02, 0.9), tilt_x_deg=35, spin_deg=15)
    calibration = _calibration(truth)
    calibrator = ArucoCalibrator(MarkerConfig(), K)
    with caplog.at_level(logging.WARNING, logger="camteleop.perception.calibration"):
        same = calibrator.recheck(calibration, shots(truth, 1, seed=99)[0])
    assert not same.moved and same.shift_m < 0.005 and same.angle_deg < 0.5
    assert not caplog.records

    # The camera turned 4 degrees about its own centre: the marker appears shifted and rotated.
    turned_camera = Pose(rotation_from_rotvec([0, math.radians(4), 0]), np.zeros(3)) @ truth
    with caplog.at_level(logging.WARNING, logger="camteleop.perception.calibration"):
        check = calibrator.recheck(calibration, shots(turned_camera, 1, seed=98)[0])
    assert check.moved and check.angle_deg == pytest.approx(4.0, abs=0.5)
    assert check.shift_m == pytest.approx(0.9 * math.radians(4), rel=0.2)
    assert any("re-calibrate" in r.getMessage() for r in caplog.records)

    slid = marker_pose((0.08, -0.02, 0.9), tilt_x_deg=35, spin_deg=15)  # 3 cm sideways, same orientation
    check = calibrator.recheck(calibration, shots(slid, 1, seed=97)[0])
    assert check.moved and check.shift_m == pytest.approx(0.03, abs=0.005) and check.angle_deg < 0.5


def test_recheck_refuses_a_calibration_of_another_marker() -> None:
    calibration = _calibration()
    with pytest.raises(CalibrationError, match="configured marker is id 4"):
        ArucoCalibrator(MarkerConfig(marker_id=4), K).recheck(calibration, photo("coffee"))


class FakeSource:
    """A stand-in frame source that fails on cue: plays images, raises the given errors at given reads."""

    def __init__(self, images: list[NDArray[np.uint8]], errors: dict[int, Exception] | None = None) -> None:
        self.images, self.errors, self.reads = images, errors or {}, 0

    def read(self) -> RGBDFrame:
        i = self.reads
        self.reads += 1
        if i in self.errors:
            raise self.errors[i]
        if not self.images:
            raise CameraTimeoutError("no frame within 1.0 s")
        return RGBDFrame(self.images[i % len(self.images)], None, K, t_s=i / 30.0, seq=i)


def test_calibrate_from_source_skips_timeouts() -> None:
    truth = marker_pose((0.0, 0.05, 1.1), tilt_x_deg=30)
    source = FakeSource(shots(truth, 4, seed=21), {1: CameraTimeoutError("stalled"), 2: CameraTimeoutError("x")})
    calibration = ArucoCalibrator(MarkerConfig(), K).calibrate_from_source(source, n_frames=4)
    assert calibration.frames_used == 4 and source.reads == 6
    assert pose_error(calibration.camera_T_marker, truth)[0] < 5.0


def test_calibrate_from_source_gives_up_and_propagates_camera_errors() -> None:
    calibrator = ArucoCalibrator(MarkerConfig(), K)
    dead = FakeSource([])
    with pytest.raises(CalibrationError, match=r"7 timeout\(s\) in 7 read\(s\)"):
        calibrator.calibrate_from_source(dead, n_frames=1)
    assert dead.reads == 7
    with pytest.raises(CameraError, match="unplugged"):
        calibrator.calibrate_from_source(FakeSource([photo("coffee")], {0: CameraError("unplugged")}), 3)


# --- CLI -------------------------------------------------------------------------------------------------


def _write_scene(tmp_path: Path, truth: Pose, n: int, **render: object) -> tuple[list[str], str]:
    paths = []
    for i, image in enumerate(shots(truth, n, seed=30, background="coffee", **render)):
        path = tmp_path / f"shot{i}.png"
        assert cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        paths.append(str(path))
    k_path = tmp_path / "K.json"
    K.save(k_path)
    return paths, str(k_path)


def test_cli_json_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truth = marker_pose((-0.06, 0.04, 1.2), tilt_x_deg=40, spin_deg=30)
    images, k_path = _write_scene(tmp_path, truth, 3, dictionary="DICT_5X5_100", marker_id=42, size_m=0.15)
    out = tmp_path / "calib.yaml"
    args = ["calibrate", *[arg for p in images for arg in ("--image", p)], "--intrinsics", k_path,
            "--marker-size", "0.15", "--dictionary", "DICT_5X5_100", "--marker-id", "42", "--out", str(out), "--json"]
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames_used"] == 3 and result["frames_rejected"] == 0 and result["marker_id"] == 42
    assert result["reprojection_error_px"] < 0.5
    t_err_mm, r_err_deg = pose_error(Pose.from_matrix(result["camera_T_marker"]), truth)
    assert t_err_mm < 5.0 and r_err_deg < 1.0
    np.testing.assert_allclose(Calibration.load(out).camera_T_marker.matrix, result["camera_T_marker"], atol=1e-9)


def test_cli_summary_with_config_and_overrides(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truth = marker_pose((0.1, 0.0, 0.7), tilt_y_deg=35)
    images, k_path = _write_scene(tmp_path, truth, 2, marker_id=9, size_m=0.1)
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("marker:\n  size_m: 0.1\n  marker_id: 3\n")
    assert main(["calibrate", "--image", images[0], "--image", images[1], "--intrinsics", k_path,
                 "--config", str(cfg), "--set", "marker.marker_id=9"]) == 0
    text = capsys.readouterr().out
    assert "marker 9 (DICT_4X4_50, 0.100 m) at 0.707 m, tilted 43.1 deg" in text and "2 frame(s) used" in text
    assert "camera_T_marker" in text


def test_cli_errors_exit_2(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    images, k_path = _write_scene(tmp_path, marker_pose((0.0, 0.0, 0.8)), 1, marker_id=5)
    assert main(["calibrate", "--image", images[0], "--intrinsics", k_path, "--marker-size", "0.2", "--json"]) == 2
    assert "id(s) [5]" in caplog.text
    caplog.clear()
    assert main(["calibrate", "--image", images[0], "--marker-size", "0.2"]) == 2
    assert "--intrinsics" in caplog.text
    caplog.clear()
    assert main(["calibrate", "--image", images[0], "--intrinsics", k_path]) == 2
    assert "--marker-size is required" in caplog.text
    caplog.clear()
    assert main(["calibrate", "--image", str(tmp_path / "nope.png"), "--intrinsics", k_path,
                 "--marker-size", "0.2"]) == 2
    assert "image not found" in caplog.text
    caplog.clear()
    assert main(["calibrate", "--image", images[0], "--intrinsics", k_path, "--marker-size", "-1"]) == 2
    assert "marker.size_m" in caplog.text


def test_cli_live_calibrates_the_synthetic_camera(capsys: pytest.CaptureFixture[str]) -> None:
    from camteleop.virtual.scene import SceneConfig

    truth = SceneConfig().camera_T_marker  # what the default synthetic camera shows
    assert main(["calibrate", "--live", "--marker-size", "0.2", "--set", "marker.frames=4",
                 "--set", "camera.source=synthetic", "--set", "camera.realtime=false", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["frames_used"] == 4 and result["frames_rejected"] == 0
    t_err_mm, r_err_deg = pose_error(Pose.from_matrix(result["camera_T_marker"]), truth)
    assert t_err_mm < 5.0 and r_err_deg < 1.0


def test_calibrate_from_the_synthetic_frame_source() -> None:
    from camteleop.cameras import open_source
    from camteleop.config import CameraConfig

    with open_source(CameraConfig(source="synthetic", realtime=False)) as source:
        calibrator = ArucoCalibrator(MarkerConfig(), source.intrinsics)
        calibration = calibrator.calibrate_from_source(source, n_frames=3)
        truth = source.scene.camera_T_marker
    assert calibration.frames_used == 3
    t_err_mm, r_err_deg = pose_error(calibration.camera_T_marker, truth)
    assert t_err_mm < 5.0 and r_err_deg < 1.0


def test_calibrate_from_source_uses_the_frames_before_the_end_of_a_recording() -> None:
    from camteleop.cameras.base import EndOfStream

    truth = marker_pose((0.0, 0.05, 1.1), tilt_x_deg=30)
    calibrator = ArucoCalibrator(MarkerConfig(), K)
    source = FakeSource(shots(truth, 2, seed=22), {2: EndOfStream("recording ended")})
    calibration = calibrator.calibrate_from_source(source, n_frames=10)
    assert calibration.frames_used == 2 and source.reads == 3
    with pytest.raises(CalibrationError, match="the recording ended"):
        calibrator.calibrate_from_source(FakeSource([], {0: EndOfStream("empty")}), n_frames=3)


def test_cli_check_detects_a_moved_camera(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truth = marker_pose((0.0, 0.05, 1.0), tilt_x_deg=35)
    images, k_path = _write_scene(tmp_path, truth, 2, marker_id=4, size_m=0.2)
    calib = tmp_path / "calib.yaml"
    assert main(["calibrate", "--image", images[0], "--intrinsics", k_path, "--marker-size", "0.2",
                 "--marker-id", "4", "--out", str(calib), "--json"]) == 0
    capsys.readouterr()
    # The same view: unchanged (the marker settings come from the calibration file).
    assert main(["calibrate", "--check", str(calib), "--image", images[1], "--intrinsics", k_path, "--json"]) == 0
    same = json.loads(capsys.readouterr().out)
    assert not same["moved"] and same["shift_m"] < 0.005
    moved_dir = tmp_path / "moved"
    moved_dir.mkdir()
    moved, _ = _write_scene(moved_dir, marker_pose((0.05, 0.05, 1.0), tilt_x_deg=35), 1, marker_id=4, size_m=0.2)
    assert main(["calibrate", "--check", str(calib), "--image", moved[0], "--intrinsics", k_path, "--json"]) == 1
    result = json.loads(capsys.readouterr().out)
    assert result["moved"] and result["shift_m"] == pytest.approx(0.05, abs=0.005)
