"""Plain-JSON records of pipeline outputs (one line per frame in ``camteleop track --json``)."""

from __future__ import annotations

import dataclasses
from typing import Any

from camteleop.types import OperatorObservation


def _round(values: tuple[float, ...] | None, digits: int = 5) -> list[float] | None:
    return None if values is None else [round(float(v), digits) for v in values]


def observation_record(obs: OperatorObservation) -> dict[str, Any]:
    """One observation as a JSON-serialisable dict (metres, seconds, milliseconds)."""
    wrist = obs.wrist
    return {
        "t": round(obs.t_s, 4),
        "seq": obs.seq,
        "wrist_px": _round(wrist.uv_px, 1) if wrist is not None else None,
        "wrist_depth_m": round(wrist.depth_m, 4) if wrist is not None and wrist.depth_m is not None else None,
        "wrist_camera": _round(obs.p_wrist_camera),
        "wrist_marker": _round(obs.p_wrist_marker),
        "roll_quat_xyzw": _round(obs.roll_quat_xyzw),
        "gesture": obs.gesture.value,
        "count": obs.finger_count,
        "raw_gesture": obs.raw_gesture.gesture.value,
        "digits": [int(d) for d in obs.raw_gesture.digits],
        "flags": dataclasses.asdict(obs.flags),
        "stage_ms": {k: round(v, 3) for k, v in obs.stage_ms.items()},
    }
