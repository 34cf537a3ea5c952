"""Arguments shared by several commands: the configuration file and ``--set`` overrides."""

from __future__ import annotations

import argparse

from camteleop.config import Config, load_config


def add_config_args(parser: argparse.ArgumentParser) -> None:
    """Add ``--config FILE`` and repeatable ``--set section.field=value``."""
    parser.add_argument("--config", metavar="FILE", help="YAML or TOML configuration file")
    parser.add_argument("--set", dest="overrides", metavar="SECTION.FIELD=VALUE", action="append", default=[],
                        help="override one config value (repeatable), e.g. --set tracking.ema_alpha=0.3")


def config_from_args(args: argparse.Namespace, *extra: str) -> Config:
    """Load the configuration named by the arguments, then apply ``extra`` overrides after the user's."""
    return load_config(args.config, [*args.overrides, *extra])
