"""`camteleop record` (placeholder until its module lands)."""

from __future__ import annotations

import argparse
from typing import Any


def register(sub: Any) -> None:
    """Add the command's parser."""
    sub.add_parser("record", help="(not yet available)")


def run(args: argparse.Namespace) -> int:
    """Not yet implemented."""
    return 2
