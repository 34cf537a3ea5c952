"""The exception tree. Every error the library raises on purpose derives from :class:`CamTeleopError`.

Messages say what happened and what to do about it, so the CLI can print them without a traceback.
"""

from __future__ import annotations


class CamTeleopError(Exception):
    """Root of every error raised on purpose by camteleop."""


class ConfigError(CamTeleopError, ValueError):
    """A configuration value is missing, malformed or out of range (the message names the field)."""


class DependencyError(CamTeleopError, ImportError):
    """An optional Python package or a system library is missing (the message names what to install)."""


class InvalidInputError(CamTeleopError, ValueError):
    """Input data (an image, a depth map, a landmarks file) has the wrong shape, type or content."""


class CameraError(CamTeleopError):
    """A frame source could not be opened or read."""


class CameraTimeoutError(CameraError):
    """A frame source delivered no frame within its configured timeout (unplugged, stalled, ended)."""


class CalibrationError(CamTeleopError):
    """The camera-to-marker calibration failed or is missing."""


class MarkerNotFoundError(CalibrationError):
    """The configured ArUco marker was not found in the image(s)."""


class TrackingError(CamTeleopError):
    """A tracker (MediaPipe) failed in a way that is not simply 'nothing detected'."""


def require(module: str, extra: str) -> object:
    """Import an optional vendor module lazily, with an error that names the extra to install.

    Args:
        module: Dotted module name, e.g. ``"pyrealsense2"``.
        extra: The camteleop extra that provides it, e.g. ``"realsense"``.

    Returns:
        The imported module.

    Raises:
        DependencyError: The module (or a system library it needs) is missing.
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        hint = f"pip install 'camteleop[{extra}]'"
        missing_lib = str(exc)
        if ".so" in missing_lib:
            hint = f"a system library is missing ({missing_lib}); see README 'System packages'"
        raise DependencyError(f"{module} is not available: {exc}. Install it with: {hint}") from exc
