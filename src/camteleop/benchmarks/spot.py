"""``camteleop bench spot``: command round-trip time and sustained command rate against the simulated Spot.

The simulated Spot runs in its own process (``camteleop sim-spot``, TLS on loopback), so client and robot do
not share an interpreter. For each case a :class:`~camteleop.robots.spot.SpotRobot` connects (full start-up),
a feeder offers a new verified target every 5 ms for ``duration_s`` (a 5 cm circle around the ready pose at
0.5 Hz, 0.16 m/s; in joint mode a joint-space swing), and the link thread's statistics give the RPC round trips
and the rates actually sent. How far the arm trails the newest target (``tracking_error_m``, or ``_rad`` for
joints) shows what the streaming rate and trajectory duration buy.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import platform
import queue
import secrets
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from camteleop.config import SpotConfig
from camteleop.errors import CamTeleopError
from camteleop.geometry import Pose
from camteleop.robots.base import SafeCommand

log = logging.getLogger(__name__)

#: name -> SpotConfig overrides.
CASES: dict[str, dict[str, Any]] = {
    "pose_body_default_rate": {},
    "pose_body_max_rate": {"command_rate_hz": 500.0},
    "pose_body_max_rate_0.1s_trajectory": {"command_rate_hz": 500.0, "trajectory_duration_s": 0.1},
    "pose_odom_max_rate": {"command_rate_hz": 500.0, "frame": "odom"},
    "joint_max_rate": {"command_rate_hz": 500.0, "use_joint_commands": True},
}


class _SimSpotProcess:
    """``camteleop sim-spot`` in a subprocess; ``port`` and ``ca_cert`` once it printed its ready line."""

    def __init__(self, password: str, certs_dir: Path, timeout_s: float = 60.0) -> None:
        env = dict(os.environ, CAMTELEOP_SIM_SPOT_PASSWORD=password)
        self.ca_cert = certs_dir / "ca.pem"
        self._proc = subprocess.Popen([sys.executable, "-m", "camteleop", "sim-spot", "--port", "0",
                                       "--certs-dir", str(certs_dir)], stdout=subprocess.PIPE,
                                      stderr=subprocess.DEVNULL, text=True, env=env)
        lines: queue.Queue[str] = queue.Queue()

        def pump() -> None:
            for line in self._proc.stdout or ():
                lines.put(line)

        threading.Thread(target=pump, daemon=True).start()
        end = time.monotonic() + timeout_s
        while True:
            try:
                line = lines.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                self.close()
                raise CamTeleopError(f"camteleop sim-spot did not start within {timeout_s} s") from None
            if line.startswith("sim-spot ready on "):
                self.port = int(line.split()[3].rsplit(":", 1)[1])
                return

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()


def _run_case(base: SpotConfig, overrides: dict[str, Any], duration_s: float, password: str) -> dict[str, Any]:
    from camteleop.robots.spot import Credentials, SpotRobot

    cfg = dataclasses.replace(base, **overrides)
    t0 = time.perf_counter()
    with SpotRobot(cfg, credentials=Credentials("user", password)) as robot:
        startup_s = time.perf_counter() - t0
        start = robot.state()
        centre = start.body_T_hand.translation
        before = robot.link_stats()
        errors = []
        t_start = time.perf_counter()
        while (t := time.perf_counter() - t_start) < duration_s:
            s, c = np.sin(np.pi * t), np.cos(np.pi * t) - 1.0  # 0.5 Hz
            if cfg.use_joint_commands:  # joint space: sh0 and wr1 swing, el0 bends
                q = start.q_arm_rad + np.array([0.15 * s, 0.0, 0.1 * c, 0.0, 0.0, 0.2 * s])
                target = None
            else:  # a 5 cm circle in the body's y-z plane
                q = start.q_arm_rad
                target = Pose(start.body_T_hand.rotation, centre + 0.05 * np.array([0.0, s, c]))
            robot.command(SafeCommand(q, 0.5, time.time(), body_T_hand_target=target))
            if t > 1.0:  # after the first second, sample how far the arm trails the newest target
                state = robot.state()
                errors.append(float(np.max(np.abs(state.q_arm_rad - q))) if target is None else
                              float(np.linalg.norm(state.body_T_hand.translation - target.translation)))
            time.sleep(0.005)
        after = robot.link_stats()
    sent = after.commands_sent - before.commands_sent
    unit = "tracking_error_rad" if cfg.use_joint_commands else "tracking_error_m"
    return {"config": {k: getattr(cfg, k) for k in ("frame", "use_joint_commands", "command_rate_hz",
                                                      "state_rate_hz", "trajectory_duration_s")},
            "startup_s": round(startup_s, 3), "commands_per_s": round(sent / duration_s, 1),
            "states_per_s": round((after.states_read - before.states_read) / duration_s, 1),
            "rpc_errors": after.rpc_errors, "command_rtt_ms": after.command_rtt_ms, "state_rtt_ms": after.state_rtt_ms,
            unit: {"p50": round(float(np.percentile(errors, 50)), 4),
                   "p95": round(float(np.percentile(errors, 95)), 4)} if errors else {}}


def run(duration_s: float = 5.0, cases: tuple[str, ...] = tuple(CASES)) -> dict[str, Any]:
    """Run the cases against a fresh ``camteleop sim-spot`` process; returns plain-JSON figures."""
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        raise CamTeleopError(f"unknown spot benchmark case(s) {unknown}; choose from {list(CASES)}")
    password = secrets.token_urlsafe(12)
    with tempfile.TemporaryDirectory(prefix="camteleop-bench-spot-") as tmp:
        server = _SimSpotProcess(password, Path(tmp))
        try:
            base = SpotConfig(hostname="127.0.0.1", port=server.port, ca_cert=str(server.ca_cert))
            results = {name: _run_case(base, CASES[name], duration_s, password) for name in cases}
        finally:
            server.close()
    return {"benchmark": "spot", "transport": "bosdyn-client 5.2 -> camteleop sim-spot, TLS over loopback, "
                                                "separate processes",
            "duration_s": duration_s, "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version()},
            "cases": results}


__all__ = ["CASES", "run"]
