"""Command-line entry point: ``camteleop <command> ...``.

Each command lives in its own module in this package and provides ``register(subparsers)``, which adds
its parser and sets ``func`` to a callable taking the parsed arguments and returning an exit code.
User mistakes (:class:`CamTeleopError`) print one clear line and exit 2; Ctrl-C exits 130 quietly.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from camteleop.errors import CamTeleopError

log = logging.getLogger(__name__)

# Command modules, in the order `camteleop --help` lists them.
COMMANDS = ("calibrate", "classify_hand", "track", "run", "record", "bench", "demo", "sim", "sim_spot")


def build_parser() -> argparse.ArgumentParser:
    """Return the top-level parser with every command registered."""
    parser = argparse.ArgumentParser(
        prog="camteleop", description="Teleoperate a robot arm by moving your hand in front of an RGB-D camera.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        module = importlib.import_module(f"camteleop.cli.{name}")
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI and return its exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args))
    except CamTeleopError as exc:
        log.error("%s", exc)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
