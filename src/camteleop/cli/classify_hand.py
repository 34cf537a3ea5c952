"""`camteleop classify-hand PATH...`: count extended fingers and name the gesture in photos or landmark files.

Each PATH is an image (MediaPipe Hands in static mode) or a landmarks ``.json`` file
(``{"landmarks": [[x, y, z] x 21], "world_landmarks": optional, "handedness": optional}``). One JSON
object per path is printed on stdout::

    {"path": ..., "detected": true, "digits": [t, i, m, r, p], "count": 2, "gesture": "two", "confidence": 0.9}

A path that cannot be read gets ``{"path": ..., "error": ...}`` (and a log line); the others are still
processed and the exit code is 2 at the end. Without ``--json`` a short human-readable line is printed.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

from camteleop.errors import CamTeleopError, InvalidInputError
from camteleop.types import HandLandmarks

log = logging.getLogger(__name__)


def register(sub: Any) -> None:
    """Add the command's parser."""
    parser = sub.add_parser("classify-hand", help="count fingers and name the gesture in images/landmark files",
                            description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", metavar="PATH", help="image (.jpg, .png, ...) or landmarks .json")
    parser.add_argument("--json", action="store_true", help="print one JSON object per line")
    parser.add_argument("--handedness", choices=("any", "right", "left"), default="any",
                        help="which of the person's hands to classify (default: any)")
    parser.add_argument("--mirrored", action="store_true", help="images are mirrored (selfie view)")
    parser.add_argument("--min-confidence", type=float, default=0.5,
                        help="readings less certain than this are 'unknown' (default 0.5)")
    parser.set_defaults(func=run)


def _read_image(path: Path) -> Any:
    import cv2

    if not path.is_file():
        raise InvalidInputError(f"file not found: {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InvalidInputError(f"cannot read {path} as an image (unknown format or corrupt file)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def run(args: argparse.Namespace) -> int:
    """Classify every path; return 0, or 2 if any path failed."""
    from camteleop.perception.gestures import GeometricGestureClassifier
    from camteleop.perception.hands import MediaPipeHandTracker, load_hand_landmarks

    classifier = GeometricGestureClassifier(args.min_confidence)
    tracker: MediaPipeHandTracker | None = None
    failed = 0
    try:
        for name in args.paths:
            path = Path(name)
            record: dict[str, Any] = {"path": name}
            try:
                hand: HandLandmarks | None
                if path.suffix.lower() == ".json":
                    hand = load_hand_landmarks(path)
                    if (args.handedness != "any" and hand.handedness is not None
                            and hand.handedness.lower() != args.handedness):
                        hand = None
                else:
                    image = _read_image(path)
                    if tracker is None:
                        tracker = MediaPipeHandTracker(static_image_mode=True, handedness=args.handedness,
                                                       mirrored=args.mirrored)
                    hand = tracker.detect(image)
                estimate = classifier.classify(hand)
                record.update(detected=hand is not None, digits=[int(d) for d in estimate.digits],
                              count=estimate.count, gesture=str(estimate.gesture),
                              confidence=round(estimate.confidence, 3))
            except CamTeleopError as exc:
                failed += 1
                log.error("%s", exc)
                record["error"] = str(exc)
            _emit(record, args.json)
    finally:
        if tracker is not None:
            tracker.close()
    return 2 if failed else 0


def _emit(record: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(record), flush=True)
    elif "error" in record:
        print(f"{record['path']}: ERROR {record['error']}", flush=True)
    elif not record["detected"]:
        print(f"{record['path']}: no hand", flush=True)
    else:
        digits = "".join(str(d) for d in record["digits"])
        print(f"{record['path']}: {record['gesture']} count={record['count']} digits(t-p)={digits} "
              f"confidence={record['confidence']:.2f}", flush=True)
