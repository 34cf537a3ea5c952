"""`camteleop calibrate`: estimate camera_T_marker from images of the ArUco marker, or from the live camera.

Examples::

    camteleop calibrate --image a.png --image b.png --intrinsics K.json --marker-size 0.2 --out calib.yaml
    camteleop calibrate --live --config my.yaml --out calib.yaml
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from camteleop.cameras import open_source
from camteleop.cli._common import add_config_args
from camteleop.config import CameraConfig, load_config
from camteleop.errors import CamTeleopError, InvalidInputError
from camteleop.perception.calibration import ArucoCalibrator, Calibration
from camteleop.types import Intrinsics


def register(sub: Any) -> None:
    """Add the command's parser."""
    p = sub.add_parser("calibrate", help="estimate the camera-to-marker transform from an ArUco marker",
                       description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", action="append", metavar="IMG", help="image of the marker (repeat to average)")
    src.add_argument("--live", action="store_true", help="read marker.frames frames from the configured camera")
    p.add_argument("--intrinsics", metavar="K.json", help="intrinsics JSON of the images (required with --image)")
    p.add_argument("--marker-size", type=float, metavar="M",
                   help="side of the black marker square, metres (required unless set in --config/--set)")
    p.add_argument("--dictionary", help="ArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--marker-id", type=int, metavar="N", help="id of the calibration marker (default 0)")
    p.add_argument("--out", metavar="FILE", help="write the calibration YAML here")
    p.add_argument("--check", metavar="CALIB.yaml",
                   help="re-check this calibration against the image/live frame instead of calibrating; "
                        "exit code 1 when the camera or marker moved")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a summary")
    add_config_args(p)
    p.set_defaults(func=run)


def _read_rgb(path: str) -> NDArray[np.uint8]:
    if not Path(path).is_file():
        raise InvalidInputError(f"image not found: {path}")
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise InvalidInputError(f"cannot read image {path} (not an image file OpenCV can decode)")
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


def _calibrate_live(calibrator_for: Callable[[Intrinsics], ArucoCalibrator], camera_cfg: CameraConfig,
                    n_frames: int) -> Calibration:
    with open_source(camera_cfg) as source:
        first = source.read()  # gives the intrinsics and lets auto-exposure settle
        calibrator = calibrator_for(first.intrinsics)
        return calibrator.calibrate_from_source(source, n_frames)


def run(args: argparse.Namespace) -> int:
    """Run the calibration and print the result."""
    overrides = list(args.overrides)
    if args.marker_size is not None:
        overrides.append(f"marker.size_m={args.marker_size!r}")
    if args.dictionary is not None:
        overrides.append(f"marker.dictionary={args.dictionary}")
    if args.marker_id is not None:
        overrides.append(f"marker.marker_id={args.marker_id}")
    if args.check:
        return _check(args, overrides)
    if args.marker_size is None and args.config is None and not any(
            s.startswith("marker.size_m=") for s in args.overrides):
        raise CamTeleopError("--marker-size is required: the printed marker's black square side in metres "
                             "(or set marker.size_m in --config)")
    cfg = load_config(args.config, overrides)

    def calibrator_for(intrinsics: Intrinsics) -> ArucoCalibrator:
        return ArucoCalibrator(cfg.marker, intrinsics)

    if args.live:
        if args.intrinsics:
            raise CamTeleopError("--intrinsics is for --image; in --live mode the camera provides them "
                                 "(set camera.intrinsics_file for a webcam)")
        calibration = _calibrate_live(calibrator_for, cfg.camera, cfg.marker.frames)
    else:
        if not args.intrinsics:
            raise CamTeleopError("--intrinsics K.json is required with --image")
        calibrator = calibrator_for(Intrinsics.load(args.intrinsics))
        calibration = calibrator.calibrate(_read_rgb(path) for path in args.image)

    if args.out:
        calibration.save(args.out)
    if args.json:
        print(json.dumps(calibration.to_dict()))
    else:
        _print_summary(calibration, args.out)
    return 0


def _check(args: argparse.Namespace, overrides: list[str]) -> int:
    """Re-check a saved calibration: the marker settings come from the file."""
    saved = Calibration.load(args.check)
    marker = [f"marker.marker_id={saved.marker_id}", f"marker.dictionary={saved.dictionary}",
              f"marker.size_m={saved.size_m!r}"]
    cfg = load_config(args.config, [*overrides, *marker])
    if args.live:
        with open_source(cfg.camera) as source:
            frame = source.read()
            image, intrinsics = frame.color, frame.intrinsics
    else:
        if not args.intrinsics:
            raise CamTeleopError("--intrinsics K.json is required with --image")
        image, intrinsics = _read_rgb(args.image[0]), Intrinsics.load(args.intrinsics)
    check = ArucoCalibrator(cfg.marker, intrinsics).recheck(saved, image)
    result = {"shift_m": round(check.shift_m, 5), "angle_deg": round(check.angle_deg, 3), "moved": check.moved}
    print(json.dumps(result) if args.json else
          f"{'MOVED: re-calibrate' if check.moved else 'unchanged'}: shift {check.shift_m:.3f} m, "
          f"rotation {check.angle_deg:.2f} deg")
    return 1 if check.moved else 0


def _print_summary(c: Calibration, out: str | None) -> None:
    t = c.camera_T_marker.translation
    # Angle between the marker's normal and the direction back to the camera (0 = facing it squarely).
    facing = float(np.dot(c.camera_T_marker.rotation[:, 2], -t / np.linalg.norm(t)))
    tilt_deg = math.degrees(math.acos(max(-1.0, min(1.0, facing))))
    print(f"marker {c.marker_id} ({c.dictionary}, {c.size_m:.3f} m) at {float(np.linalg.norm(t)):.3f} m, "
          f"tilted {tilt_deg:.1f} deg; reprojection error {c.reprojection_error_px:.3f} px; "
          f"{c.frames_used} frame(s) used, {c.frames_rejected} rejected")
    print("camera_T_marker (metres) =")
    for row in c.camera_T_marker.to_list():
        print("  [" + ", ".join(f"{v:+.6f}" for v in row) + "]")
    if out:
        print(f"saved to {out}")
