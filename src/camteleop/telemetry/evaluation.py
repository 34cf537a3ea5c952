"""Scores a perception run against the virtual operator's ground truth, and plots it."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from camteleop.geometry import Pose, rotation_angle_rad
from camteleop.types import Gesture, OperatorObservation

if TYPE_CHECKING:
    from camteleop.cameras.synthetic import FrameTruth

# Goals of the perception demo (the paper measured 0.07 m mean error against its motion capture).
WRIST_ERROR_MEAN_GOAL_M = 0.03
GESTURE_ACCURACY_GOAL = 0.95
CALIBRATION_GOAL_M = 0.005
CALIBRATION_GOAL_DEG = 1.0


def summary_stats(values: list[float]) -> dict[str, float | int | None]:
    """Mean, median, 95th and 99th percentiles, maximum and count (None each when empty)."""
    if not values:
        return {"mean": None, "p50": None, "p95": None, "p99": None, "max": None, "n": 0}
    arr = np.asarray(values, dtype=np.float64)
    p50, p95, p99 = (round(float(v), 5) for v in np.percentile(arr, [50, 95, 99]))
    return {"mean": round(float(arr.mean()), 5), "p50": p50, "p95": p95, "p99": p99,
            "max": round(float(arr.max()), 5), "n": int(arr.size)}


@dataclass
class PerceptionScore:
    """Accumulates per-frame comparisons of observations with the truth."""

    t_s: list[float] = field(default_factory=list)
    truth_marker: list[np.ndarray] = field(default_factory=list)
    estimate_marker: list[np.ndarray | None] = field(default_factory=list)
    speed_mps: list[float] = field(default_factory=list)
    gestures: list[tuple[Gesture, Gesture, Gesture, bool]] = field(default_factory=list)
    total_ms: list[float] = field(default_factory=list)
    calibration_error: tuple[float, float] | None = None

    def calibration(self, estimated: Pose, true: Pose) -> None:
        """Record the calibration's error (metres, degrees)."""
        self.calibration_error = (float(np.linalg.norm(estimated.translation - true.translation)),
                                  float(np.degrees(rotation_angle_rad(estimated.rotation, true.rotation))))

    def add(self, obs: OperatorObservation, truth: FrameTruth) -> None:
        """Compare one frame's observation with its truth."""
        self.t_s.append(obs.t_s)
        self.truth_marker.append(np.asarray(truth.p_wrist_marker))
        self.estimate_marker.append(None if obs.p_wrist_marker is None else np.asarray(obs.p_wrist_marker))
        self.speed_mps.append(truth.speed_mps)
        self.gestures.append((truth.gesture, obs.raw_gesture.gesture, obs.gesture, obs.flags.hand_detected))
        if "total" in obs.stage_ms:
            self.total_ms.append(obs.stage_ms["total"])

    def report(self) -> dict[str, Any]:
        """The figures as a JSON-serialisable dict, with the goals and whether each was met."""
        errors = [float(np.linalg.norm(e - t)) for e, t in zip(self.estimate_marker, self.truth_marker, strict=True)
                  if e is not None]
        n = len(self.t_s)
        # Raw accuracy over frames where the tracker saw a hand (or correctly saw none).
        judged = [(truth, raw) for truth, raw, _, seen in self.gestures if seen or truth is Gesture.NONE]
        raw_ok = sum(truth == raw for truth, raw in judged)
        stable_ok = sum(truth == stable for truth, _, stable, _ in self.gestures)
        wrist = summary_stats(errors)
        calib = self.calibration_error
        report: dict[str, Any] = {
            "frames": n,
            "wrist_error_m": wrist,
            "wrist_available_fraction": round(len(errors) / n, 4) if n else 0.0,
            "gesture_accuracy": round(raw_ok / len(judged), 4) if judged else 0.0,
            "gesture_accuracy_debounced": round(stable_ok / n, 4) if n else 0.0,
            "latency_ms": summary_stats(self.total_ms),
            "calibration_error": None if calib is None else {"translation_m": round(calib[0], 5),
                                                               "rotation_deg": round(calib[1], 4)},
        }
        report["goals"] = {
            "wrist_error_mean_below_0.03m": wrist["mean"] is not None and wrist["mean"] < WRIST_ERROR_MEAN_GOAL_M,
            "gesture_accuracy_at_least_0.95": report["gesture_accuracy"] >= GESTURE_ACCURACY_GOAL,
            "calibration_within_5mm_1deg": calib is not None and calib[0] < CALIBRATION_GOAL_M
            and calib[1] < CALIBRATION_GOAL_DEG,
        }
        return report

    def plot(self, path: str | Path) -> None:
        """Write a PNG: wrist estimate vs truth per axis over time, and the error against wrist speed."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        t = np.asarray(self.t_s)
        truth = np.asarray(self.truth_marker)
        est = np.array([np.full(3, np.nan) if e is None else e for e in self.estimate_marker])
        fig, axes = plt.subplots(4, 1, figsize=(9, 10), constrained_layout=True)
        for i, name in enumerate("xyz"):
            axes[i].plot(t, truth[:, i], "k-", lw=1.5, label="truth")
            axes[i].plot(t, est[:, i], "C1.", ms=3, label="estimate")
            axes[i].set_ylabel(f"{name} [m] (marker)")
        axes[0].legend(loc="upper right")
        axes[0].set_title("Wrist in the marker frame: estimate vs truth")
        err = np.linalg.norm(est - truth, axis=1)
        axes[3].scatter(self.speed_mps, err, s=6)
        axes[3].set_xlabel("wrist speed [m/s]")
        axes[3].set_ylabel("position error [m]")
        fig.savefig(path, dpi=90)
        plt.close(fig)
