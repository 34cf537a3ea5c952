"""Manual-mode assist: an attractive potential field that pulls the target towards the nearest object.

Everything is in the robot ``body`` frame: the target hand position and the object position must both be
body-frame points (the original mixed an ``odom`` object with a ``body`` target). Within ``radius_m`` of the
object the target moves by ``gain * (p_object - p_target)`` (the paper's code: gain 0.2 within 0.40 m).
The original switched the pull on and off at the radius, a jump of ``gain * radius`` (8 cm with the
defaults); here the last ``taper_m`` inside the radius fades the pull in smoothly (``taper_m = 0`` gives the
original hard edge). The pull is a vector difference, so it is the same in any frame the two points share:
``pull(T p, T o) = R pull(p, o)`` for every rigid ``T`` — mixing frames is the only way to get it wrong.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numpy.typing import ArrayLike

from camteleop.config import ControlConfig
from camteleop.errors import ConfigError, InvalidInputError
from camteleop.geometry import FloatArray, Pose

log = logging.getLogger(__name__)


def _point(value: ArrayLike, name: str) -> FloatArray:
    try:
        p = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be 3 finite numbers (body frame, metres), got {value!r}") from None
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise InvalidInputError(f"{name} must be 3 finite numbers (body frame, metres), got {value!r}")
    return p


def _check_params(radius_m: float, gain: float, taper_m: float) -> None:
    if not (math.isfinite(radius_m) and radius_m >= 0.0):
        raise ConfigError(f"assist_radius_m: {radius_m!r} must be a finite distance >= 0 (metres)")
    if not (math.isfinite(gain) and 0.0 <= gain <= 1.0):
        raise ConfigError(f"assist_gain: {gain!r} must be in [0, 1] (1 puts the target on the object)")
    if not (math.isfinite(taper_m) and 0.0 <= taper_m <= radius_m):
        raise ConfigError(f"assist_taper_m: {taper_m!r} must be in [0, assist_radius_m = {radius_m}]")


def attraction_body(p_target_body: ArrayLike, p_object_body: ArrayLike, radius_m: float = 0.40,
                    gain: float = 0.2, taper_m: float = 0.0) -> FloatArray:
    """The pull (body frame, metres) to add to the target: ``gain * (p_object - p_target) * w(d)``.

    Args:
        p_target_body: Target hand position, body frame, metres.
        p_object_body: Object position, body frame, metres.
        radius_m: No pull at or beyond this distance.
        gain: Attraction gain in [0, 1].
        taper_m: Width of the fade-in band just inside the radius (smoothstep); 0 = hard edge.

    Returns:
        The (3,) pull vector; zeros outside the radius.

    Raises:
        InvalidInputError: A point is not 3 finite numbers.
        ConfigError: Bad radius, gain or taper.
    """
    p_target = _point(p_target_body, "p_target_body")
    p_object = _point(p_object_body, "p_object_body")
    _check_params(radius_m, gain, taper_m)
    offset = p_object - p_target
    d = float(np.linalg.norm(offset))
    if d >= radius_m:
        return np.zeros(3)
    weight = 1.0
    if taper_m > 0.0 and d > radius_m - taper_m:
        s = (radius_m - d) / taper_m
        weight = s * s * (3.0 - 2.0 * s)
    return gain * weight * offset


class PotentialFieldAssist:
    """Applies :func:`attraction_body` to target poses (the orientation is left as is).

    Args:
        radius_m: Pull radius, metres.
        gain: Attraction gain in [0, 1].
        taper_m: Fade-in band inside the radius, metres.
        enabled: When False, :meth:`apply` returns the target unchanged.
    """

    def __init__(self, radius_m: float = 0.40, gain: float = 0.2, taper_m: float = 0.10,
                 enabled: bool = True) -> None:
        _check_params(float(radius_m), float(gain), float(taper_m))
        self.radius_m = float(radius_m)
        self.gain = float(gain)
        self.taper_m = float(taper_m)
        self.enabled = bool(enabled)

    @classmethod
    def from_config(cls, cfg: ControlConfig) -> PotentialFieldAssist:
        """Build from the ``control`` config section."""
        return cls(cfg.assist_radius_m, cfg.assist_gain, cfg.assist_taper_m, cfg.assist_enabled)

    def apply(self, body_T_target: Pose, p_object_body: ArrayLike | None) -> tuple[Pose, FloatArray]:
        """Pull a target towards an object.

        Args:
            body_T_target: Target hand pose, body frame.
            p_object_body: The nearest graspable object, body frame, metres; None when there is none.

        Returns:
            (the adjusted target, the pull vector applied in the body frame: zeros when none).
        """
        if not self.enabled or p_object_body is None:
            return body_T_target, np.zeros(3)
        pull = attraction_body(body_T_target.translation, p_object_body, self.radius_m, self.gain, self.taper_m)
        if not np.any(pull):
            return body_T_target, pull
        return Pose(body_T_target.rotation, body_T_target.translation + pull), pull


__all__ = ["PotentialFieldAssist", "attraction_body"]
