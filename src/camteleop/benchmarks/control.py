"""``camteleop bench control``: IK and safety tick latency, collision checks per second, sim speed, OMPL planning.

The ticks are timed on the ``camteleop sim`` script (table, objects, post, shelf, storage box, body, floor, out
of reach, a tracking loss and a planned re-engagement) in the tabletop scene with every collision pair active.
Planning is timed on seeded start/goal pairs whose straight joint-space segment collides (so RRTConnect runs).
"""

from __future__ import annotations

import logging
import platform
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from camteleop.config import SafetyConfig, SimConfig

log = logging.getLogger(__name__)


def _ms(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e3
    return {"p50": round(float(np.percentile(a, 50)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "max": round(float(a.max()), 3), "n": len(samples)}


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _cpu_times() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs since boot from /proc/stat (Linux), or None."""
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    # user nice system idle iowait irq softirq steal [guest guest_nice, already counted in user and nice]
    return (fields[7], sum(fields[:8])) if len(fields) >= 8 else None


def _steal_percent(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """Per cent of the CPU time the hypervisor gave to other machines while the benchmark ran.

    On a virtual machine with busy neighbours the figures are that much slower than this CPU's own.
    """
    if before is None or after is None or after[1] <= before[1]:
        return None
    return round(100.0 * (after[0] - before[0]) / (after[1] - before[1]), 1)


def run(ticks: int = 1500, plans: int = 5, scene: str = "tabletop", seed: int = 1) -> dict[str, Any]:
    """Run every case and return the figures (plain JSON types).

    Args:
        ticks: Safety ticks timed along the scripted path.
        plans: OMPL queries timed.
        scene: Scene name.
        seed: Seed of the random configurations and of OMPL.
    """
    from camteleop.cli.sim import scripted_commands
    from camteleop.robots.sim import SimRobot
    from camteleop.safety import SafetyLayer

    cpu_before = _cpu_times()
    cfg = SafetyConfig()
    sim_cfg = SimConfig(scene=scene, initial_pose="ready", camera_width=64, camera_height=48)
    with SimRobot(sim_cfg) as robot:
        layer = SafetyLayer(robot, robot.scene, cfg, planner_seed=seed)
        ik_s: list[float] = []
        pairs: list[int] = []
        step = layer.ik.step

        def timed_step(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            out = step(*args, **kwargs)
            ik_s.append(time.perf_counter() - t0)
            pairs.append(out.constrained_pairs)
            return out

        layer.ik.step = timed_step  # type: ignore[method-assign]  # time the real IK inside the real tick
        state_s: list[float] = []
        read = robot.state

        def timed_state() -> Any:
            t0 = time.perf_counter()
            out = read()
            state_s.append(time.perf_counter() - t0)
            return out

        tick_s: list[float] = []
        follow_s: list[float] = []
        sent_q: list[np.ndarray] = []
        p0 = robot.state().body_T_hand.translation
        robot.state = timed_state  # type: ignore[method-assign]  # the tick's robot read (the backend's cost)
        for k, cmd in enumerate(scripted_commands(layer.dt_s, ticks, (float(p0[0]), float(p0[1]), float(p0[2])))):
            t0 = time.perf_counter()
            decision = layer.tick(cmd, k * layer.dt_s)
            dt = time.perf_counter() - t0
            tick_s.append(dt)
            if decision.action == "follow":
                follow_s.append(dt)
            if decision.sent is not None:
                sent_q.append(np.asarray(decision.sent.q_arm_rad))
            robot.advance(layer.dt_s)
        layer.ik.step = step  # type: ignore[method-assign]
        robot.state = read  # type: ignore[method-assign]
        sim = _sim_speed(robot)
        checks = _check_rate(layer, sent_q, seed)
        planning = _planning(layer, plans, seed)
        counters = layer.counters
    results: dict[str, Any] = {
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": _cores(),
                    "python": platform.python_version(), "cpu_steal_percent": _steal_percent(cpu_before, _cpu_times())},
        "scene": scene,
        "ik_step_ms": _ms(ik_s),
        "ik_constrained_pairs": {"mean": round(float(np.mean(pairs)), 1), "max": int(np.max(pairs))},
        "safety_tick_ms": _ms(tick_s),
        "safety_tick_follow_ms": _ms(follow_s),
        "robot_state_in_tick_ms": _ms(state_s),
        "collision_checks_per_s": checks,
        "sim": sim,
        "planning": planning,
        "decisions": counters.to_dict(),
    }
    results["goals"] = {
        "ik_plus_safety_tick_p99_below_3ms": results["safety_tick_follow_ms"]["p99"] < 3.0,
        "collision_checks_above_50000_per_s": checks["is_valid"] > 50_000,
        "sim_above_5x_realtime": sim["realtime_factor"] > 5.0,
    }
    return results


def _sim_speed(robot: Any, steps: int = 3000) -> dict[str, float]:
    robot.step(10)
    t0 = time.perf_counter()
    robot.step(steps)
    wall = time.perf_counter() - t0
    return {"steps_per_s": round(steps / wall, 1), "timestep_s": robot.timestep_s,
            "realtime_factor": round(steps * robot.timestep_s / wall, 2)}


def _rate(fn: Callable[[np.ndarray], Any], qs: list[np.ndarray], repeats: int = 3) -> float:
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for q in qs:
            fn(q)
        best = max(best, len(qs) / (time.perf_counter() - t0))
    return round(best, 0)


def _mujoco_only(checker: Any) -> Callable[[np.ndarray], Any]:
    """The two MuJoCo calls of a yes/no check with nothing around them, on a model like the checker's lean one.

    Its rate is the ceiling for any checker that calls MuJoCo once per configuration, at this moment of the machine.
    """
    from camteleop.mjrender import import_mujoco
    from camteleop.safety.collision import _MIN_CONTACT_M, CollisionModel

    mujoco = import_mujoco()
    col = checker.collision
    lean = CollisionModel(checker.scene, contact_distance_m=max(checker.margin_m, _MIN_CONTACT_M),
                          self_contact_distance_m=max(checker.self_margin_m, _MIN_CONTACT_M))
    for name in col.object_names:
        lean.set_object_pose(name, col.object_pose(name))
    lean.set_excluded_objects(col.excluded_objects)
    model, data, arm = lean.model, lean.data, lean.arm_q
    kinematics, collision = mujoco.mj_kinematics, mujoco.mj_collision

    def calls(q: np.ndarray) -> None:
        data.qpos[arm] = q
        kinematics(model, data)
        collision(model, data)

    return calls


def _check_rate(layer: Any, sent_q: list[np.ndarray], seed: int) -> dict[str, float]:
    checker = layer.checker
    rng = np.random.default_rng(seed)
    lower, upper = layer.planner.lower_rad, layer.planner.upper_rad
    random_q = [rng.uniform(lower, upper) for _ in range(3000)]
    free = [q for q in random_q if checker.is_valid(q, 0.0)]
    path_q = sent_q[::2]
    mixed = path_q + free
    return {
        "is_valid": _rate(lambda q: checker.is_valid(q, 0.0), mixed),
        "mujoco_calls_only": _rate(_mujoco_only(checker), mixed),
        "is_valid_random_any": _rate(lambda q: checker.is_valid(q, 0.0), random_q),
        "check_with_distance": _rate(lambda q: checker.check(q, 0.0), mixed),
        "configurations": len(mixed),
        "random_free_fraction": round(len(free) / len(random_q), 3),
    }


def _planning(layer: Any, n: int, seed: int) -> dict[str, Any]:
    checker, planner = layer.checker, layer.planner
    rng = np.random.default_rng(seed + 1)
    lower, upper = planner.lower_rad, planner.upper_rad
    times: list[float] = []
    ok = 0
    tries = 0
    while len(times) < n and tries < 2000:
        tries += 1
        a, b = rng.uniform(lower, upper), rng.uniform(lower, upper)
        if not (checker.is_valid(a, 0.0) and checker.is_valid(b, 0.0)):
            continue
        if checker.check_segment(a, b, 0.0, planner.check_step_rad).ok:
            continue  # straight segment free: no search needed
        result = planner.plan(a, b, 0.0)
        times.append(result.planning_time_s)
        ok += int(result.ok)
    return {"queries": len(times), "solved": ok, "time_ms": _ms(times) if times else None,
            "timeout_s": planner.config.plan_timeout_s}


__all__ = ["run"]
