"""``SpotRobot``: the Boston Dynamics Spot arm through bosdyn-client 5.2 (extra ``spot``).

Start-up (:meth:`SpotRobot.connect`), each step failing with its own clear error: credentials (the SDK's
``BOSDYN_CLIENT_USERNAME``/``BOSDYN_CLIENT_PASSWORD`` or a prompt, never from files) -> TLS channel (optional CA
file, port) -> log in -> time sync -> arm present -> e-stop not engaged -> lease (never taken from another
client unless ``spot.take_lease``) and its keep-alive -> motor power (with a timeout) -> stand -> unstow.
:meth:`SpotRobot.disconnect` always runs the reverse: stow, optionally power off, return the lease.

Streaming: :meth:`SpotRobot.command` never blocks on the network. It stores the latest verified command; a link
thread sends it at ``spot.command_rate_hz`` as one synchronized command (``arm_pose_command`` in
``spot.frame`` with a short trajectory plus ``claw_gripper_open_fraction_command``, or ``arm_joint_command``
with the safety layer's joints) and polls the robot state at ``spot.state_rate_hz``.

Faults: an RPC error or timeout stops commanding (the arm holds at its last short target); the link is retried
with exponential back-off and :meth:`command`/:meth:`state` raise :class:`SpotConnectionError` until it is
back, when a hold command goes out first. A lost lease, an engaged e-stop, motors turned off or a refused
command latch a fault: every later call raises it until the operator reconnects. Nothing resumes silently.

Frames: ``body_T_hand`` in :class:`~camteleop.robots.base.RobotState` and the targets of
:class:`~camteleop.robots.base.SafeCommand` are in the Spot ``body`` frame; the SDK's quaternions are (w, x, y, z).
``RobotState.t_s`` is the acquisition time in the local clock (``time.time()``), converted with time sync.
"""

from __future__ import annotations

import collections
import dataclasses
import getpass
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from camteleop.config import SpotConfig
from camteleop.errors import ConfigError, DependencyError, InvalidInputError
from camteleop.geometry import Pose, matrix_from_quat_xyzw, quat_xyzw_from_matrix
from camteleop.robots.base import (
    ARM_JOINT_NAMES,
    RobotBackend,
    RobotDisconnectedError,
    RobotError,
    RobotState,
    SafeCommand,
    clip_to_limits,
)
from camteleop.types import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

HAND_COLOR_SOURCE = "hand_color_image"
HAND_DEPTH_SOURCE = "hand_depth_in_hand_color_frame"
#: Per-pixel object ids (1 + index in the scene's objects, 0 = none): served by ``camteleop sim-spot`` only.
HAND_SEGMENTATION_SOURCE = "hand_segmentation_image"
_API_JOINTS = tuple(f"arm0.{n}" for n in ARM_JOINT_NAMES)
#: Manipulation API states after which a grasp is over.
GRASP_TERMINAL_STATES = ("MANIP_STATE_GRASP_SUCCEEDED", "MANIP_STATE_GRASP_FAILED",
                         "MANIP_STATE_GRASP_PLANNING_NO_SOLUTION", "MANIP_STATE_GRASP_FAILED_TO_RAYCAST_INTO_MAP",
                         "MANIP_STATE_GRASP_PLANNING_SUCCEEDED", "MANIP_STATE_DONE", "MANIP_STATE_PLACE_SUCCEEDED",
                         "MANIP_STATE_PLACE_FAILED", "MANIP_STATE_PLACE_FAILED_TO_RAYCAST_INTO_MAP")


# ---- errors ---------------------------------------------------------------------------------------------


class SpotError(RobotError):
    """Spot refused something or is in a state that forbids commanding (the message says what to do)."""


class SpotConnectionError(SpotError, RobotDisconnectedError):
    """The robot cannot be reached or stopped answering."""


class SpotAuthError(SpotError):
    """Logging in failed (missing or wrong credentials)."""


class SpotLeaseError(SpotError):
    """The body lease is held by another client, or was lost while commanding."""


class SpotEstopError(SpotError):
    """The e-stop is engaged (or no e-stop endpoint allows motor power)."""


class SpotPowerError(SpotError):
    """Motor power did not come on, or went off while commanding."""


class SpotCommandError(SpotError):
    """The robot refused a command or a start-up/shutdown motion failed."""


# ---- data ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Credentials:
    """A robot login. The password never appears in ``repr`` or logs."""

    username: str
    password: str = field(repr=False)


def credentials_from_environment(prompt: bool = True) -> Credentials:
    """Read ``BOSDYN_CLIENT_USERNAME``/``BOSDYN_CLIENT_PASSWORD``, else ask on the terminal.

    Args:
        prompt: Ask interactively (username, then the password without echo) when the variables are unset.

    Raises:
        SpotAuthError: No credentials in the environment and no terminal to ask on.
    """
    username = os.environ.get("BOSDYN_CLIENT_USERNAME", "")
    password = os.environ.get("BOSDYN_CLIENT_PASSWORD", "")
    if username and password:
        return Credentials(username, password)
    if not (prompt and sys.stdin is not None and sys.stdin.isatty()):
        raise SpotAuthError("no Spot credentials: set BOSDYN_CLIENT_USERNAME and BOSDYN_CLIENT_PASSWORD "
                            "(or run interactively to be asked)")
    try:
        username = username or input("Spot username: ").strip()
        password = password or getpass.getpass(f"Spot password for {username}: ")
    except (EOFError, KeyboardInterrupt):
        raise SpotAuthError("no Spot credentials entered") from None
    if not username or not password:
        raise SpotAuthError("an empty Spot username or password was entered")
    return Credentials(username, password)


@dataclass(frozen=True, eq=False)
class SpotImage:
    """A hand-camera capture: the RGB-D frame plus what ``PickObjectInImage`` needs.

    Attributes:
        frame: Color (RGB uint8), depth in metres registered to the color image (NaN = none), intrinsics;
            ``t_s`` is the acquisition time in the local clock.
        body_T_camera: The image sensor's optical frame (x right, y down, z forward) in the body frame.
        frame_name_image_sensor: The sensor's frame name in ``transforms_snapshot``.
        transforms_snapshot: ``bosdyn.api.FrameTreeSnapshot`` of the capture.
        camera_model: ``bosdyn.api.ImageSource.PinholeModel`` of the color image.
        object_ids: H x W object ids of the same capture (``hand_segmentation_image``), or None when not asked.
    """

    frame: RGBDFrame
    body_T_camera: Pose
    frame_name_image_sensor: str
    transforms_snapshot: Any
    camera_model: Any
    object_ids: NDArray[np.int64] | None = None


@dataclass(frozen=True)
class GraspOutcome:
    """How a semi-autonomous grasp ended (control goes back to the operator in every case).

    Attributes:
        succeeded: The robot reports the object grasped.
        state: The last ``MANIP_STATE_*`` name, or "timeout", "rejected", "no_target".
        message: Human-readable explanation.
        duration_s: Time from the request to the end.
        pixel_xy: The pixel that was grasped at, if any.
    """

    succeeded: bool
    state: str
    message: str
    duration_s: float
    pixel_xy: tuple[float, float] | None = None


@dataclass(frozen=True)
class LinkStats:
    """Traffic on the robot link since connect.

    Attributes:
        commands_sent: Arm commands the robot accepted.
        states_read: Robot state polls answered.
        rpc_errors: RPCs that failed or timed out.
        command_rtt_ms: Round trip of the last (up to 2000) arm commands: p50, p90, p99, max.
        state_rtt_ms: The same for state polls.
        link_up: Whether the last RPC succeeded.
        elapsed_s: Seconds since the link thread started.
    """

    commands_sent: int
    states_read: int
    rpc_errors: int
    command_rtt_ms: dict[str, float]
    state_rtt_ms: dict[str, float]
    link_up: bool
    elapsed_s: float


def _percentiles(values: collections.deque[float]) -> dict[str, float]:
    if not values:
        return {}
    arr = np.asarray(values) * 1e3
    return {k: round(float(np.percentile(arr, p)), 3) for k, p in (("p50", 50), ("p90", 90), ("p99", 99))} | \
        {"max": round(float(arr.max()), 3)}


def _pose_from_se3(se3: Any) -> Pose:
    q, p = se3.rotation, se3.position
    return Pose(matrix_from_quat_xyzw([q.x, q.y, q.z, q.w]), np.array([p.x, p.y, p.z]))


def _import_bosdyn() -> Any:
    try:
        import bosdyn.client
    except ImportError as exc:
        raise DependencyError(f"bosdyn-client is not available ({exc}); install it with: "
                              "pip install 'camteleop[spot]'") from exc
    return bosdyn.client


# ---- the backend -----------------------------------------------------------------------------------------


class SpotRobot(RobotBackend):
    """Spot's arm and gripper as a :class:`RobotBackend`.

    Args:
        config: The ``spot`` config section (hostname, port, CA, frame, rates, timeouts, start-up options).
        credentials: The login; None reads the environment or prompts at :meth:`connect`.
    """

    def __init__(self, config: SpotConfig | None = None, *, credentials: Credentials | None = None) -> None:
        self._cfg = config if config is not None else SpotConfig()
        self._credentials = credentials
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._halt = threading.Event()
        self._reset_session()

    def _reset_session(self) -> None:
        self._sdk: Any = None
        self._robot: Any = None
        self._clients: dict[str, Any] = {}
        self._lease: Any = None
        self._lease_thread: threading.Thread | None = None
        self._link_thread: threading.Thread | None = None
        self._connected = False
        self._powered = False
        self._fault: SpotError | None = None
        self._down_since: float | None = None
        self._down_reason = ""
        self._pending: SafeCommand | None = None
        self._last_sent: SafeCommand | None = None
        self._grasping = False
        self._hold_needed = False
        self._state: RobotState | None = None
        self._state_proto: Any = None
        self._state_local_s = 0.0
        self._skew_s = 0.0
        self._stats = {"commands": 0, "states": 0, "errors": 0}
        self._cmd_rtt: collections.deque[float] = collections.deque(maxlen=2000)
        self._state_rtt: collections.deque[float] = collections.deque(maxlen=2000)
        self._t_start = time.monotonic()

    # ---- lifecycle -------------------------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        """Whether the start-up sequence finished and :meth:`disconnect` has not run."""
        return self._connected

    @property
    def config(self) -> SpotConfig:
        """The configuration."""
        return self._cfg

    @property
    def fault(self) -> SpotError | None:
        """The latched fault (lease lost, e-stop, power off, refused command), or None."""
        return self._fault

    def connect(self) -> None:
        """Run the start-up sequence (idempotent); on any failure everything started is undone.

        Raises:
            ConfigError: No hostname, or the CA file is missing.
            SpotAuthError: No or wrong credentials.
            SpotConnectionError: The robot cannot be reached (address, port, certificate) or time sync failed.
            SpotEstopError: The e-stop is engaged.
            SpotLeaseError: Another client holds the lease (and ``take_lease`` is off).
            SpotPowerError: The motors did not power on in time.
            SpotCommandError: The robot has no arm, or standing/unstowing failed.
        """
        if self._connected:
            return
        cfg = self._cfg
        if not cfg.hostname:
            raise ConfigError("spot.hostname: no robot address set; pass --hostname or --set spot.hostname=ADDRESS")
        if cfg.ca_cert is not None and not Path(cfg.ca_cert).is_file():
            raise ConfigError(f"spot.ca_cert: CA certificate {cfg.ca_cert} not found")
        credentials = self._credentials or credentials_from_environment()
        self._reset_session()
        self._halt.clear()
        try:
            self._start_up(credentials)
        except BaseException:
            self._tear_down(graceful=False)
            raise
        self._connected = True
        log.info("Spot at %s:%d ready (frame %s, %s commands at up to %.0f Hz)", cfg.hostname, cfg.port,
                 cfg.frame, "joint" if cfg.use_joint_commands else "pose", cfg.command_rate_hz)

    def _start_up(self, credentials: Credentials) -> None:
        bosdyn_client = _import_bosdyn()
        from bosdyn.client import power as power_mod
        from bosdyn.client.auth import InvalidLoginError
        from bosdyn.client.exceptions import Error as BosdynError
        from bosdyn.client.exceptions import RpcError
        from bosdyn.client.lease import LeaseClient, ResourceAlreadyClaimedError
        from bosdyn.client.robot_command import RobotCommandClient, blocking_stand
        from bosdyn.client.robot_state import RobotStateClient

        cfg = self._cfg
        where = f"{cfg.hostname}:{cfg.port}"
        rpc_s = max(cfg.rpc_timeout_s, 2.0)  # start-up RPCs may include the TLS handshake
        try:
            self._sdk = bosdyn_client.create_standard_sdk("camteleop", cert_resource_glob=cfg.ca_cert)
        except OSError as exc:
            raise ConfigError(f"spot.ca_cert: cannot load the CA certificate {cfg.ca_cert}: {exc}") from exc
        robot = self._robot = self._sdk.create_robot(cfg.hostname)
        robot.update_secure_channel_port(cfg.port)
        log.info("connecting to Spot at %s as %s", where, credentials.username)
        try:
            robot.authenticate(credentials.username, credentials.password, timeout=rpc_s)
        except InvalidLoginError:
            raise SpotAuthError(f"Spot at {where} refused the login for user {credentials.username!r}: wrong "
                                "username or password (check BOSDYN_CLIENT_USERNAME/BOSDYN_CLIENT_PASSWORD)") from None
        except RpcError as exc:
            raise SpotConnectionError(f"cannot reach Spot at {where}: {_explain_rpc(exc)}") from None
        except BosdynError as exc:
            raise SpotAuthError(f"logging in to Spot at {where} failed: {exc}") from None
        try:
            robot.time_sync.wait_for_sync(timeout_sec=cfg.time_sync_timeout_s)
            self._skew_s = robot.time_sync.endpoint.clock_skew.ToNanoseconds() * 1e-9
        except BosdynError as exc:
            raise SpotConnectionError(f"time sync with Spot at {where} failed within {cfg.time_sync_timeout_s} s "
                                      f"({type(exc).__name__}: {exc}); commands need synchronized clocks") from None
        log.info("time sync: robot clock = local + %.3f s", self._skew_s)
        for name, client in (("state", RobotStateClient), ("command", RobotCommandClient), ("lease", LeaseClient)):
            self._clients[name] = robot.ensure_client(client.default_service_name)
        try:
            state = self._clients["state"].get_robot_state(timeout=rpc_s)
            if not state.HasField("manipulator_state"):
                raise SpotCommandError(f"Spot at {where} has no arm; camteleop needs Spot with arm")
            if robot.is_estopped(timeout=rpc_s):
                raise SpotEstopError(f"Spot at {where} is e-stopped (or no e-stop endpoint is registered): release "
                                     "the e-stop or start an e-stop client, then connect again")
        except RpcError as exc:
            raise SpotConnectionError(f"Spot at {where} stopped answering during start-up: {_explain_rpc(exc)}") \
                from None

        lease_client = self._clients["lease"]
        try:
            self._lease = lease_client.acquire(timeout=rpc_s)
        except ResourceAlreadyClaimedError as exc:
            owner = exc.response.lease_owner if exc.response is not None else None
            who = f"{owner.client_name!r} (user {owner.user_name!r})" if owner is not None else "another client"
            if not cfg.take_lease:
                raise SpotLeaseError(f"the body lease of Spot at {where} is held by {who}; release it there, or "
                                     "take it over with --set spot.take_lease=true") from None
            log.warning("taking the body lease from %s (spot.take_lease is set)", who)
            self._lease = lease_client.take(timeout=rpc_s)
        except RpcError as exc:
            raise SpotConnectionError(f"lease request to Spot at {where} failed: {_explain_rpc(exc)}") from None
        self._lease_thread = threading.Thread(target=self._keep_lease, name="spot-lease", daemon=True)
        self._lease_thread.start()

        try:
            power_mod.power_on_motors(robot.ensure_client(power_mod.PowerClient.default_service_name),
                                      timeout_sec=cfg.power_on_timeout_s, update_frequency=10.0, timeout=rpc_s)
            self._powered = True
            if cfg.stand:
                blocking_stand(self._clients["command"], timeout_sec=cfg.stand_timeout_s, update_frequency=10.0)
            self._arm_move("unstow", rpc_s)
        except power_mod.EstoppedError:
            raise SpotEstopError(f"Spot at {where} cannot power on: the e-stop is engaged") from None
        except power_mod.CommandTimedOutError:
            raise SpotPowerError(f"Spot's motors did not power on within {cfg.power_on_timeout_s} s") from None
        except power_mod.PowerResponseError as exc:
            raise SpotPowerError(f"Spot refused to power on: {exc}") from None
        except RpcError as exc:
            raise SpotConnectionError(f"Spot at {where} stopped answering during start-up: {_explain_rpc(exc)}") \
                from None
        except SpotError:
            raise
        except BosdynError as exc:
            raise SpotCommandError(f"Spot start-up failed: {exc}") from None
        self._check_fault()
        self._read_state(timeout_s=rpc_s)
        self._link_thread = threading.Thread(target=self._link_loop, name="spot-link", daemon=True)
        self._link_thread.start()

    def _arm_move(self, which: str, rpc_s: float) -> None:
        """Stow or unstow and wait until the arm arrives."""
        from bosdyn.client.robot_command import RobotCommandBuilder, block_until_arm_arrives

        builder = RobotCommandBuilder.arm_stow_command if which == "stow" else RobotCommandBuilder.arm_ready_command
        client = self._clients["command"]
        cmd_id = client.robot_command(builder(), timeout=rpc_s)
        if not block_until_arm_arrives(client, cmd_id, timeout_sec=self._cfg.arm_move_timeout_s):
            raise SpotCommandError(f"the arm did not {which} within {self._cfg.arm_move_timeout_s} s "
                                   "(holding an item, blocked, or stalled)")

    def disconnect(self) -> None:
        """Stop streaming, stow, optionally power off and return the lease; never raises (failures are logged)."""
        if self._robot is None:
            return
        self._tear_down(graceful=True)
        self._connected = False
        log.info("Spot disconnected")

    def _tear_down(self, graceful: bool) -> None:
        from bosdyn.client.exceptions import Error as BosdynError

        self._halt.set()
        self._wake.set()
        if self._link_thread is not None:
            self._link_thread.join(timeout=self._cfg.rpc_timeout_s + 2.0)
        rpc_s = self._cfg.rpc_timeout_s
        fault = self._fault
        owns_lease = self._lease is not None and not isinstance(fault, SpotLeaseError)
        reachable = self._down_since is None
        if graceful and owns_lease and reachable and self._powered and not isinstance(fault, SpotEstopError):
            steps: list[tuple[str, Callable[[], None]]] = []
            if self._cfg.stow_on_exit:
                steps.append(("stow the arm", lambda: self._arm_move("stow", rpc_s)))
            if self._cfg.power_off_on_exit:
                steps.append(("power off", self._safe_power_off))
            for what, step in steps:
                try:
                    step()
                except (BosdynError, SpotError) as exc:
                    log.warning("shutdown: could not %s: %s", what, exc)
        lease_thread, self._lease_thread = self._lease_thread, None
        if lease_thread is not None:
            lease_thread.join(timeout=self._cfg.lease_keepalive_s + rpc_s + 1.0)
        if owns_lease:
            try:
                self._clients["lease"].return_lease(self._lease, timeout=rpc_s)
                log.info("lease returned")
            except BosdynError as exc:
                log.warning("shutdown: could not return the lease: %s", exc)
        if self._robot is not None:
            try:
                self._robot._shutdown()  # stops the SDK's time-sync and token threads
                self._robot.shutdown()  # closes the channels
            except Exception as exc:  # the SDK's own teardown; nothing left to do about it
                log.debug("SDK shutdown: %s", exc)
        self._robot = None
        self._lease = None

    def _safe_power_off(self) -> None:
        from bosdyn.client.power import safe_power_off_motors

        safe_power_off_motors(self._clients["command"], self._clients["state"],
                              timeout_sec=self._cfg.power_on_timeout_s, update_frequency=10.0,
                              timeout=self._cfg.rpc_timeout_s)
        self._powered = False
        log.info("motors powered off")

    # ---- faults ----------------------------------------------------------------------------------------------

    def _latch(self, fault: SpotError) -> None:
        with self._lock:
            if self._fault is not None:
                return
            self._fault = fault
            self._pending = None
        log.error("Spot: %s", fault)

    def _check_fault(self) -> None:
        if self._fault is not None:
            raise self._fault

    def _link_failed(self, exc: Exception) -> None:
        with self._lock:
            self._stats["errors"] += 1
            self._pending = None
            first = self._down_since is None
            if first:
                self._down_since = time.monotonic()
                self._hold_needed = True
            self._down_reason = _explain_rpc(exc)
        if first:
            log.warning("Spot link down (%s): commanding stopped, the arm holds; retrying", self._down_reason)

    def _link_restored(self) -> None:
        with self._lock:
            down, self._down_since = self._down_since, None
        if down is not None:
            log.warning("Spot link restored after %.1f s", time.monotonic() - down)

    def _raise_if_unavailable(self) -> None:
        self._check_fault()
        if not self._connected and self._robot is None:
            raise SpotConnectionError("SpotRobot is not connected; call connect() (or use it as a context manager)")
        down = self._down_since
        if down is not None:
            raise SpotConnectionError(f"Spot link down for {time.monotonic() - down:.1f} s ({self._down_reason}); "
                                      "commands are not sent while it reconnects")

    # ---- link and lease threads ------------------------------------------------------------------------------

    def _keep_lease(self) -> None:
        from bosdyn.client import lease as lease_mod
        from bosdyn.client.exceptions import LeaseUseError, RpcError

        client = self._clients["lease"]
        while not self._halt.wait(self._cfg.lease_keepalive_s):
            try:
                client.retain_lease(client.lease_wallet.get_lease(), timeout=self._cfg.rpc_timeout_s)
            except (LeaseUseError, lease_mod.Error) as exc:
                self._latch(SpotLeaseError(f"the body lease was lost ({_lease_detail(exc)}); commanding stopped. "
                                           "Another client took control: reconnect to take it back"))
                return
            except RpcError as exc:
                log.debug("lease retain failed: %s", exc)

    def _link_loop(self) -> None:
        from bosdyn.client import lease as lease_mod
        from bosdyn.client.exceptions import LeaseUseError, ResponseError, RpcError
        from bosdyn.client.robot_command import NotPoweredOnError

        cfg = self._cfg
        backoff = cfg.retry_backoff_s[0]
        next_state = next_cmd = time.monotonic()
        while not self._halt.is_set() and self._fault is None:
            now = time.monotonic()
            try:
                if self._down_since is not None:
                    self._read_state()
                    if self._hold_needed:
                        self._send_hold()
                    self._link_restored()
                    backoff = cfg.retry_backoff_s[0]
                if now >= next_state:
                    self._read_state()
                    next_state = now + 1.0 / cfg.state_rate_hz
                if now >= next_cmd:
                    with self._lock:
                        cmd, self._pending = (None, self._pending) if self._grasping else (self._pending, None)
                    if cmd is not None:
                        self._send(cmd)
                        next_cmd = now + 1.0 / cfg.command_rate_hz
            except (LeaseUseError, lease_mod.Error) as exc:
                self._latch(SpotLeaseError(f"the body lease was lost ({_lease_detail(exc)}); commanding stopped at "
                                           "once. Another client took control: reconnect to take it back"))
            except NotPoweredOnError:
                self._latch(self._power_loss_error())
            except RpcError as exc:
                self._link_failed(exc)
                self._halt.wait(backoff)
                backoff = min(2.0 * backoff, cfg.retry_backoff_s[1])
                continue
            except ResponseError as exc:
                self._latch(SpotCommandError(f"Spot refused an arm command: {exc}; commanding stopped"))
            except SpotError as exc:
                self._latch(exc)
            except Exception as exc:  # a bug must not leave the arm streaming unnoticed
                log.exception("Spot link thread failed")
                self._latch(SpotError(f"the Spot link failed unexpectedly ({type(exc).__name__}: {exc})"))
            wait = max(0.0, min(next_state, next_cmd if self._pending is not None else next_state) - time.monotonic())
            self._wake.wait(wait)
            self._wake.clear()

    def _power_loss_error(self) -> SpotError:
        """Why the robot refused a command for lack of motor power: the e-stop, or power off."""
        try:
            self._read_state()
            self._check_robot_state_proto(force=True)
        except SpotError as exc:
            return exc
        except Exception as exc:  # no fresh state: say what is known
            log.debug("state after power loss: %s", exc)
        return SpotPowerError("Spot refused a command because its motors are off; commanding stopped. Check the "
                              "robot, then reconnect")

    def _check_robot_state_proto(self, force: bool = False) -> None:
        proto = self._state_proto
        if proto is None:
            return
        from bosdyn.api import robot_state_pb2

        estopped = [e for e in proto.estop_states if e.state == robot_state_pb2.EStopState.STATE_ESTOPPED]
        if estopped:
            why = "; ".join(f"{e.name}: {e.state_description}" if e.state_description else e.name for e in estopped)
            raise SpotEstopError(f"the e-stop was engaged ({why}): the motors are off and commanding stopped. Release "
                                 "the e-stop and reconnect to continue")
        if self._powered and (force or proto.power_state.motor_power_state != robot_state_pb2.PowerState.STATE_ON):
            raise SpotPowerError("Spot's motors turned off while commanding; commanding stopped. Check the robot, "
                                 "then reconnect")

    def _read_state(self, timeout_s: float | None = None) -> None:
        t0 = time.monotonic()
        proto = self._clients["state"].get_robot_state(timeout=timeout_s or self._cfg.rpc_timeout_s)
        rtt = time.monotonic() - t0
        state = self._parse_state(proto)
        with self._lock:
            self._state, self._state_proto, self._state_local_s = state, proto, time.monotonic()
            self._stats["states"] += 1
            self._state_rtt.append(rtt)
        self._check_robot_state_proto()

    def _parse_state(self, proto: Any) -> RobotState:
        from bosdyn.client.frame_helpers import BODY_FRAME_NAME, HAND_FRAME_NAME, get_a_tform_b

        kin = proto.kinematic_state
        joints = {j.name: j for j in kin.joint_states}
        missing = [n for n in _API_JOINTS if n not in joints]
        if missing:
            raise SpotCommandError(f"Spot's state lacks arm joints {missing}; is the arm attached?")
        q = np.array([joints[n].position.value for n in _API_JOINTS])
        qd = np.array([joints[n].velocity.value for n in _API_JOINTS])
        body_T_hand = get_a_tform_b(kin.transforms_snapshot, BODY_FRAME_NAME, HAND_FRAME_NAME)
        if body_T_hand is None:
            raise SpotCommandError("Spot's frame tree has no 'hand' frame")
        t_robot = kin.acquisition_timestamp.ToNanoseconds() * 1e-9
        gripper = min(max(proto.manipulator_state.gripper_open_percentage / 100.0, 0.0), 1.0)
        return RobotState(q, gripper, _pose_from_se3(body_T_hand), t_robot - self._skew_s,
                          bool(proto.manipulator_state.is_gripper_holding_item), qd)

    def _build(self, cmd: SafeCommand) -> Any:
        from bosdyn.client.frame_helpers import get_a_tform_b
        from bosdyn.client.robot_command import RobotCommandBuilder

        cfg = self._cfg
        if cfg.use_joint_commands or cmd.body_T_hand_target is None:
            arm = RobotCommandBuilder.arm_joint_move_helper(joint_positions=[list(cmd.q_arm_rad)],
                                                            times=[cfg.trajectory_duration_s])
        else:
            frame_T_hand = cmd.body_T_hand_target
            if cfg.frame != "body":
                frame_T_body = get_a_tform_b(self._state_proto.kinematic_state.transforms_snapshot, cfg.frame, "body")
                if frame_T_body is None:
                    raise SpotCommandError(f"Spot's frame tree has no {cfg.frame!r} frame; use spot.frame=body")
                frame_T_hand = _pose_from_se3(frame_T_body) @ frame_T_hand
            x, y, z, w = quat_xyzw_from_matrix(frame_T_hand.rotation)
            p = frame_T_hand.translation
            arm = RobotCommandBuilder.arm_pose_command(float(p[0]), float(p[1]), float(p[2]), float(w), float(x),
                                                       float(y), float(z), cfg.frame, seconds=cfg.trajectory_duration_s)
        return RobotCommandBuilder.claw_gripper_open_fraction_command(cmd.gripper_open_fraction, build_on_command=arm)

    def _send(self, cmd: SafeCommand) -> None:
        proto = self._build(cmd)
        t0 = time.monotonic()
        self._clients["command"].robot_command(proto, timeout=self._cfg.rpc_timeout_s)
        with self._lock:
            self._cmd_rtt.append(time.monotonic() - t0)
            self._stats["commands"] += 1
            self._last_sent = cmd

    def _send_hold(self) -> None:
        from bosdyn.client.robot_command import RobotCommandBuilder

        self._clients["command"].robot_command(RobotCommandBuilder.arm_joint_freeze_command(),
                                               timeout=self._cfg.rpc_timeout_s)
        self._hold_needed = False

    # ---- RobotBackend ----------------------------------------------------------------------------------------

    def state(self) -> RobotState:
        """The latest robot state (polled by the link thread at ``spot.state_rate_hz``).

        Raises:
            SpotError: A latched fault (lease lost, e-stop, power off).
            SpotConnectionError: Not connected, the link is down, or no state newer than ``spot.state_timeout_s``.
        """
        self._raise_if_unavailable()
        with self._lock:
            state, age = self._state, time.monotonic() - self._state_local_s
        if state is None or age > self._cfg.state_timeout_s:
            raise SpotConnectionError(f"no fresh state from Spot for {age:.2f} s (limit spot.state_timeout_s = "
                                      f"{self._cfg.state_timeout_s} s)")
        return state

    def command(self, cmd: SafeCommand) -> SafeCommand:
        """Queue a verified command for the link thread (latest wins); returns it as it will be sent.

        Joints are clipped to Spot's limits again. During a semi-autonomous grasp nothing is sent (the result
        carries ``"spot_grasp_in_progress"`` in ``clamped``).

        Raises:
            SpotError: A latched fault.
            SpotConnectionError: Not connected or the link is down (the command is dropped, not queued).
            InvalidInputError: ``cmd`` is not a :class:`SafeCommand`.
        """
        if not isinstance(cmd, SafeCommand):
            raise InvalidInputError(f"SpotRobot.command takes a SafeCommand, got {type(cmd).__name__}")
        self._raise_if_unavailable()
        q, hit = clip_to_limits(cmd.q_arm_rad)
        limited = tuple(f"spot_joint_limit:{n}" for n in hit)
        sent = dataclasses.replace(cmd, q_arm_rad=q, clamped=cmd.clamped + limited) if hit else cmd
        with self._lock:
            if self._grasping:
                return dataclasses.replace(sent, clamped=(*sent.clamped, "spot_grasp_in_progress"))
            self._pending = sent
        self._wake.set()
        return sent

    def stop(self) -> None:
        """Drop queued commands and hold the arm where it is (an arm joint freeze, sent now).

        Raises:
            SpotError: A latched fault, or the hold could not be sent.
        """
        from bosdyn.client.exceptions import Error as BosdynError

        with self._lock:
            self._pending = None
        self._raise_if_unavailable()
        try:
            self._send_hold()
        except BosdynError as exc:
            raise SpotConnectionError(f"could not send the hold command to Spot: {_explain_rpc(exc)}") from None

    def link_stats(self) -> LinkStats:
        """Counts and round-trip times of the link so far."""
        with self._lock:
            return LinkStats(self._stats["commands"], self._stats["states"], self._stats["errors"],
                             _percentiles(self._cmd_rtt), _percentiles(self._state_rtt), self._down_since is None,
                             time.monotonic() - self._t_start)

    # ---- hand camera and the semi-autonomous grasp -----------------------------------------------------------

    def hand_image(self, segmentation: bool = False) -> SpotImage:
        """Capture the hand camera: RGB and depth registered to it, with intrinsics and the sensor pose.

        Args:
            segmentation: Also read ``hand_segmentation_image`` of the same capture (a simulated Spot's stand-in
                for a detector's masks; a real Spot has no such source and answers with an error).

        Raises:
            SpotConnectionError: The image service did not answer.
            SpotCommandError: The robot returned unusable images.
        """
        from bosdyn.api import image_pb2
        from bosdyn.client.exceptions import Error as BosdynError
        from bosdyn.client.frame_helpers import get_a_tform_b
        from bosdyn.client.image import ImageClient, UnknownImageSourceError, build_image_request

        self._raise_if_unavailable()
        client = self._clients.get("image") or self._robot.ensure_client(ImageClient.default_service_name)
        self._clients["image"] = client
        requests = [build_image_request(HAND_COLOR_SOURCE, quality_percent=90),
                    build_image_request(HAND_DEPTH_SOURCE, pixel_format=image_pb2.Image.PIXEL_FORMAT_DEPTH_U16)]
        if segmentation:
            requests.append(build_image_request(HAND_SEGMENTATION_SOURCE,
                                                pixel_format=image_pb2.Image.PIXEL_FORMAT_GREYSCALE_U16))
        try:
            color, depth, *extra = client.get_image(requests, timeout=max(self._cfg.rpc_timeout_s, 2.0))
        except UnknownImageSourceError:
            raise SpotCommandError(f"the robot has no {HAND_SEGMENTATION_SOURCE!r} image; only camteleop sim-spot "
                                   "serves it: use detection.detector=yolo on a real Spot") from None
        except BosdynError as exc:
            raise SpotConnectionError(f"the hand camera images could not be read: {_explain_rpc(exc)}") from None
        rgb = _decode_color(color)
        depth_m = _decode_depth(depth)
        if depth_m.shape != rgb.shape[:2]:
            raise SpotCommandError(f"hand depth {depth_m.shape} is not registered to the color image {rgb.shape[:2]}")
        ids = _decode_ids(extra[0], rgb.shape[:2]) if extra else None
        pin = color.source.pinhole.intrinsics
        k = Intrinsics(rgb.shape[1], rgb.shape[0], pin.focal_length.x, pin.focal_length.y, pin.principal_point.x,
                       pin.principal_point.y)
        shot = color.shot
        body_T_camera = get_a_tform_b(shot.transforms_snapshot, "body", shot.frame_name_image_sensor)
        if body_T_camera is None:
            raise SpotCommandError(f"the image's frame tree does not connect {shot.frame_name_image_sensor!r} to body")
        t_local = shot.acquisition_time.ToNanoseconds() * 1e-9 - self._skew_s
        frame = RGBDFrame(rgb, depth_m, k, t_local, int(shot.acquisition_time.ToNanoseconds() // 1000))
        return SpotImage(frame, _pose_from_se3(body_T_camera), shot.frame_name_image_sensor,
                         shot.transforms_snapshot, color.source.pinhole, ids)

    def world_object_poses(self) -> dict[str, Pose]:
        """``body_T_object`` of every world object whose own frame (its name) the robot reports.

        ``camteleop sim-spot`` lists its scene's objects this way (the simulation's truth); a real Spot lists
        what its perception tracks, under other names.

        Raises:
            SpotConnectionError: The world object service did not answer.
        """
        from bosdyn.client.exceptions import Error as BosdynError
        from bosdyn.client.frame_helpers import get_a_tform_b
        from bosdyn.client.world_object import WorldObjectClient

        self._raise_if_unavailable()
        client = self._clients.get("world") or self._robot.ensure_client(WorldObjectClient.default_service_name)
        self._clients["world"] = client
        try:
            objects = client.list_world_objects(timeout=max(self._cfg.rpc_timeout_s, 2.0)).world_objects
        except BosdynError as exc:
            raise SpotConnectionError(f"the world objects could not be read: {_explain_rpc(exc)}") from None
        out = {}
        for obj in objects:
            body_T_object = get_a_tform_b(obj.transforms_snapshot, "body", obj.name)
            if body_T_object is not None:
                out[obj.name] = _pose_from_se3(body_T_object)
        return out

    def grasp(self, choose: Callable[[RGBDFrame], tuple[float, float] | None],
              timeout_s: float | None = None) -> GraspOutcome:
        """Take a hand image, let ``choose`` pick the pixel (detector + selection), and grasp there.

        Args:
            choose: Returns the pixel (u, v) of the object to grasp, or None for nothing suitable.
            timeout_s: Overall time budget (default ``spot.grasp_timeout_s``).
        """
        t0 = time.monotonic()
        image = self.hand_image()
        pixel = choose(image.frame)
        if pixel is None:
            return GraspOutcome(False, "no_target", "no graspable object selected in the hand image",
                                time.monotonic() - t0)
        return self.grasp_at_pixel(image, pixel, timeout_s)

    def grasp_at_pixel(self, image: SpotImage, pixel_xy: tuple[float, float],
                       timeout_s: float | None = None) -> GraspOutcome:
        """``PickObjectInImage`` at a pixel of a hand image; poll feedback until a terminal state or the timeout.

        Operator commands are suspended meanwhile and resume afterwards, whatever the outcome. On a timeout
        the arm is told to hold.

        Raises:
            InvalidInputError: The pixel is outside the image or not finite.
            SpotError: A latched fault during the grasp (lease lost, e-stop, power off).
            SpotConnectionError: The link is down when the grasp starts.
        """
        from bosdyn.api import geometry_pb2, manipulation_api_pb2
        from bosdyn.client import lease as lease_mod
        from bosdyn.client.exceptions import LeaseUseError, ResponseError, RpcError
        from bosdyn.client.manipulation_api_client import ManipulationApiClient

        u, v = (float(c) for c in pixel_xy)
        k = image.frame.intrinsics
        if not (math.isfinite(u) and math.isfinite(v) and 0 <= u < k.width and 0 <= v < k.height):
            raise InvalidInputError(f"grasp pixel ({u}, {v}) is outside the {k.width}x{k.height} hand image")
        self._raise_if_unavailable()
        budget = timeout_s if timeout_s is not None else self._cfg.grasp_timeout_s
        client = self._clients.get("manip") or self._robot.ensure_client(ManipulationApiClient.default_service_name)
        self._clients["manip"] = client
        pick = manipulation_api_pb2.PickObjectInImage(
            pixel_xy=geometry_pb2.Vec2(x=u, y=v), transforms_snapshot_for_camera=image.transforms_snapshot,
            frame_name_image_sensor=image.frame_name_image_sensor, camera_model=image.camera_model)
        request = manipulation_api_pb2.ManipulationApiRequest(pick_object_in_image=pick)
        t0 = time.monotonic()
        with self._lock:
            self._grasping, self._pending = True, None
        try:
            try:
                cmd_id = client.manipulation_api_command(request, timeout=self._cfg.rpc_timeout_s).manipulation_cmd_id
            except (LeaseUseError, lease_mod.Error) as exc:
                fault = SpotLeaseError(f"the body lease was lost ({_lease_detail(exc)}); grasp not started")
                self._latch(fault)
                raise fault from None
            except RpcError as exc:
                raise SpotConnectionError(f"the grasp request did not reach Spot: {_explain_rpc(exc)}") from None
            except ResponseError as exc:
                return GraspOutcome(False, "rejected", f"Spot refused the grasp: {exc}", time.monotonic() - t0,
                                    (u, v))
            log.info("grasp %d started at pixel (%.0f, %.0f)", cmd_id, u, v)
            return self._follow_grasp(client, cmd_id, t0, budget, (u, v))
        finally:
            with self._lock:
                self._grasping = False

    def _follow_grasp(self, client: Any, cmd_id: int, t0: float, budget_s: float,
                      pixel: tuple[float, float]) -> GraspOutcome:
        from bosdyn.api import manipulation_api_pb2
        from bosdyn.client.exceptions import Error as BosdynError
        from bosdyn.client.exceptions import RpcError

        state_name, backoff = "MANIP_STATE_UNKNOWN", self._cfg.retry_backoff_s[0]
        request = manipulation_api_pb2.ManipulationApiFeedbackRequest(manipulation_cmd_id=cmd_id)
        while time.monotonic() - t0 < budget_s:
            self._check_fault()
            try:
                fb = client.manipulation_api_feedback_command(request, timeout=self._cfg.rpc_timeout_s)
            except RpcError as exc:
                log.warning("grasp feedback failed (%s); retrying in %.2f s", _explain_rpc(exc), backoff)
                time.sleep(backoff)
                backoff = min(2.0 * backoff, self._cfg.retry_backoff_s[1])
                continue
            except BosdynError as exc:
                return GraspOutcome(False, "rejected", f"grasp feedback refused: {exc}", time.monotonic() - t0, pixel)
            state_name = manipulation_api_pb2.ManipulationFeedbackState.Name(fb.current_state)
            if state_name in GRASP_TERMINAL_STATES:
                ok = state_name == "MANIP_STATE_GRASP_SUCCEEDED" or (
                    state_name == "MANIP_STATE_DONE" and self._holding())
                log.info("grasp %d ended: %s", cmd_id, state_name)
                return GraspOutcome(ok, state_name, _GRASP_MESSAGES.get(state_name, state_name),
                                    time.monotonic() - t0, pixel)
            time.sleep(0.1)
        log.warning("grasp %d timed out after %.1f s in %s; holding the arm", cmd_id, budget_s, state_name)
        try:
            self._send_hold()
        except BosdynError as exc:
            log.warning("could not send the hold after the grasp timeout: %s", exc)
        return GraspOutcome(False, "timeout", f"the grasp did not finish within {budget_s:.1f} s (last state "
                                              f"{state_name}); the arm was told to hold", time.monotonic() - t0, pixel)

    def _holding(self) -> bool:
        state = self._state
        return bool(state is not None and state.holding)

    def __enter__(self) -> SpotRobot:
        self.connect()
        return self


_GRASP_MESSAGES = {
    "MANIP_STATE_GRASP_SUCCEEDED": "the object is grasped",
    "MANIP_STATE_GRASP_FAILED": "the grasp failed (missed, slipped or interrupted)",
    "MANIP_STATE_GRASP_PLANNING_NO_SOLUTION": "no grasp found for the selected object (unreachable or not graspable)",
    "MANIP_STATE_GRASP_FAILED_TO_RAYCAST_INTO_MAP": "no depth at the selected pixel (too far, too close or no surface)",
    "MANIP_STATE_GRASP_PLANNING_SUCCEEDED": "a grasp was planned but not executed",
    "MANIP_STATE_DONE": "the manipulation finished",
}


def _lease_detail(exc: Exception) -> str:
    result = getattr(exc, "lease_use_result", None)
    if result is not None:
        from bosdyn.api import lease_pb2

        status = lease_pb2.LeaseUseResult.Status.Name(result.status)
        owner = result.owner.client_name
        return f"{status}, now held by {owner!r}" if owner else status
    return str(exc)


def _explain_rpc(exc: Exception) -> str:
    """A short reason for an RPC failure, with a hint for the common causes."""
    name = type(exc).__name__
    hints = {
        "TimedOutError": "no answer within the RPC timeout (slow or lost link)",
        "UnableToConnectToRobotError": "connection refused or robot unreachable (address, port, network)",
        "RetryableUnavailableError": "the connection dropped",
        "ConnectionResetError": "the connection was reset",
        "NonexistentAuthorityError": "the robot's certificate does not match (wrong CA file?)",
        "InvalidClientCertificateError": "TLS handshake failed (wrong CA file or not a Spot?)",
        "UnknownDnsNameError": "the hostname does not resolve",
        "UnauthenticatedError": "the robot rejected the login token (log in again)",
        "ProxyConnectionError": "connection refused or robot unreachable",
        "TransientFailureError": "the channel is failing (robot down or unreachable)",
    }
    return f"{name}: {hints.get(name, str(exc) or 'RPC failed')}"


def _decode_color(response: Any) -> NDArray[np.uint8]:
    import cv2
    from bosdyn.api import image_pb2

    img = response.shot.image
    if img.format == image_pb2.Image.FORMAT_JPEG:
        bgr = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SpotCommandError("the hand color image is not a valid JPEG")
        return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    if img.format == image_pb2.Image.FORMAT_RAW and img.pixel_format == image_pb2.Image.PIXEL_FORMAT_RGB_U8:
        data = np.frombuffer(img.data, np.uint8)
        if data.size != img.rows * img.cols * 3:
            raise SpotCommandError(f"the hand color image has {data.size} bytes for {img.cols}x{img.rows} RGB")
        return data.reshape(img.rows, img.cols, 3).copy()
    raise SpotCommandError(f"unsupported hand color image format {img.format} / pixel format {img.pixel_format}")


def _decode_ids(response: Any, shape: tuple[int, ...]) -> NDArray[np.int64]:
    from bosdyn.api import image_pb2

    img = response.shot.image
    if response.status != image_pb2.ImageResponse.STATUS_OK:
        raise SpotCommandError(f"the robot has no {HAND_SEGMENTATION_SOURCE!r} image (status "
                               f"{image_pb2.ImageResponse.Status.Name(response.status)}); only camteleop sim-spot "
                               "serves it: use detection.detector=yolo on a real Spot")
    data = np.frombuffer(img.data, "<u2")
    if img.format != image_pb2.Image.FORMAT_RAW or data.size != shape[0] * shape[1]:
        raise SpotCommandError(f"the {HAND_SEGMENTATION_SOURCE!r} image is not raw 16-bit ids of the color "
                               "image's size")
    return data.reshape(shape).astype(np.int64)


def _decode_depth(response: Any) -> NDArray[np.float32]:
    from bosdyn.api import image_pb2

    img = response.shot.image
    if img.pixel_format != image_pb2.Image.PIXEL_FORMAT_DEPTH_U16 or img.format != image_pb2.Image.FORMAT_RAW:
        raise SpotCommandError("the hand depth image is not raw 16-bit depth")
    data = np.frombuffer(img.data, "<u2")
    if data.size != img.rows * img.cols:
        raise SpotCommandError(f"the hand depth image has {data.size} values for {img.cols}x{img.rows}")
    scale = response.source.depth_scale or 1000.0
    depth = data.reshape(img.rows, img.cols).astype(np.float32) / np.float32(scale)
    depth[data.reshape(img.rows, img.cols) == 0] = np.nan
    return depth


__all__ = [
    "GRASP_TERMINAL_STATES",
    "HAND_COLOR_SOURCE",
    "HAND_DEPTH_SOURCE",
    "HAND_SEGMENTATION_SOURCE",
    "Credentials",
    "GraspOutcome",
    "LinkStats",
    "SpotAuthError",
    "SpotCommandError",
    "SpotConnectionError",
    "SpotError",
    "SpotEstopError",
    "SpotImage",
    "SpotLeaseError",
    "SpotPowerError",
    "SpotRobot",
    "credentials_from_environment",
]
