"""Frame sources: RealSense cameras and recordings, webcams, folder/video recordings (and the simulator).

Sources are looked up by ``CameraConfig.source`` in a registry::

    with open_source(cfg.camera) as source:
        for frame in source:
            ...

Other modules add their own kind with :func:`register_source` (``camteleop.cameras.synthetic`` does so when
imported; :func:`open_source` imports ``camteleop.cameras.<name>`` on first use of an unknown name).
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable

from camteleop.cameras.base import EndOfStream, FrameSource
from camteleop.cameras.realsense import RealSenseSource
from camteleop.cameras.recorded import RecordedSource, RecordingWriter
from camteleop.cameras.webcam import WebcamSource
from camteleop.config import CameraConfig
from camteleop.errors import ConfigError

log = logging.getLogger(__name__)

SourceFactory = Callable[[CameraConfig], FrameSource]

_REGISTRY: dict[str, SourceFactory] = {}


def register_source(name: str, factory: SourceFactory) -> None:
    """Make ``CameraConfig.source == name`` build its source with ``factory(cfg)``.

    Args:
        name: The source name used in configs.
        factory: A FrameSource subclass or any callable taking the camera config; it must not open the source.

    Raises:
        ConfigError: ``name`` is empty or already registered to a different factory.
    """
    if not name or not name.strip():
        raise ConfigError("register_source: the source name must be a non-empty string")
    existing = _REGISTRY.get(name)
    if existing is not None and existing is not factory:
        raise ConfigError(f"frame source {name!r} is already registered ({existing!r})")
    _REGISTRY[name] = factory


def registered_sources() -> tuple[str, ...]:
    """The registered source names, sorted."""
    return tuple(sorted(_REGISTRY))


def open_source(cfg: CameraConfig) -> FrameSource:
    """Build the frame source named by ``cfg.source`` (not opened yet: use ``with`` or ``open()``).

    Raises:
        ConfigError: No source of that name is registered (the message lists the known names).
    """
    name = cfg.source
    if name not in _REGISTRY and name.isidentifier():
        # A source module registers itself on import (e.g. camteleop.cameras.synthetic).
        module = f"{__name__}.{name}"
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
    factory = _REGISTRY.get(name)
    if factory is None:
        known = ", ".join(registered_sources())
        raise ConfigError(f"camera.source: no frame source named {name!r} is available; known: {known}")
    log.debug("camera source %r -> %r", name, factory)
    return factory(cfg)


register_source("recorded", RecordedSource)
register_source("realsense", RealSenseSource)
register_source("webcam", WebcamSource)

__all__ = [
    "EndOfStream",
    "FrameSource",
    "RealSenseSource",
    "RecordedSource",
    "RecordingWriter",
    "SourceFactory",
    "WebcamSource",
    "open_source",
    "register_source",
    "registered_sources",
]
