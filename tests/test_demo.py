"""The demo end to end (short scenario, both modes): the virtual operator, perception, shared control, the
grasp routine, the safety layer and the simulated Spot, and the report it writes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("mink")
pytest.importorskip("ompl")

from camteleop.cli import main

REQUIRED = ("objects_total", "objects_placed", "success", "duration_s", "wrist_error_m", "ee_error_m",
            "min_clearance_m", "commands_rejected", "commands_clamped", "latency_ms", "gesture_events")


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("demo")
    rc = main(["demo", "--scenario", "short", "--mode", "both", "--seed", "1", "--out", str(out)])
    data = json.loads((out / "report.json").read_text())
    data["_rc"] = rc
    return data, out


def test_both_modes_place_the_object(report: tuple[dict, Path]) -> None:
    data, _ = report
    assert data["objects_total"] == 2 and data["objects_placed"] == 2
    assert data["success"] == {"manual": True, "semi": True, "overall": True}
    semi = data["modes"]["semi"]
    stages = [g["stage"] for g in semi["grasps"]]
    assert "succeeded" in stages and "failed" not in stages, stages


def test_report_holds_the_figures_and_meets_the_goals(report: tuple[dict, Path]) -> None:
    data, out = report
    for key in REQUIRED:
        assert key in data, key
    for mode in ("manual", "semi"):
        m = data["modes"][mode]
        assert m["wrist_error_m"]["n"] > 100 and m["wrist_error_m"]["mean"] < 0.03
        assert m["ee_error_m"]["n"] > 50
        assert m["latency_ms"]["p50"] is not None and m["latency_ms"]["p99"] >= m["latency_ms"]["p50"]
        assert m["min_clearance_m"] is not None and m["min_clearance_m"] >= 0.0
        modes_seen = {e["mode"] for e in m["gesture_events"]}
        assert mode in modes_seen
        assert {"fist", "open_palm"} <= {e["gesture"] for e in m["gesture_events"]}
    assert data["goals"]["all_objects_placed"] and data["goals"]["no_collision"]
    html = (out / "report.html").read_text()
    for mode in ("manual", "semi"):
        for plot in (f"{mode}_tracking.png", f"{mode}_error_vs_speed.png", f"{mode}_timeline.png"):
            assert plot in html
            assert (out / plot).stat().st_size > 5_000
    assert data["_rc"] == (0 if all(data["goals"].values()) else 1)
