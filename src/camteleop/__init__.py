"""camteleop: teleoperate a robot arm by moving your hand in front of an RGB-D camera."""

from camteleop.errors import CamTeleopError

__version__ = "0.1.0"
__all__ = ["CamTeleopError", "__version__"]
