"""The demo's record of a run, its figures (``report.json``), plots and a readable ``report.html``."""

from __future__ import annotations

import html
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from camteleop.telemetry.evaluation import summary_stats


@dataclass
class RunLog:
    """Everything a run records, one entry per camera frame or control tick."""

    mode: str
    objects_total: int = 0
    objects_placed: list[str] = field(default_factory=list)
    duration_s: float = 0.0
    # Per frame: time, true and estimated wrist (marker), true wrist speed.
    frame_t_s: list[float] = field(default_factory=list)
    wrist_true: list[np.ndarray] = field(default_factory=list)
    wrist_est: list[np.ndarray | None] = field(default_factory=list)
    wrist_speed_mps: list[float] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    # Per control tick while the hand follows the operator: mapped true target vs robot hand (body).
    tick_t_s: list[float] = field(default_factory=list)
    target_true_body: list[np.ndarray] = field(default_factory=list)
    target_est_body: list[np.ndarray | None] = field(default_factory=list)
    hand_body: list[np.ndarray] = field(default_factory=list)
    following: list[bool] = field(default_factory=list)
    blocked_ticks: int = 0  # following ticks the hand was held back by contact (left out of the end-effector error)
    min_clearance_m: float = float("inf")
    commands_rejected: int = 0
    commands_clamped: int = 0
    commands_held: int = 0
    commands_sent: int = 0
    events: list[tuple[float, str, str]] = field(default_factory=list)
    gestures: list[tuple[float, str, str]] = field(default_factory=list)
    grasps: list[dict[str, Any]] = field(default_factory=list)
    operator_done: bool = False

    def summary(self) -> dict[str, Any]:
        """The figures of this run."""
        wrist_err = [float(np.linalg.norm(e - t)) for e, t in zip(self.wrist_est, self.wrist_true, strict=True)
                     if e is not None]
        ee_err = [float(np.linalg.norm(h - t)) for h, t, f in
                  zip(self.hand_body, self.target_true_body, self.following, strict=True) if f]
        return {
            "mode": self.mode,
            "objects_total": self.objects_total,
            "objects_placed": len(self.objects_placed),
            "placed": sorted(self.objects_placed),
            "success": self.objects_total > 0 and len(self.objects_placed) == self.objects_total,
            "duration_s": round(self.duration_s, 2),
            "wrist_error_m": summary_stats(wrist_err),
            "ee_error_m": summary_stats(ee_err),
            "ee_error_ticks": {"counted": len(ee_err), "blocked_by_contact": self.blocked_ticks},
            "min_clearance_m": None if not np.isfinite(self.min_clearance_m) else round(self.min_clearance_m, 4),
            "commands_sent": self.commands_sent,
            "commands_rejected": self.commands_rejected,
            "commands_clamped": self.commands_clamped,
            "commands_held": self.commands_held,
            "latency_ms": summary_stats(self.latency_ms),
            "gesture_events": [{"t_s": round(t, 2), "gesture": g, "mode": m} for t, g, m in self.gestures],
            "mode_events": [{"t_s": round(t, 2), "event": e, "mode": m} for t, e, m in self.events],
            "grasps": self.grasps,
            "operator_finished": self.operator_done,
        }

    def plot(self, out_dir: Path) -> list[str]:
        """Write the run's plots; return their file names."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        names = []
        t = np.asarray(self.tick_t_s)
        if len(t):
            truth = np.asarray(self.target_true_body)
            est = np.array([np.full(3, np.nan) if e is None else e for e in self.target_est_body])
            hand = np.asarray(self.hand_body)
            fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True, constrained_layout=True)
            for i, axis in enumerate("xyz"):
                axes[i].plot(t, truth[:, i], "k-", lw=1.2, label="target from the true wrist")
                axes[i].plot(t, est[:, i], "C1-", lw=0.8, label="target from the estimated wrist")
                axes[i].plot(t, hand[:, i], "C0-", lw=1.2, label="robot hand")
                axes[i].set_ylabel(f"{axis} [m] (body)")
            axes[0].legend(loc="upper right", fontsize=8)
            axes[0].set_title(f"{self.mode}: wrist-driven target vs robot hand")
            axes[2].set_xlabel("time [s]")
            names.append(f"{self.mode}_tracking.png")
            fig.savefig(out_dir / names[-1], dpi=80)
            plt.close(fig)
        if self.wrist_true:
            err = [np.nan if e is None else float(np.linalg.norm(e - w)) for e, w in
                   zip(self.wrist_est, self.wrist_true, strict=True)]
            fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
            ax.scatter(self.wrist_speed_mps, err, s=5)
            ax.set_xlabel("wrist speed [m/s]")
            ax.set_ylabel("wrist position error [m]")
            ax.set_title(f"{self.mode}: wrist error against speed")
            names.append(f"{self.mode}_error_vs_speed.png")
            fig.savefig(out_dir / names[-1], dpi=80)
            plt.close(fig)
        if self.gestures or self.events:
            fig, ax = plt.subplots(figsize=(10, 2.8), constrained_layout=True)
            labels = sorted({g for _, g, _ in self.gestures})
            for t_s, g, _ in self.gestures:
                ax.plot([t_s], [labels.index(g)], "C0|", ms=12)
            ax.set_yticks(range(len(labels)), labels)
            for t_s, e, _ in self.events:
                ax.axvline(t_s, color="C3", lw=0.6)
                ax.text(t_s, len(labels) - 0.4, e, rotation=90, fontsize=6, va="top")
            ax.set_xlabel("time [s]")
            ax.set_title(f"{self.mode}: gestures (debounced) and controller events")
            names.append(f"{self.mode}_timeline.png")
            fig.savefig(out_dir / names[-1], dpi=80)
            plt.close(fig)
        return names


def write_report(out_dir: Path, runs: list[RunLog], extra: dict[str, Any]) -> dict[str, Any]:
    """Write ``report.json``, the plots and ``report.html``; return the report."""
    out_dir.mkdir(parents=True, exist_ok=True)
    per_mode = {run.mode: run.summary() for run in runs}
    total = sum(r["objects_total"] for r in per_mode.values())
    placed = sum(r["objects_placed"] for r in per_mode.values())
    report: dict[str, Any] = {
        "objects_total": total,
        "objects_placed": placed,
        "success": {**{m: r["success"] for m, r in per_mode.items()}, "overall": total > 0 and placed == total},
        "duration_s": round(sum(r["duration_s"] for r in per_mode.values()), 2),
        "modes": per_mode,
        **extra,
    }
    for key in ("wrist_error_m", "ee_error_m", "latency_ms"):
        report[key] = {m: r[key] for m, r in per_mode.items()}
    report["min_clearance_m"] = min((r["min_clearance_m"] for r in per_mode.values()
                                     if r["min_clearance_m"] is not None), default=None)
    report["commands_rejected"] = sum(r["commands_rejected"] for r in per_mode.values())
    report["commands_clamped"] = sum(r["commands_clamped"] for r in per_mode.values())
    report["gesture_events"] = [{**g, "run": m} for m, r in per_mode.items() for g in r["gesture_events"]]
    plots = [name for run in runs for name in run.plot(out_dir)]
    (out_dir / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    (out_dir / "report.html").write_text(_html(report, plots))
    return report


def _html(report: dict[str, Any], plots: list[str]) -> str:
    def cell(v: Any) -> str:
        if isinstance(v, dict):
            return ", ".join(f"{k} {cell(x)}" for k, x in v.items() if k != "n")
        if isinstance(v, float):
            return f"{v:.4g}"
        return html.escape(str(v))

    rows = []
    keys = ("success", "objects_placed", "objects_total", "duration_s", "wrist_error_m", "ee_error_m",
            "min_clearance_m", "commands_sent", "commands_clamped", "commands_rejected", "commands_held",
            "latency_ms")
    modes = report["modes"]
    rows.append("<tr><th></th>" + "".join(f"<th>{html.escape(m)}</th>" for m in modes) + "</tr>")
    for k in keys:
        rows.append(f"<tr><td>{k}</td>" + "".join(f"<td>{cell(r.get(k))}</td>" for r in modes.values()) + "</tr>")
    grasp_rows = "".join(f"<tr><td>{html.escape(m)}</td><td>{cell(g)}</td></tr>" for m, r in modes.items()
                         for g in r["grasps"])
    images = "".join(f'<figure><img src="{html.escape(p)}" alt="{html.escape(p)}"/><figcaption>{html.escape(p)}'
                     "</figcaption></figure>" for p in plots)
    goals = "".join(f"<li>{html.escape(k)}: {'met' if v else '<b>not met</b>'}</li>"
                    for k, v in report.get("goals", {}).items())
    verdict = "all objects placed" if report["success"]["overall"] else "NOT all objects placed"
    scenario = html.escape(str(report.get("scenario")))
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>camteleop demo report</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1100px}}td,th{{border:1px solid #ccc;padding:4px 8px}}
table{{border-collapse:collapse;margin:1em 0}}img{{max-width:100%}}</style></head><body>
<h1>camteleop demo: pick and place with the virtual operator</h1>
<p><b>{report['objects_placed']} of {report['objects_total']} objects placed ({verdict})</b>,
{report['duration_s']} s of simulated time, seed {report.get('seed')}, scenario {scenario}.</p>
<h2>Goals</h2><ul>{goals}</ul>
<h2>Per mode</h2><table>{''.join(rows)}</table>
<h2>Grasp routine runs</h2><table>{grasp_rows or '<tr><td>none</td></tr>'}</table>
<h2>Plots</h2>{images}
</body></html>
"""
