"""The live driver: :class:`~camteleop.teleop.loop.TeleopLoop` on wall time, a camera thread and a 100 Hz tick.

The demo drives the same loop on simulated time; here two threads share it:

* the camera thread owns the frame source: it opens it, builds the loop (calibration reads the source, so it
  runs there too), then reads frames and runs perception. A GL context (the virtual operator's renderer) or a
  camera SDK belongs to the thread that made it, so nothing else touches the source. A camera timeout becomes
  a "no frame" observation without a wrist position: the controller holds arm and gripper, and between
  timeouts the command goes stale and the safety layer holds.
* the calling thread ticks the loop at ``safety.rate_hz`` on ``time.monotonic``, advances a simulated robot's
  physics by the wall time that passed (a real robot's physics runs on the robot), and shows the operator view.

Only :meth:`TeleopLoop.accept` and :meth:`TeleopLoop.tick` run under the shared lock; perception itself runs
unlocked, so a slow tracker delays the next observation, never a tick. The run ends on Ctrl-C, window close,
``duration_s``, the end of a recording, or ``stop_event``; then the camera thread stops, the robot holds
(``robot.stop()``) and the source and pipeline close.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from camteleop.cameras.base import EndOfStream, FrameSource
from camteleop.errors import CameraError, CameraTimeoutError, CamTeleopError
from camteleop.robots.base import RobotBackend
from camteleop.telemetry.overlay import draw_overlay
from camteleop.teleop.loop import TeleopLoop, TickRecord
from camteleop.types import RGBDFrame

log = logging.getLogger(__name__)

#: Most simulated time one tick may catch up, seconds: physics slower than real time drops the rest (counted).
MAX_PHYSICS_STEP_S = 0.1
#: The operator window is polled for key presses and closing at least this often, seconds.
WINDOW_POLL_S = 0.05
#: How long shutdown waits for the camera thread beyond the camera's own timeout, seconds.
JOIN_SLACK_S = 2.0


def has_display() -> bool:
    """Whether a window can be opened (an X11 or Wayland display is set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _release_gl_context() -> None:
    """Unbind the EGL context this thread made current (the virtual operator's renderer).

    An EGL context is bound to the thread that made it current, and a thread that ends does not unbind it: the
    renderer's cleanup on another thread (garbage collection on the main thread) would then fail.
    """
    if "mujoco.egl" in sys.modules:
        from OpenGL import EGL

        EGL.eglReleaseThread()


@dataclass
class LiveStats:
    """What a live run did.

    Attributes:
        ticks: Control ticks run.
        overruns: Ticks that finished after the next tick's deadline (that deadline is skipped, not bunched).
        frames: Frames read and processed.
        timeouts: Camera timeouts (each one a "no frame" observation).
        duration_s: Wall time from the first tick to the stop, seconds.
        stop_reason: "duration", "interrupted", "window closed", "source ended", "stop requested" or
            "camera failed: ...".
        safety: The safety layer's counters (commands sent, held, rejected, ...).
        tick_ms: Work per tick (tick + physics + window) p50/p99/max, milliseconds.
        physics_dropped_s: Wall time the simulated physics could not keep up with (not simulated), seconds.
    """

    ticks: int = 0
    overruns: int = 0
    frames: int = 0
    timeouts: int = 0
    duration_s: float = 0.0
    stop_reason: str = ""
    safety: dict[str, float | int] = field(default_factory=dict)
    tick_ms: dict[str, float] = field(default_factory=dict)
    physics_dropped_s: float = 0.0

    @property
    def tick_rate_hz(self) -> float:
        """Ticks per second of wall time."""
        return self.ticks / self.duration_s if self.duration_s > 0 else 0.0

    @property
    def frame_rate_hz(self) -> float:
        """Frames per second of wall time."""
        return self.frames / self.duration_s if self.duration_s > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values."""
        out = dataclasses.asdict(self)
        # Strict JSON has no Infinity (the safety layer's clearance before anything was checked).
        out["safety"] = {k: v if math.isfinite(v) else None for k, v in self.safety.items()}
        out["duration_s"] = round(self.duration_s, 3)
        out["physics_dropped_s"] = round(self.physics_dropped_s, 3)
        out["tick_rate_hz"] = round(self.tick_rate_hz, 2)
        out["frame_rate_hz"] = round(self.frame_rate_hz, 2)
        return out

    def summary(self) -> str:
        """One line for the log."""
        s = self.safety
        return (f"live run stopped ({self.stop_reason}) after {self.duration_s:.1f} s: {self.ticks} ticks "
                f"({self.tick_rate_hz:.1f} Hz, {self.overruns} overruns), {self.frames} frames "
                f"({self.frame_rate_hz:.1f} Hz, {self.timeouts} timeouts); commands sent {s.get('commands_sent', 0)}, "
                f"held {s.get('held', 0)}, rejected {s.get('commands_rejected', 0)}")


class OperatorWindow:
    """The operator's camera view with overlays, in an OpenCV window (create it on the thread that shows it).

    Closing the window, ``q`` or Esc asks the run to stop.

    Args:
        title: The window title.
    """

    def __init__(self, title: str = "camteleop") -> None:
        import cv2

        self._cv2 = cv2
        self.title = title
        cv2.namedWindow(title, cv2.WINDOW_AUTOSIZE)
        self._shown = False
        self.closed = False

    def show(self, image_rgb: np.ndarray | None) -> None:
        """Show an image (None: only process window events); sets :attr:`closed` when the operator closed it."""
        cv2 = self._cv2
        if self.closed:
            return
        # Before the first imshow the window may not be mapped yet: only a shown window can have been closed.
        # Look before showing again: imshow would re-open a window the operator closed.
        if self._shown:
            try:
                visible = cv2.getWindowProperty(self.title, cv2.WND_PROP_VISIBLE)
            except cv2.error:  # the Qt back end raises for a window that no longer exists
                visible = -1.0
            if visible < 1:
                self.closed = True
                return
        if image_rgb is not None:
            cv2.imshow(self.title, cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
            self._shown = True
        if cv2.waitKey(1) & 0xFF in (ord("q"), 27):
            self.closed = True

    def close(self) -> None:
        """Destroy the window (safe to call twice)."""
        try:
            self._cv2.destroyWindow(self.title)
            self._cv2.waitKey(1)
        except self._cv2.error:  # already destroyed by the window manager
            pass
        self.closed = True


class _WallClockPhysics:
    """Keeps an in-process simulation's time with the wall clock.

    ``advance(dt_s)`` runs a whole number of physics steps and returns the simulated time; what it ran short or
    long is carried to the next call, so simulated time tracks wall time without drifting.
    """

    def __init__(self, advance: Callable[[float], float], now_s: float) -> None:
        self.advance = advance
        self._last_s = now_s
        self._owed_s = 0.0
        self._sim_s: float | None = None
        self.dropped_s = 0.0

    def catch_up(self, now_s: float) -> None:
        """Advance the simulation by the wall time since the last call."""
        self._owed_s += now_s - self._last_s
        self._last_s = now_s
        if self._owed_s > MAX_PHYSICS_STEP_S:
            if not self.dropped_s:
                log.warning("the simulation runs slower than real time: %.3f s of physics skipped (more may "
                            "follow, counted in physics_dropped_s)", self._owed_s - MAX_PHYSICS_STEP_S)
            self.dropped_s += self._owed_s - MAX_PHYSICS_STEP_S
            self._owed_s = MAX_PHYSICS_STEP_S
        if self._owed_s <= 0.0:
            return
        sim_s = float(self.advance(self._owed_s))
        self._owed_s -= self._owed_s if self._sim_s is None else sim_s - self._sim_s
        self._sim_s = sim_s


class _CameraThread(threading.Thread):
    """Owns the source: opens it, builds the loop on it, then reads and perceives until told to stop."""

    def __init__(self, source: FrameSource, loop_for: Callable[[FrameSource], TeleopLoop], lock: threading.Lock,
                 clock: Callable[[], float], stop: threading.Event, want_view: bool,
                 on_view: Callable[[np.ndarray], None] | None = None) -> None:
        super().__init__(name="camera", daemon=True)  # a driver stuck in read() must not keep the process alive
        self.source = source
        self.loop_for = loop_for
        self.lock = lock
        self.clock = clock
        self.stop = stop
        self.want_view = want_view
        self.on_view = on_view
        self.ready: Future[TeleopLoop] = Future()
        self.frames = 0
        self.timeouts = 0
        self.ended: str | None = None  # why the source stopped ("source ended", "camera failed: ...")
        self.error: BaseException | None = None  # an unexpected failure, re-raised by the driver
        self._view_lock = threading.Lock()
        self._view: np.ndarray | None = None

    def take_view(self) -> np.ndarray | None:
        """The newest operator view with overlays not yet shown (None if none)."""
        with self._view_lock:
            view, self._view = self._view, None
        return view

    def run(self) -> None:
        loop: TeleopLoop | None = None
        try:
            try:
                self.source.open()
                loop = self.loop_for(self.source)
            except BaseException as exc:
                self.ready.set_exception(exc)
                return
            self.ready.set_result(loop)
            self._perceive(loop)
        except BaseException as exc:  # a bug: hand it to the driver, which re-raises it after cleanup
            self.error = exc
            self.stop.set()
        finally:
            if loop is not None:
                loop.pipeline.close()
            self.source.close()
            _release_gl_context()

    def _perceive(self, loop: TeleopLoop) -> None:
        stalled_since: float | None = None
        while not self.stop.is_set():
            frame: RGBDFrame | None
            try:
                frame = self.source.read()
            except EndOfStream as exc:
                log.info("%s", exc)
                self.ended = "source ended"
                break
            except CameraTimeoutError as exc:
                frame = None
                if stalled_since is None:
                    log.warning("camera stopped delivering (%s): the arm holds until frames come back", exc)
            except CameraError as exc:
                log.error("camera failed: %s; stopping (the arm holds)", exc)
                self.ended = f"camera failed: {exc}"
                break
            now = self.clock()  # arrival time: the command's age counts from here
            if frame is None:
                self.timeouts += 1
                stalled_since = now if stalled_since is None else stalled_since
                # The filter counts the missing frame, but a timeout is timeout_s without frames, not one dropped
                # frame: no coasting wrist estimate, so the controller holds at once instead of re-sending it.
                obs = dataclasses.replace(loop.pipeline.no_frame(now, -1), p_wrist_marker=None)
            else:
                if stalled_since is not None:
                    log.info("camera frames are back after %.1f s", now - stalled_since)
                    stalled_since = None
                self.frames += 1
                obs = loop.pipeline.process(frame)
            with self.lock:
                obs = loop.accept(obs, now)
            if (self.want_view or self.on_view is not None) and frame is not None:
                view = draw_overlay(frame.color, obs, frame.intrinsics, loop.pipeline.camera_T_marker,
                                    loop.cfg.marker.size_m)
                if self.on_view is not None:
                    self.on_view(view)
                if self.want_view:
                    with self._view_lock:
                        self._view = view
        self.stop.set()


def run_live(loop_for: Callable[[FrameSource], TeleopLoop], source: FrameSource, robot: RobotBackend, *,
             physics: Callable[[float], float] | None = None, duration_s: float | None = None,
             stop_event: threading.Event | None = None, window: OperatorWindow | None = None,
             on_tick: Callable[[TeleopLoop, TickRecord], None] | None = None,
             on_view: Callable[[np.ndarray], None] | None = None) -> LiveStats:
    """Run the teleoperation loop live until Ctrl-C, window close, ``duration_s``, source end or ``stop_event``.

    Args:
        loop_for: Builds the loop on the open source: calibrate on it (or load a calibration), build the pipeline,
            controller and safety layer. It runs on the camera thread; its errors (no marker in view) are raised
            here before anything moves.
        source: The frame source, not opened yet: the camera thread opens and closes it.
        robot: The robot the loop's safety layer wraps; held with ``robot.stop()`` at the end.
        physics: For a robot simulated in this process: advances its physics by about a number of seconds and
            returns the simulated time (``SimRobot.advance``). Called after every tick so that simulated time
            keeps with wall time. None for a robot whose physics runs elsewhere (a real Spot, ``camteleop
            sim-spot``).
        duration_s: Stop after this much wall time of ticking, seconds (None: run until stopped).
        stop_event: Set it (from any thread) to stop the run.
        window: Show the operator view here (None: headless). Create it on the calling thread.
        on_tick: Called after each tick on the calling thread (telemetry, tests, custom stop conditions).
        on_view: Called on the camera thread with every frame's operator view with overlays (RGB; a video).

    Returns:
        The run's statistics; also logged as one line.

    Raises:
        CamTeleopError: The source could not be opened or ``loop_for`` failed (e.g. calibration).
    """
    stop = stop_event if stop_event is not None else threading.Event()
    lock = threading.Lock()
    t0 = time.monotonic()

    def clock() -> float:
        return time.monotonic() - t0  # one clock for observations and ticks, starting near zero for the logs

    camera = _CameraThread(source, loop_for, lock, clock, stop, want_view=window is not None, on_view=on_view)
    stats = LiveStats()
    work_ms: list[float] = []
    loop: TeleopLoop | None = None
    camera.start()
    try:
        loop = camera.ready.result()  # calibration errors surface here
        stats.stop_reason = _tick_until_stopped(loop, camera, lock, clock, stop, stats, work_ms, physics,
                                                duration_s, window, on_tick)
    except KeyboardInterrupt:
        stats.stop_reason = "interrupted"
    finally:
        stop.set()
        _shutdown(camera, robot, window, source)
    stats.frames, stats.timeouts = camera.frames, camera.timeouts
    if camera.error is not None:
        raise camera.error
    if loop is None:  # interrupted before the loop was built
        return stats
    stats.safety = loop.safety.counters.to_dict()
    if work_ms:
        ms = np.asarray(work_ms)
        stats.tick_ms = {"p50": round(float(np.percentile(ms, 50)), 3), "p99": round(float(np.percentile(ms, 99)), 3),
                         "max": round(float(ms.max()), 3)}
    log.info("%s", stats.summary())
    return stats


def _tick_until_stopped(loop: TeleopLoop, camera: _CameraThread, lock: threading.Lock, clock: Callable[[], float],
                        stop: threading.Event, stats: LiveStats, work_ms: list[float],
                        physics: Callable[[float], float] | None, duration_s: float | None,
                        window: OperatorWindow | None,
                        on_tick: Callable[[TeleopLoop, TickRecord], None] | None) -> str:
    period_s = 1.0 / loop.cfg.safety.rate_hz
    log.info("live: ticking at %.0f Hz on wall time; Ctrl-C%s stops", loop.cfg.safety.rate_hz,
             ", q or closing the window" if window is not None else "")
    start = clock()
    deadline = start
    sim = _WallClockPhysics(physics, start) if physics is not None else None
    next_poll = start
    reason = "stop requested"
    try:
        while not stop.is_set():
            now = clock()
            if duration_s is not None and now - start >= duration_s:
                reason = "duration"
                break
            with lock:
                record = loop.tick(now)
            stats.ticks += 1
            if sim is not None:
                sim.catch_up(clock())
            if window is not None:
                view = camera.take_view()
                if view is not None or now >= next_poll:
                    window.show(view)
                    next_poll = now + WINDOW_POLL_S
                if window.closed:
                    reason = "window closed"
                    break
            if on_tick is not None:
                on_tick(loop, record)
            done = clock()
            work_ms.append((done - now) * 1e3)
            deadline += period_s
            if done > deadline:
                stats.overruns += 1
                deadline = done  # skip the missed deadline rather than run a burst of late ticks
            else:
                stop.wait(deadline - done)
        else:
            reason = camera.ended or ("camera thread failed" if camera.error is not None else "stop requested")
    finally:
        stats.duration_s = clock() - start
        stats.physics_dropped_s = sim.dropped_s if sim is not None else 0.0
    return reason


def _shutdown(camera: _CameraThread, robot: RobotBackend, window: OperatorWindow | None,
              source: FrameSource) -> None:
    camera.join(timeout=source.cfg.timeout_s + JOIN_SLACK_S)
    if camera.is_alive():
        log.warning("the camera thread did not stop within %.1f s (a driver stuck in read()); leaving it",
                    source.cfg.timeout_s + JOIN_SLACK_S)
    if robot.is_connected:
        try:
            robot.stop()  # the safety layer's last command may be a move: hold where the arm is now
        except CamTeleopError as exc:
            log.warning("could not hold the robot at shutdown: %s", exc)
    if window is not None:
        window.close()


__all__ = ["LiveStats", "OperatorWindow", "has_display", "run_live"]
