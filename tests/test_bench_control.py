"""`camteleop bench control` on a short run: every figure is there and plausible (speed is not judged here)."""

from __future__ import annotations

import json

import pytest

from camteleop.benchmarks import control


def test_bench_control_reports_every_figure_of_a_short_run() -> None:
    r = control.run(ticks=120, plans=1)
    json.dumps(r)  # plain JSON types
    for key in ("ik_step_ms", "safety_tick_ms", "safety_tick_follow_ms", "robot_state_in_tick_ms"):
        t = r[key]
        assert 0.0 < t["p50"] <= t["p99"] <= t["max"], key
    assert r["safety_tick_ms"]["n"] == 120
    checks = r["collision_checks_per_s"]
    assert checks["is_valid"] > 0 and checks["check_with_distance"] > 0 and checks["mujoco_calls_only"] > 0
    assert 0.0 < checks["random_free_fraction"] < 1.0  # random joints: some collide, some are free
    assert r["sim"]["realtime_factor"] > 0.0
    assert r["decisions"]["ticks"] == 120 and r["decisions"]["rejected_collision"] == 0
    assert set(r["goals"]) == {"ik_plus_safety_tick_p99_below_3ms", "collision_checks_above_50000_per_s",
                               "sim_above_5x_realtime"}
    steal = r["machine"]["cpu_steal_percent"]
    assert steal is None or 0.0 <= steal <= 100.0


def test_cpu_steal_share_from_two_readings() -> None:
    assert control._steal_percent((100, 1000), (150, 1200)) == pytest.approx(25.0)
    assert control._steal_percent(None, (150, 1200)) is None
    assert control._steal_percent((100, 1000), (100, 1000)) is None  # no time passed
    now = control._cpu_times()
    assert now is None or 0 <= now[0] <= now[1]
