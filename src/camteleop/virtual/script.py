"""Scripted operator motion: keyframes joined by minimum-jerk segments, with gestures and palm roll."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from camteleop.errors import InvalidInputError
from camteleop.geometry import FloatArray
from camteleop.types import Gesture


@dataclass(frozen=True)
class Keyframe:
    """Where the operator's wrist is at one instant.

    Attributes:
        t_s: Time, seconds from the start of the script.
        p_wrist_marker: Wrist position in the marker frame, metres.
        gesture: Hand gesture held from this keyframe on (``Gesture.NONE``: the hand is hidden).
        roll_rad: Forearm roll (rotation of the palm about the forearm), radians; 0 = palm down.
    """

    t_s: float
    p_wrist_marker: tuple[float, float, float]
    gesture: Gesture = Gesture.OPEN_PALM
    roll_rad: float = 0.0


@dataclass(frozen=True)
class OperatorTruth:
    """The ground truth of the operator at one instant."""

    t_s: float
    p_wrist_marker: FloatArray
    gesture: Gesture
    roll_rad: float
    speed_mps: float
    palm_phi_rad: float | None = None  # if set: turn the palm so the image-plane normal has this angle


def minimum_jerk(s: float) -> float:
    """Minimum-jerk time scaling: 0 -> 0, 1 -> 1, zero velocity and acceleration at both ends."""
    s = min(max(s, 0.0), 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)


class ScriptLike(Protocol):
    """Anything that says where the operator is at a time: a fixed script or a reactive virtual operator."""

    name: str

    @property
    def duration_s(self) -> float:
        """Length of the performance, seconds."""

    def at(self, t_s: float) -> OperatorTruth:
        """The operator at time ``t_s`` (called with increasing times)."""


@dataclass(frozen=True)
class OperatorScript:
    """A sequence of keyframes; positions and roll follow minimum-jerk profiles between them."""

    name: str
    keyframes: tuple[Keyframe, ...]

    def __post_init__(self) -> None:
        if len(self.keyframes) < 1:
            raise InvalidInputError(f"script {self.name!r} needs at least one keyframe")
        times = [k.t_s for k in self.keyframes]
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise InvalidInputError(f"script {self.name!r}: keyframe times must increase, got {times}")

    @property
    def duration_s(self) -> float:
        """Time of the last keyframe."""
        return self.keyframes[-1].t_s

    def at(self, t_s: float) -> OperatorTruth:
        """The operator's state at time ``t_s`` (clamped to the script)."""
        ks = self.keyframes
        if t_s <= ks[0].t_s or len(ks) == 1:
            k = ks[0]
            return OperatorTruth(t_s, np.array(k.p_wrist_marker, float), k.gesture, k.roll_rad, 0.0)
        if t_s >= ks[-1].t_s:
            k = ks[-1]
            return OperatorTruth(t_s, np.array(k.p_wrist_marker, float), k.gesture, k.roll_rad, 0.0)
        i = int(np.searchsorted([k.t_s for k in ks], t_s, side="right")) - 1
        a, b = ks[i], ks[i + 1]
        dt = b.t_s - a.t_s
        s = (t_s - a.t_s) / dt
        h = minimum_jerk(s)
        pa, pb = np.array(a.p_wrist_marker, float), np.array(b.p_wrist_marker, float)
        p = pa + h * (pb - pa)
        ds = 30.0 * s * s * (1.0 - s) ** 2 / dt  # derivative of the scaling, 1/s
        speed = float(np.linalg.norm(pb - pa) * ds)
        roll = a.roll_rad + h * (b.roll_rad - a.roll_rad)
        return OperatorTruth(t_s, p, a.gesture, roll, speed)


def demo_script() -> OperatorScript:
    """A short perception demo: engage with one finger, move, grasp with a fist, roll, release, hide."""
    G = Gesture
    k = [
        Keyframe(0.0, (0.35, 0.30, 0.10), G.OPEN_PALM, 0.0),
        Keyframe(1.0, (0.35, 0.30, 0.10), G.ONE, 0.0),
        Keyframe(2.0, (0.45, 0.25, 0.20), G.ONE, 0.0),
        Keyframe(3.0, (0.55, 0.35, 0.15), G.OPEN_PALM, 0.4),
        Keyframe(4.0, (0.50, 0.20, 0.25), G.FIST, 0.4),
        Keyframe(5.0, (0.40, 0.40, 0.25), G.FIST, -0.5),
        Keyframe(6.0, (0.40, 0.40, 0.25), G.OPEN_PALM, -0.5),
        Keyframe(6.8, (0.40, 0.40, 0.25), G.NONE, 0.0),
        Keyframe(7.6, (0.35, 0.30, 0.15), G.TWO, 0.0),
        Keyframe(8.6, (0.45, 0.30, 0.10), G.TWO, 0.0),
    ]
    return OperatorScript("demo", tuple(k))
