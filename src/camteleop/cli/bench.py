"""``camteleop bench WHAT``: benchmarks that print JSON figures (record them in BENCHMARKS.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    """Add the command's parser."""
    p = sub.add_parser("bench", help="run a benchmark and print its figures", description=__doc__)
    p.add_argument("what", choices=("perception", "spot", "control"), help="which benchmark")
    p.add_argument("--frames", type=int, default=150, metavar="N", help="timed frames per case (default 150)")
    p.add_argument("--photos", metavar="DIR", type=Path,
                   help="folder of real hand photos (default: ../shared/data/hands/photos when present)")
    p.add_argument("--duration-s", type=float, default=5.0, metavar="S",
                   help="spot: seconds of streaming per case (default 5)")
    p.add_argument("--ticks", type=int, default=1500, metavar="N",
                   help="control: safety ticks timed along the scripted path (default 1500)")
    p.add_argument("--json", action="store_true", help="print JSON only (the default output is JSON too)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print its JSON."""
    if args.what == "spot":
        from camteleop.benchmarks import spot

        sys.stdout.write(json.dumps(spot.run(duration_s=args.duration_s), indent=None if args.json else 2) + "\n")
        return 0
    if args.what == "control":
        from camteleop.benchmarks import control

        sys.stdout.write(json.dumps(control.run(ticks=args.ticks), indent=None if args.json else 2) + "\n")
        return 0
    from camteleop.benchmarks import perception

    photos = args.photos
    if photos is None:
        default = Path.cwd().parent / "shared" / "data" / "hands" / "photos"
        photos = default if default.is_dir() else None
    result = perception.run(n_frames=args.frames, shared_photos=photos)
    sys.stdout.write(json.dumps(result, indent=None if args.json else 2) + "\n")
    return 0
