"""``SimSpotServer``: the simulated Spot's gRPC server over TLS, bound to loopback by default.

An interceptor in front of every service checks the user token (except for login and robot id), optionally
delays each RPC (to test slow links) and fills the response header the way the robot does: the request header
echoed, receive and response timestamps in the robot clock (time sync depends on them) and the error code.
"""

from __future__ import annotations

import concurrent.futures
import ipaddress
import logging
import secrets
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any

import grpc
from bosdyn.api import (
    auth_service_pb2_grpc,
    directory_service_pb2_grpc,
    estop_service_pb2_grpc,
    header_pb2,
    image_service_pb2_grpc,
    lease_service_pb2_grpc,
    manipulation_api_service_pb2_grpc,
    power_service_pb2_grpc,
    robot_command_service_pb2_grpc,
    robot_id_service_pb2_grpc,
    robot_state_service_pb2_grpc,
    time_sync_service_pb2_grpc,
    world_object_service_pb2_grpc,
)

from camteleop.errors import CamTeleopError, InvalidInputError
from camteleop.robots.spot_server.certs import TlsFiles, make_tls_files
from camteleop.robots.spot_server.grasp import PickRoutine
from camteleop.robots.spot_server.leases import LeaseAuthority
from camteleop.robots.spot_server.robot import SimSpotOptions, SimulatedSpot
from camteleop.robots.spot_server.services import (
    AuthServicer,
    DirectoryServicer,
    EstopServicer,
    ImageServicer,
    LeaseServicer,
    ManipulationServicer,
    PowerServicer,
    RobotCommandServicer,
    RobotIdServicer,
    RobotStateServicer,
    TimeSyncServicer,
    Users,
    WorldObjectServicer,
)

log = logging.getLogger(__name__)

#: Methods callable without a user token.
OPEN_METHODS = ("/bosdyn.api.AuthService/GetAuthToken", "/bosdyn.api.RobotIdService/GetRobotId")


class _Gate(grpc.ServerInterceptor):  # type: ignore[misc]
    """Token check, injected delay and response headers for every unary RPC."""

    def __init__(self, server: SimSpotServer) -> None:
        self._server = server

    def intercept_service(self, continuation: Any, details: Any) -> Any:
        handler = continuation(details)
        if handler is None or handler.unary_unary is None:
            return handler
        method, inner, server = details.method, handler.unary_unary, self._server

        def gated(request: Any, context: Any) -> Any:
            delay = server.rpc_delay_s
            if delay > 0:
                time.sleep(delay)
            received_s = server.robot.robot_time_s()
            if method not in OPEN_METHODS:
                token = dict(context.invocation_metadata()).get("authorization", "").removeprefix("Bearer ")
                if not server.users.valid(token):
                    context.abort(grpc.StatusCode.UNAUTHENTICATED, "401 no valid user token; log in first")
            response = inner(request, context)
            header = getattr(response, "header", None)
            if header is not None and hasattr(request, "header"):
                header.request_header.CopyFrom(request.header)
                header.request_received_timestamp.FromNanoseconds(int(received_s * 1e9))
                header.response_timestamp.FromNanoseconds(int(server.robot.robot_time_s() * 1e9))
                if header.error.code == header_pb2.CommonError.CODE_UNSPECIFIED:
                    header.error.code = header_pb2.CommonError.CODE_OK
            return response

        return grpc.unary_unary_rpc_method_handler(gated, request_deserializer=handler.request_deserializer,
                                                   response_serializer=handler.response_serializer)


class SimSpotServer:
    """A simulated Spot with arm serving Boston Dynamics' gRPC API over TLS.

    Use as a context manager (or ``start()``/``stop()``)::

        with SimSpotServer(password="secret") as server:
            ...  # connect a bosdyn client to server.host:server.port with CA server.ca_cert

    Args:
        username: The one user account.
        password: Its password (None: a random one, see :attr:`password`).
        host: Address to bind (127.0.0.1 by default; anything else exposes the robot to the network).
        port: TCP port (0: a free one, see :attr:`port` after ``start``).
        options: The simulated robot's behaviour.
        certs_dir: Where to write the generated CA and server certificate (None: a temporary folder).
        rpc_delay_s: Delay added to every RPC (settable later).
        max_workers: gRPC handler threads.
        grasp_timeout_s: Time budget of one Manipulation API pick.
    """

    def __init__(self, *, username: str = "user", password: str | None = None, host: str = "127.0.0.1",
                 port: int = 0, options: SimSpotOptions | None = None, certs_dir: str | Path | None = None,
                 rpc_delay_s: float = 0.0, max_workers: int = 16, grasp_timeout_s: float = 30.0) -> None:
        if not username:
            raise InvalidInputError("the simulated Spot needs a non-empty username")
        if password is not None and not password:
            raise InvalidInputError("the simulated Spot's password must not be empty (pass None for a random one)")
        if not 0 <= port <= 65535:
            raise InvalidInputError(f"port must be in 0..65535, got {port}")
        self.username = username
        self.password = password if password is not None else secrets.token_urlsafe(12)
        self.host, self._requested_port = host, port
        self.rpc_delay_s = rpc_delay_s
        self.users = Users(self.username, self.password)
        self.robot = SimulatedSpot(options)
        self.leases = LeaseAuthority(stale_after_s=self.robot.options.lease_stale_after_s)
        self.picks = PickRoutine(self.robot)
        self._certs_dir = certs_dir
        self._max_workers = max_workers
        self._grasp_timeout_s = grasp_timeout_s
        self._server: Any = None
        self._tls: TlsFiles | None = None
        self._port = 0
        self._lock = threading.Lock()

    @property
    def rpc_delay_s(self) -> float:
        """Seconds every RPC waits before it is handled (0: none)."""
        return self._rpc_delay_s

    @rpc_delay_s.setter
    def rpc_delay_s(self, value: float) -> None:
        if not 0.0 <= float(value) <= 60.0:
            raise InvalidInputError(f"rpc_delay_s must be in [0, 60] seconds, got {value!r}")
        self._rpc_delay_s = float(value)

    @property
    def port(self) -> int:
        """The bound port (0 before ``start``)."""
        return self._port

    @property
    def ca_cert(self) -> Path:
        """The CA certificate clients must trust.

        Raises:
            CamTeleopError: The server has not been started.
        """
        if self._tls is None:
            raise CamTeleopError("the simulated Spot has no certificates yet; call start() first")
        return self._tls.ca_cert

    @property
    def is_running(self) -> bool:
        """Whether the gRPC server is serving."""
        return self._server is not None

    def start(self) -> SimSpotServer:
        """Generate the certificates, start the robot and serve (idempotent).

        Raises:
            CamTeleopError: The address cannot be bound (the message says which).
        """
        with self._lock:
            if self._server is not None:
                return self
            try:
                loopback = ipaddress.ip_address(self.host).is_loopback
            except ValueError:
                loopback = self.host == "localhost"
            if not loopback:
                log.warning("the simulated Spot listens on %s, reachable from the network", self.host)
            self._tls = make_tls_files(self._certs_dir)
            self.robot.start()
            server = grpc.server(concurrent.futures.ThreadPoolExecutor(max_workers=self._max_workers,
                                                                       thread_name_prefix="sim-spot-rpc"),
                                 interceptors=[_Gate(self)])
            self._add_services(server)
            creds = grpc.ssl_server_credentials([(self._tls.server_key.read_bytes(),
                                                  self._tls.server_cert.read_bytes())])
            try:
                port = server.add_secure_port(f"{self.host}:{self._requested_port}", creds)
            except RuntimeError as exc:
                port, reason = 0, str(exc)
            else:
                reason = "address in use or not local"
            if not port:
                self.robot.stop()
                raise CamTeleopError(f"the simulated Spot cannot listen on {self.host}:{self._requested_port} "
                                     f"({reason}); choose another --port or --host")
            server.start()
            self._server, self._port = server, port
        log.info("simulated Spot serving on %s:%d (scene %r, CA %s)", self.host, port, self.robot.scene_name,
                 self._tls.ca_cert)
        return self

    def _add_services(self, server: Any) -> None:
        robot, leases = self.robot, self.leases
        k = robot.call(lambda sim: sim.camera_intrinsics("hand"))
        auth_service_pb2_grpc.add_AuthServiceServicer_to_server(AuthServicer(self.users), server)
        directory_service_pb2_grpc.add_DirectoryServiceServicer_to_server(DirectoryServicer(robot.robot_time_s),
                                                                          server)
        robot_id_service_pb2_grpc.add_RobotIdServiceServicer_to_server(RobotIdServicer("sim-spot-0001"), server)
        time_sync_service_pb2_grpc.add_TimeSyncServiceServicer_to_server(TimeSyncServicer(robot.robot_time_s),
                                                                          server)
        reset = robot.reset_objects if robot.options.reset_objects_on_acquire else None
        lease_service_pb2_grpc.add_LeaseServiceServicer_to_server(LeaseServicer(leases, self.username, reset),
                                                                  server)
        estop_service_pb2_grpc.add_EstopServiceServicer_to_server(EstopServicer(robot.estop), server)
        power_service_pb2_grpc.add_PowerServiceServicer_to_server(PowerServicer(robot, leases), server)
        robot_state_service_pb2_grpc.add_RobotStateServiceServicer_to_server(RobotStateServicer(robot), server)
        robot_command_service_pb2_grpc.add_RobotCommandServiceServicer_to_server(
            RobotCommandServicer(robot, leases), server)
        image_service_pb2_grpc.add_ImageServiceServicer_to_server(ImageServicer(robot, k), server)
        manipulation_api_service_pb2_grpc.add_ManipulationApiServiceServicer_to_server(
            ManipulationServicer(robot, leases, self.picks, k, self._grasp_timeout_s), server)
        world_object_service_pb2_grpc.add_WorldObjectServiceServicer_to_server(WorldObjectServicer(robot), server)

    def stop(self, grace_s: float = 0.5) -> None:
        """Stop serving (in-flight RPCs get ``grace_s``) and stop the robot (idempotent)."""
        with self._lock:
            server, self._server = self._server, None
        if server is not None:
            server.stop(grace_s).wait(timeout=grace_s + 5.0)
            log.info("simulated Spot on port %d stopped", self._port)
        self.picks.cancel("the robot shut down")
        self.robot.stop()

    def kill(self) -> None:
        """Stop at once, as if the robot lost power: open RPCs fail, nothing is returned gracefully."""
        self.stop(grace_s=0.0)

    # ---- fault injection ---------------------------------------------------------------------------------

    def engage_estop(self, reason: str = "e-stop button pressed on the simulated Spot") -> None:
        """Press the hardware e-stop: motor power is cut at the next physics tick."""
        self.robot.estop.press_button(reason)

    def release_estop(self) -> None:
        """Release the hardware e-stop (the motors stay off until powered on)."""
        self.robot.estop.release_button()

    def __enter__(self) -> SimSpotServer:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()


__all__ = ["OPEN_METHODS", "SimSpotServer"]
