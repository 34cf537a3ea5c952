"""Outlier gate and smoothing of the wrist position in the marker frame.

Per update, in order: a missing point, a non-finite point or one further than ``marker_range_max_m`` from the
marker origin is rejected; a point further than ``jump_max_m`` from the last *accepted* measurement is
rejected as a jump; an accepted point is blended into the estimate with an EMA. A rejected frame holds the
last estimate. After ``lost_after_frames`` rejected or missing frames in a row the track is lost (no
estimate), and the next valid point starts a new track as is: no blending with, and no gate against, the
stale point.

The first point of a track is the weak spot: if it is an outlier, the jump gate would reject the true track
that follows. So a track with a single accepted point does not gate: a point that jumps away from it restarts
the track there (reason ``REACQUIRED``). A lone outlier therefore costs at most one frame, whether it comes
first or second. (Without this rule a bad first point would be held until the track is lost.)

The gate is against the last accepted raw measurement, not the smoothed estimate, so a fast hand is not
rejected for the EMA's lag. The estimate still moves at most ``jump_max_m`` per accepted update: with
``d = raw - estimate`` starting at 0, ``|d| <= (1 - alpha) / alpha * jump_max_m`` by induction, and the step
``alpha * |new - estimate| <= alpha * (jump_max_m + |d|) <= jump_max_m``.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from camteleop.config import TrackingConfig
from camteleop.errors import ConfigError, InvalidInputError
from camteleop.geometry import FloatArray

log = logging.getLogger(__name__)


class FilterReason(enum.StrEnum):
    """Why an update was accepted or rejected."""

    ACCEPTED = "accepted"  # blended into the current track
    REACQUIRED = "reacquired"  # started a new track (first point, after loss, or restart of a 1-point track)
    MISSING = "missing"  # no point this frame
    NAN = "nan"  # the point is not finite
    OUT_OF_RANGE = "out_of_range"  # further than marker_range_max_m from the marker origin
    JUMP = "jump"  # further than jump_max_m from the last accepted point


@dataclass(frozen=True, eq=False)
class FilterResult:
    """The filter's output for one update.

    Attributes:
        p_filtered: Filtered wrist in the marker frame (metres, read-only (3,) array), or None when the track
            is lost (or never started).
        accepted: Whether this update's point was used.
        reason: Why it was used or not.
        lost: True when there is no track (p_filtered is None).
    """

    p_filtered: FloatArray | None
    accepted: bool
    reason: FilterReason
    lost: bool


class WristFilter:
    """Jump gate, range gate and EMA for the wrist in the marker frame (see the module docstring).

    Args:
        jump_max_m: Largest accepted distance from the last accepted point, metres.
        marker_range_max_m: Largest accepted distance from the marker origin, metres.
        ema_alpha: Weight of the new point in (0, 1]; 1 = no smoothing.
        lost_after_frames: Rejected or missing frames in a row after which the track is lost.

    Raises:
        ConfigError: A parameter is out of range.
    """

    def __init__(self, jump_max_m: float = 0.25, marker_range_max_m: float = 3.0, ema_alpha: float = 0.5,
                 lost_after_frames: int = 5) -> None:
        if not (math.isfinite(jump_max_m) and jump_max_m > 0):
            raise ConfigError(f"jump_max_m: {jump_max_m!r} must be a positive number of metres")
        if not (math.isfinite(marker_range_max_m) and marker_range_max_m > 0):
            raise ConfigError(f"marker_range_max_m: {marker_range_max_m!r} must be a positive number of metres")
        if not 0.0 < ema_alpha <= 1.0:
            raise ConfigError(f"ema_alpha: {ema_alpha!r} must be in (0, 1]; 0 would never move the estimate")
        if isinstance(lost_after_frames, bool) or not isinstance(lost_after_frames, int) or lost_after_frames < 1:
            raise ConfigError(f"lost_after_frames: {lost_after_frames!r} must be an integer >= 1")
        self.jump_max_m = float(jump_max_m)
        self.marker_range_max_m = float(marker_range_max_m)
        self.ema_alpha = float(ema_alpha)
        self.lost_after_frames = lost_after_frames
        self._p: FloatArray | None = None  # the estimate
        self._last_raw: FloatArray | None = None  # the last accepted measurement (the jump gate's reference)
        self._n_accepted = 0  # accepted points in the current track
        self._n_rejected = 0  # rejected/missing frames in a row
        self._last_accepted_t_s: float | None = None

    @classmethod
    def from_config(cls, cfg: TrackingConfig) -> WristFilter:
        """A filter with the gates, smoothing and loss count of the tracking config."""
        return cls(cfg.jump_max_m, cfg.marker_range_max_m, cfg.ema_alpha, cfg.lost_after_frames)

    @property
    def lost(self) -> bool:
        """True when there is no track."""
        return self._p is None

    @property
    def last_accepted_t_s(self) -> float | None:
        """Time of the last accepted update, seconds, or None when the track is lost."""
        return self._last_accepted_t_s

    def reset(self) -> None:
        """Forget the track; the next valid point starts a new one."""
        self._p = None
        self._last_raw = None
        self._n_accepted = 0
        self._n_rejected = 0
        self._last_accepted_t_s = None

    def update(self, p_marker: ArrayLike | None, t_s: float) -> FilterResult:
        """Feed one frame's wrist point.

        Args:
            p_marker: The wrist in the marker frame, metres (3 numbers), or None when not measured.
            t_s: Frame time, seconds.

        Returns:
            The filtered point and what happened to this update.

        Raises:
            InvalidInputError: ``p_marker`` is not 3 numbers or ``t_s`` is not finite.
        """
        if not math.isfinite(t_s):
            raise InvalidInputError(f"wrist filter t_s must be finite, got {t_s!r}")
        if p_marker is None:
            return self._reject(FilterReason.MISSING)
        try:
            p = np.array(p_marker, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"p_marker must be 3 numbers (metres) or None, got {p_marker!r}") from exc
        if p.shape != (3,):
            raise InvalidInputError(f"p_marker must be 3 numbers (metres) or None, got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            return self._reject(FilterReason.NAN)
        if float(np.linalg.norm(p)) > self.marker_range_max_m:
            return self._reject(FilterReason.OUT_OF_RANGE)
        if self._p is None or self._last_raw is None:
            return self._start(p, t_s)
        if float(np.linalg.norm(p - self._last_raw)) > self.jump_max_m:
            if self._n_accepted == 1:
                log.debug("wrist jumped from a 1-point track: restarting the track at the new point")
                return self._start(p, t_s)
            return self._reject(FilterReason.JUMP)
        self._p = self.ema_alpha * p + (1.0 - self.ema_alpha) * self._p
        self._last_raw = p
        self._n_accepted += 1
        self._n_rejected = 0
        self._last_accepted_t_s = float(t_s)
        return FilterResult(_frozen(self._p), True, FilterReason.ACCEPTED, False)

    def _start(self, p: FloatArray, t_s: float) -> FilterResult:
        self._p = p.copy()
        self._last_raw = p
        self._n_accepted = 1
        self._n_rejected = 0
        self._last_accepted_t_s = float(t_s)
        return FilterResult(_frozen(self._p), True, FilterReason.REACQUIRED, False)

    def _reject(self, reason: FilterReason) -> FilterResult:
        if self._p is None:
            return FilterResult(None, False, reason, True)
        self._n_rejected += 1
        if self._n_rejected >= self.lost_after_frames:
            log.debug("wrist track lost after %d rejected frames (last: %s)", self._n_rejected, reason)
            self.reset()
            return FilterResult(None, False, reason, True)
        return FilterResult(_frozen(self._p), False, reason, False)


def _frozen(p: FloatArray) -> FloatArray:
    out = p.copy()
    out.setflags(write=False)
    return out


__all__ = ["FilterReason", "FilterResult", "WristFilter"]
