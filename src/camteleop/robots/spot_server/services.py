"""gRPC servicers of the simulated Spot, built on bosdyn-api's servicer base classes.

Each servicer translates protos to calls on :class:`~camteleop.robots.spot_server.robot.SimulatedSpot` (or the
lease, e-stop and user bookkeeping) and back. Response headers (request echo, robot-clock timestamps, the
error code) are filled by the server's interceptor; a servicer only sets ``header.error`` for a bad request.
"""

from __future__ import annotations

import logging
import math
import secrets
import threading
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
from bosdyn.api import (
    arm_command_pb2,
    auth_pb2,
    auth_service_pb2_grpc,
    basic_command_pb2,
    directory_pb2,
    directory_service_pb2_grpc,
    estop_service_pb2_grpc,
    geometry_pb2,
    gripper_command_pb2,
    header_pb2,
    image_pb2,
    image_service_pb2_grpc,
    lease_pb2,
    lease_service_pb2_grpc,
    manipulation_api_pb2,
    manipulation_api_service_pb2_grpc,
    power_pb2,
    power_service_pb2_grpc,
    robot_command_pb2,
    robot_command_service_pb2_grpc,
    robot_id_pb2,
    robot_id_service_pb2_grpc,
    robot_state_pb2,
    robot_state_service_pb2_grpc,
    time_sync_pb2,
    time_sync_service_pb2_grpc,
    world_object_pb2,
    world_object_service_pb2_grpc,
)
from bosdyn.client.frame_helpers import get_a_tform_b

from camteleop.errors import InvalidInputError
from camteleop.geometry import Pose, matrix_from_quat_xyzw, quat_xyzw_from_matrix
from camteleop.robots.spot_server.estop import LEVEL_NONE, EstopAuthority
from camteleop.robots.spot_server.grasp import PickRequest, PickRoutine
from camteleop.robots.spot_server.leases import LeaseAuthority
from camteleop.robots.spot_server.robot import (
    API_ARM_JOINTS,
    API_JAW_JOINT,
    APPLYING_FORCE,
    AT_GOAL,
    CANCELLED,
    COMPLETE,
    HAND_CAMERA_FRAME,
    HOLDING_ITEM,
    OVERRIDDEN,
    POWER_OFF,
    POWER_ON,
    POWER_POWERING_OFF,
    POWER_POWERING_ON,
    STALLED,
    ArmRequest,
    CommandRecord,
    CommandRejectedError,
    SimulatedSpot,
)
from camteleop.types import Intrinsics

log = logging.getLogger(__name__)

HAND_COLOR_SOURCE = "hand_color_image"
HAND_DEPTH_SOURCE = "hand_depth_in_hand_color_frame"
#: The simulation's stand-in for onboard segmentation: per pixel 1 + the index of the scene object seen there
#: (in ``SceneSpec.objects`` order), 0 for anything else; 16-bit greyscale. A real Spot has no such source.
HAND_SEGMENTATION_SOURCE = "hand_segmentation_image"
DEPTH_SCALE = 1000.0  # depth image units per metre (millimetres)


# ---- proto helpers ----------------------------------------------------------------------------------------


def pose_to_proto(pose: Pose) -> Any:
    """A :class:`Pose` as ``bosdyn.api.SE3Pose`` (quaternion w, x, y, z)."""
    x, y, z, w = quat_xyzw_from_matrix(pose.rotation)
    t = pose.translation
    return geometry_pb2.SE3Pose(position=geometry_pb2.Vec3(x=t[0], y=t[1], z=t[2]),
                                rotation=geometry_pb2.Quaternion(w=w, x=x, y=y, z=z))


def pose_from_proto(proto: Any) -> Pose:
    """A ``bosdyn.api.SE3Pose`` (or ``math_helpers.SE3Pose``) as a :class:`Pose`.

    Raises:
        InvalidInputError: Zero or non-finite quaternion or position.
    """
    q, p = proto.rotation, proto.position
    return Pose(matrix_from_quat_xyzw([q.x, q.y, q.z, q.w]), np.array([p.x, p.y, p.z]))


def tree_to_proto(tree: dict[str, tuple[str, Pose]]) -> Any:
    """A frame tree (child -> (parent, parent_T_child)) as ``bosdyn.api.FrameTreeSnapshot``."""
    snap = geometry_pb2.FrameTreeSnapshot()
    for child, (parent, parent_T_child) in tree.items():
        edge = snap.child_to_parent_edge_map[child]
        edge.parent_frame_name = parent
        edge.parent_tform_child.CopyFrom(pose_to_proto(parent_T_child))
    return snap


def timestamp(seconds: float) -> Any:
    """A ``google.protobuf.Timestamp`` for epoch seconds."""
    from google.protobuf import timestamp_pb2

    ts = timestamp_pb2.Timestamp()
    ts.FromNanoseconds(int(seconds * 1e9))
    return ts


def _seconds(duration: Any) -> float:
    return float(duration.seconds) + float(duration.nanos) * 1e-9


def _invalid(response: Any, message: str) -> Any:
    response.header.error.code = header_pb2.CommonError.CODE_INVALID_REQUEST
    response.header.error.message = message
    log.info("invalid request: %s", message)
    return response


# ---- users, directory, id, time ---------------------------------------------------------------------------


class Users:
    """The one user account and the tokens issued to it (thread-safe)."""

    def __init__(self, username: str, password: str) -> None:
        self.username, self._password = username, password
        self._tokens: set[str] = set()
        self._lock = threading.Lock()

    def login(self, username: str, password: str) -> str | None:
        """A new token for a correct username and password, else None."""
        if not (secrets.compare_digest(username.encode(), self.username.encode())
                and secrets.compare_digest(password.encode(), self._password.encode())):
            return None
        return self._issue()

    def refresh(self, token: str) -> str | None:
        """A new token for a valid one, else None."""
        return self._issue() if self.valid(token) else None

    def _issue(self) -> str:
        token = secrets.token_urlsafe(32)
        with self._lock:
            self._tokens.add(token)
        return token

    def valid(self, token: str) -> bool:
        """Whether ``token`` was issued by this server."""
        with self._lock:
            return token in self._tokens


class AuthServicer(auth_service_pb2_grpc.AuthServiceServicer):  # type: ignore[misc]
    """Username/password login and token refresh."""

    def __init__(self, users: Users) -> None:
        self._users = users

    def GetAuthToken(self, request: Any, context: Any) -> Any:
        """Serve the ``GetAuthToken`` RPC."""
        resp = auth_pb2.GetAuthTokenResponse()
        if request.token:
            token = self._users.refresh(request.token)
            resp.status = resp.STATUS_OK if token else resp.STATUS_INVALID_TOKEN
        else:
            token = self._users.login(request.username, request.password)
            resp.status = resp.STATUS_OK if token else resp.STATUS_INVALID_LOGIN
            if token is None:
                log.warning("login refused for user %r", request.username)
        resp.token = token or ""
        return resp


#: Service name -> (type, user token required). Authorities are ``<name>.spot.robot``.
SERVICES: dict[str, str] = {
    "auth": "bosdyn.api.AuthService",
    "directory": "bosdyn.api.DirectoryService",
    "robot-id": "bosdyn.api.RobotIdService",
    "time-sync": "bosdyn.api.TimeSyncService",
    "lease": "bosdyn.api.LeaseService",
    "estop": "bosdyn.api.EstopService",
    "power": "bosdyn.api.PowerService",
    "robot-state": "bosdyn.api.RobotStateService",
    "robot-command": "bosdyn.api.RobotCommandService",
    "image": "bosdyn.api.ImageService",
    "manipulation": "bosdyn.api.ManipulationApiService",
    "world-objects": "bosdyn.api.WorldObjectService",
}


class DirectoryServicer(directory_service_pb2_grpc.DirectoryServiceServicer):  # type: ignore[misc]
    """Lists the services this server implements."""

    def __init__(self, robot_time_s: Callable[[], float]) -> None:
        now = timestamp(robot_time_s())
        self._entries = [directory_pb2.ServiceEntry(name=name, type=kind, authority=f"{name}.spot.robot",
                                                    last_update=now,
                                                    user_token_required=name not in ("auth", "robot-id"))
                         for name, kind in SERVICES.items()]

    def ListServiceEntries(self, request: Any, context: Any) -> Any:
        """Serve the ``ListServiceEntries`` RPC."""
        return directory_pb2.ListServiceEntriesResponse(service_entries=self._entries)

    def GetServiceEntry(self, request: Any, context: Any) -> Any:
        """Serve the ``GetServiceEntry`` RPC."""
        resp = directory_pb2.GetServiceEntryResponse()
        entry = next((e for e in self._entries if e.name == request.service_name), None)
        if entry is None:
            resp.status = resp.STATUS_NONEXISTENT_SERVICE
        else:
            resp.status = resp.STATUS_OK
            resp.service_entry.CopyFrom(entry)
        return resp


class RobotIdServicer(robot_id_service_pb2_grpc.RobotIdServiceServicer):  # type: ignore[misc]
    """Identifies the robot as a simulated Spot."""

    def __init__(self, serial: str) -> None:
        self._id = robot_id_pb2.RobotId(serial_number=serial, species="spot", version="sim",
                                        nickname="camteleop simulated Spot", computer_serial_number=serial)
        self._id.software_release.version.major_version = 5
        self._id.software_release.version.minor_version = 2
        self._id.software_release.name = "camteleop-sim-spot"

    def GetRobotId(self, request: Any, context: Any) -> Any:
        """Serve the ``GetRobotId`` RPC."""
        return robot_id_pb2.RobotIdResponse(robot_id=self._id)


class TimeSyncServicer(time_sync_service_pb2_grpc.TimeSyncServiceServicer):  # type: ignore[misc]
    """NTP-style clock skew estimation; keeps the lowest-latency round trip per client clock."""

    def __init__(self, robot_time_s: Callable[[], float]) -> None:
        self._robot_time_s = robot_time_s
        self._best: dict[str, tuple[int, int]] = {}  # clock id -> (round trip ns, skew ns)
        self._lock = threading.Lock()

    def TimeSyncUpdate(self, request: Any, context: Any) -> Any:
        """Serve the ``TimeSyncUpdate`` RPC."""
        resp = time_sync_pb2.TimeSyncUpdateResponse()
        clock = request.clock_identifier or secrets.token_hex(8)
        resp.clock_identifier = clock
        rt = request.previous_round_trip
        with self._lock:
            if request.HasField("previous_round_trip") and rt.client_tx.seconds and rt.client_rx.seconds:
                c_tx, s_rx = rt.client_tx.ToNanoseconds(), rt.server_rx.ToNanoseconds()
                s_tx, c_rx = rt.server_tx.ToNanoseconds(), rt.client_rx.ToNanoseconds()
                rtt = (c_rx - c_tx) - (s_tx - s_rx)
                skew = ((s_rx - c_tx) + (s_tx - c_rx)) // 2
                best = self._best.get(clock)
                if rtt >= 0 and (best is None or rtt <= best[0]):
                    self._best[clock] = (rtt, skew)
            best = self._best.get(clock)
            if best is None:
                resp.state.status = resp.state.STATUS_MORE_SAMPLES_NEEDED
            else:
                resp.state.status = resp.state.STATUS_OK
                resp.state.best_estimate.round_trip_time.FromNanoseconds(best[0])
                resp.state.best_estimate.clock_skew.FromNanoseconds(best[1])
                resp.state.measurement_time.CopyFrom(timestamp(self._robot_time_s()))
        return resp


# ---- lease, e-stop, power ---------------------------------------------------------------------------------


class LeaseServicer(lease_service_pb2_grpc.LeaseServiceServicer):  # type: ignore[misc]
    """Acquire, take, return, retain and list the body lease."""

    def __init__(self, leases: LeaseAuthority, username: str,
                 on_acquire: Callable[[], None] | None = None) -> None:
        self._leases, self._username = leases, username
        self._on_acquire = on_acquire

    def _owner(self, request: Any) -> Any:
        return lease_pb2.LeaseOwner(client_name=request.header.client_name, user_name=self._username)

    def AcquireLease(self, request: Any, context: Any) -> Any:
        """Serve the ``AcquireLease`` RPC (a free lease acquired starts a new client session: ``on_acquire``)."""
        resp = self._leases.acquire(request.resource, self._owner(request))
        if resp.status == resp.STATUS_OK and self._on_acquire is not None:
            self._on_acquire()
        return resp

    def TakeLease(self, request: Any, context: Any) -> Any:
        """Serve the ``TakeLease`` RPC."""
        return self._leases.take(request.resource, self._owner(request))

    def ReturnLease(self, request: Any, context: Any) -> Any:
        """Serve the ``ReturnLease`` RPC."""
        return self._leases.return_lease(request.lease)

    def RetainLease(self, request: Any, context: Any) -> Any:
        """Serve the ``RetainLease`` RPC."""
        return lease_pb2.RetainLeaseResponse(lease_use_result=self._leases.check(request.lease))

    def ListLeases(self, request: Any, context: Any) -> Any:
        """Serve the ``ListLeases`` RPC."""
        return self._leases.list_leases()


class EstopServicer(estop_service_pb2_grpc.EstopServiceServicer):  # type: ignore[misc]
    """Software e-stop endpoints (the logic lives in :class:`EstopAuthority`)."""

    def __init__(self, estop: EstopAuthority) -> None:
        self._estop = estop

    def RegisterEstopEndpoint(self, request: Any, context: Any) -> Any:
        """Serve the ``RegisterEstopEndpoint`` RPC."""
        return self._estop.register(request)

    def DeregisterEstopEndpoint(self, request: Any, context: Any) -> Any:
        """Serve the ``DeregisterEstopEndpoint`` RPC."""
        return self._estop.deregister(request)

    def EstopCheckIn(self, request: Any, context: Any) -> Any:
        """Serve the ``EstopCheckIn`` RPC."""
        return self._estop.check_in(request)

    def GetEstopConfig(self, request: Any, context: Any) -> Any:
        """Serve the ``GetEstopConfig`` RPC."""
        return self._estop.get_config()

    def SetEstopConfig(self, request: Any, context: Any) -> Any:
        """Serve the ``SetEstopConfig`` RPC."""
        return self._estop.set_config(request)

    def GetEstopSystemStatus(self, request: Any, context: Any) -> Any:
        """Serve the ``GetEstopSystemStatus`` RPC."""
        return self._estop.system_status()


_POWER_STATUS = {"in_progress": power_pb2.STATUS_IN_PROGRESS, "success": power_pb2.STATUS_SUCCESS,
                 "estopped": power_pb2.STATUS_ESTOPPED, "overridden": power_pb2.STATUS_OVERRIDDEN,
                 "unknown": power_pb2.STATUS_UNKNOWN}


class PowerServicer(power_service_pb2_grpc.PowerServiceServicer):  # type: ignore[misc]
    """Motor power on and off (needs the lease)."""

    def __init__(self, spot: SimulatedSpot, leases: LeaseAuthority) -> None:
        self._spot, self._leases = spot, leases

    def PowerCommand(self, request: Any, context: Any) -> Any:
        """Serve the ``PowerCommand`` RPC."""
        resp = power_pb2.PowerCommandResponse()
        resp.lease_use_result.CopyFrom(self._leases.check(request.lease))
        if resp.lease_use_result.status != lease_pb2.LeaseUseResult.STATUS_OK:
            resp.status = power_pb2.STATUS_UNKNOWN
            return resp
        req = power_pb2.PowerCommandRequest
        if request.request not in (req.REQUEST_ON_MOTORS, req.REQUEST_OFF_MOTORS):
            resp.status = power_pb2.INCOMPATIBLE_HARDWARE_ERROR
            return resp
        status, pid = self._spot.request_power(request.request == req.REQUEST_ON_MOTORS)
        resp.status = _POWER_STATUS[status]
        resp.power_command_id = pid
        return resp

    def PowerCommandFeedback(self, request: Any, context: Any) -> Any:
        """Serve the ``PowerCommandFeedback`` RPC."""
        status = self._spot.power_feedback(request.power_command_id)
        resp = power_pb2.PowerCommandFeedbackResponse(status=_POWER_STATUS[status])
        if status == "unknown":
            return _invalid(resp, f"unknown power command id {request.power_command_id}")
        return resp


# ---- robot state ------------------------------------------------------------------------------------------

_MOTOR_STATE = {POWER_OFF: robot_state_pb2.PowerState.STATE_OFF, POWER_ON: robot_state_pb2.PowerState.STATE_ON,
                POWER_POWERING_ON: robot_state_pb2.PowerState.STATE_POWERING_ON,
                POWER_POWERING_OFF: robot_state_pb2.PowerState.STATE_POWERING_OFF}


class RobotStateServicer(robot_state_service_pb2_grpc.RobotStateServiceServicer):  # type: ignore[misc]
    """Joint states, the kinematic frame tree, power, e-stop and manipulator state."""

    def __init__(self, spot: SimulatedSpot) -> None:
        self._spot = spot

    def GetRobotState(self, request: Any, context: Any) -> Any:
        """Serve the ``GetRobotState`` RPC."""
        snap = self._spot.snapshot()
        state = robot_state_pb2.RobotState()
        now = timestamp(snap.t_robot_s)
        state.power_state.timestamp.CopyFrom(now)
        state.power_state.motor_power_state = _MOTOR_STATE[snap.power]
        state.power_state.shore_power_state = robot_state_pb2.PowerState.STATE_OFF_SHORE_POWER
        estop = state.estop_states.add(name="software_estop", type=robot_state_pb2.EStopState.TYPE_SOFTWARE)
        estop.timestamp.CopyFrom(now)
        engaged = snap.estop_level != LEVEL_NONE
        estop.state = (robot_state_pb2.EStopState.STATE_ESTOPPED if engaged
                       else robot_state_pb2.EStopState.STATE_NOT_ESTOPPED)
        estop.state_description = snap.estop_reason
        kin = state.kinematic_state
        kin.acquisition_timestamp.CopyFrom(now)
        for name, q, qd in zip(API_ARM_JOINTS, snap.q_rad, snap.qd_rad_s, strict=True):
            joint = kin.joint_states.add(name=name)
            joint.position.value, joint.velocity.value = float(q), float(qd)
        jaw = kin.joint_states.add(name=API_JAW_JOINT)
        jaw.position.value = snap.jaw_rad
        kin.transforms_snapshot.CopyFrom(tree_to_proto(self._spot.frame_tree(snap)))
        manip = state.manipulator_state
        manip.gripper_open_percentage = 100.0 * snap.gripper_open_fraction
        manip.is_gripper_holding_item = snap.holding
        manip.stow_state = (robot_state_pb2.ManipulatorState.STOWSTATE_STOWED if snap.stowed
                            else robot_state_pb2.ManipulatorState.STOWSTATE_DEPLOYED)
        behavior = robot_state_pb2.BehaviorState
        state.behavior_state.state = (behavior.STATE_STANDING if snap.standing else behavior.STATE_NOT_READY)
        return robot_state_pb2.RobotStateResponse(robot_state=state)

    def GetRobotMetrics(self, request: Any, context: Any) -> Any:
        """Serve the ``GetRobotMetrics`` RPC."""
        return robot_state_pb2.RobotMetricsResponse()

    def GetRobotHardwareConfiguration(self, request: Any, context: Any) -> Any:
        """Serve the ``GetRobotHardwareConfiguration`` RPC."""
        return robot_state_pb2.RobotHardwareConfigurationResponse()

    def GetRobotLinkModel(self, request: Any, context: Any) -> Any:
        """Serve the ``GetRobotLinkModel`` RPC."""
        return _invalid(robot_state_pb2.RobotLinkModelResponse(), "the simulated Spot serves no link models")


# ---- robot command ----------------------------------------------------------------------------------------

_REJECTED_STATUS = {"not_powered_on": robot_command_pb2.RobotCommandResponse.STATUS_NOT_POWERED_ON,
                    "unknown_frame": robot_command_pb2.RobotCommandResponse.STATUS_UNKNOWN_FRAME,
                    "unsupported": robot_command_pb2.RobotCommandResponse.STATUS_UNSUPPORTED,
                    "invalid_request": robot_command_pb2.RobotCommandResponse.STATUS_INVALID_REQUEST}


def _trajectory_duration(trajectory: Any, point: Any, now_robot_s: float) -> float | None:
    """Seconds from now until ``point`` is due (reference time = now when unset); None if the point has no time."""
    if not point.HasField("time_since_reference"):
        return None
    ref = trajectory.reference_time.ToNanoseconds() * 1e-9 if trajectory.HasField("reference_time") else now_robot_s
    return max(0.0, ref + _seconds(point.time_since_reference) - now_robot_s)


def decode_arm(arm: Any, now_robot_s: float) -> ArmRequest:
    """An ``ArmCommand.Request`` as an :class:`ArmRequest` (the last point of a trajectory is the goal).

    Raises:
        CommandRejectedError: Unsupported command kind or malformed values.
    """
    kind = arm.WhichOneof("command")
    if kind == "arm_cartesian_command":
        cart = arm.arm_cartesian_command
        if not cart.pose_trajectory_in_task.points:
            raise CommandRejectedError("invalid_request", "the arm pose trajectory has no points")
        if cart.HasField("wrist_tform_tool"):
            tool = pose_from_proto(cart.wrist_tform_tool)
            if not np.allclose(tool.matrix, np.eye(4), atol=1e-9):
                raise CommandRejectedError("unsupported", "wrist_tform_tool other than the hand frame is not supported")
        point = cart.pose_trajectory_in_task.points[-1]
        try:
            task_T_hand = pose_from_proto(point.pose)
            root_T_task = pose_from_proto(cart.root_tform_task) if cart.HasField("root_tform_task") else Pose()
        except InvalidInputError as exc:
            raise CommandRejectedError("invalid_request", f"bad arm pose: {exc}") from None
        duration = _trajectory_duration(cart.pose_trajectory_in_task, point, now_robot_s)
        return ArmRequest("cartesian", frame=cart.root_frame_name, frame_T_hand=root_T_task @ task_T_hand,
                          duration_s=0.0 if duration is None else duration)
    if kind == "arm_joint_move_command":
        traj = arm.arm_joint_move_command.trajectory
        if not traj.points:
            raise CommandRejectedError("invalid_request", "the arm joint trajectory has no points")
        point = traj.points[-1]
        names = ("sh0", "sh1", "el0", "el1", "wr0", "wr1")
        q = np.array([getattr(point.position, n).value if point.position.HasField(n) else np.nan for n in names])
        if not np.all(np.isfinite(q[~np.isnan(q)])):
            raise CommandRejectedError("invalid_request", "arm joint targets must be finite")
        return ArmRequest("joint", q_goal=q, duration_s=_trajectory_duration(traj, point, now_robot_s))
    if kind == "named_arm_position_command":
        named = arm_command_pb2.NamedArmPositionsCommand
        position = arm.named_arm_position_command.position
        if position == named.POSITIONS_STOW:
            return ArmRequest("stow")
        if position == named.POSITIONS_READY:
            return ArmRequest("ready")
        raise CommandRejectedError("unsupported",
                                   f"named arm position {named.Positions.Name(position)} is not supported")
    if kind == "arm_stop_command":
        return ArmRequest("stop")
    raise CommandRejectedError("unsupported", f"arm command {kind!r} is not supported by the simulated Spot")


class RobotCommandServicer(robot_command_service_pb2_grpc.RobotCommandServiceServicer):  # type: ignore[misc]
    """Arm pose/joint/named/stop commands, the claw gripper, stand/sit, safe power off; per-part feedback."""

    def __init__(self, spot: SimulatedSpot, leases: LeaseAuthority) -> None:
        self._spot, self._leases = spot, leases

    def RobotCommand(self, request: Any, context: Any) -> Any:
        """Serve the ``RobotCommand`` RPC."""
        resp = robot_command_pb2.RobotCommandResponse()
        resp.lease_use_result.CopyFrom(self._leases.check(request.lease))
        if resp.lease_use_result.status != lease_pb2.LeaseUseResult.STATUS_OK:
            resp.status = resp.STATUS_UNKNOWN
            resp.message = "lease not valid"
            return resp
        try:
            parts = self._decode(request.command)
            rec = self._spot.command(**parts)
        except CommandRejectedError as exc:
            resp.status = _REJECTED_STATUS.get(exc.status, resp.STATUS_INVALID_REQUEST)
            resp.message = str(exc)
            return resp
        resp.status = resp.STATUS_OK
        resp.robot_command_id = rec.id
        return resp

    def _decode(self, command: Any) -> dict[str, Any]:
        parts: dict[str, Any] = {}
        kind = command.WhichOneof("command")
        if kind == "full_body_command":
            body = command.full_body_command.WhichOneof("command")
            if body in ("stop_request", "freeze_request"):
                parts["full_body"] = "stop"
            elif body == "safe_power_off_request":
                parts["full_body"] = "safe_power_off"
            else:
                raise CommandRejectedError("unsupported", f"full body command {body!r} is not supported")
            return parts
        if kind != "synchronized_command":
            raise CommandRejectedError("invalid_request", "the robot command is empty")
        sync = command.synchronized_command
        if sync.HasField("arm_command"):
            parts["arm"] = decode_arm(sync.arm_command, self._spot.robot_time_s())
        if sync.HasField("gripper_command"):
            grip = sync.gripper_command
            if grip.WhichOneof("command") != "claw_gripper_command" or not grip.claw_gripper_command.trajectory.points:
                raise CommandRejectedError("invalid_request", "the gripper command needs a claw trajectory point")
            parts["gripper_rad"] = float(grip.claw_gripper_command.trajectory.points[-1].point)
        if sync.HasField("mobility_command"):
            mob = sync.mobility_command.WhichOneof("command")
            if mob == "stand_request":
                parts["mobility"] = "stand"
            elif mob == "sit_request":
                parts["mobility"] = "sit"
            else:
                raise CommandRejectedError("unsupported", f"mobility command {mob!r} is not supported (the simulated "
                                                     "body does not walk)")
        return parts

    def RobotCommandFeedback(self, request: Any, context: Any) -> Any:
        """Serve the ``RobotCommandFeedback`` RPC."""
        resp = robot_command_pb2.RobotCommandFeedbackResponse()
        rec = self._spot.record(request.robot_command_id)
        if rec is None:
            return _invalid(resp, f"unknown robot command id {request.robot_command_id}")
        _fill_feedback(resp.feedback, rec)
        return resp

    def ClearBehaviorFault(self, request: Any, context: Any) -> Any:
        """Serve the ``ClearBehaviorFault`` RPC."""
        resp = robot_command_pb2.ClearBehaviorFaultResponse()
        resp.lease_use_result.CopyFrom(self._leases.check(request.lease))
        resp.status = resp.STATUS_CLEARED
        return resp


def _top_status(status: str) -> int:
    fb = basic_command_pb2.RobotCommandFeedbackStatus
    return {OVERRIDDEN: fb.STATUS_COMMAND_OVERRIDDEN, CANCELLED: fb.STATUS_ROBOT_FROZEN}.get(status,
                                                                                          fb.STATUS_PROCESSING)


def _fill_feedback(fb: Any, rec: CommandRecord) -> None:
    if rec.full_body is not None and rec.arm is None and rec.gripper_target_rad is None and rec.mobility is None:
        body = fb.full_body_feedback
        body.status = _top_status(rec.full_body_status)
        if rec.full_body == "safe_power_off":
            spo = basic_command_pb2.SafePowerOffCommand.Feedback
            body.safe_power_off_feedback.status = (spo.STATUS_POWERED_OFF if rec.full_body_status == COMPLETE
                                                   else spo.STATUS_IN_PROGRESS)
        else:
            body.stop_feedback.SetInParent()
        return
    sync = fb.synchronized_feedback
    if rec.arm is not None:
        arm = sync.arm_command_feedback
        arm.status = _top_status(rec.arm_status)
        if rec.arm == "cartesian":
            cart = arm_command_pb2.ArmCartesianCommand.Feedback
            arm.arm_cartesian_feedback.status = {COMPLETE: cart.STATUS_TRAJECTORY_COMPLETE,
                                                 STALLED: cart.STATUS_TRAJECTORY_STALLED,
                                                 CANCELLED: cart.STATUS_TRAJECTORY_CANCELLED,
                                                 OVERRIDDEN: cart.STATUS_TRAJECTORY_CANCELLED}.get(
                rec.arm_status, cart.STATUS_IN_PROGRESS)
            arm.arm_cartesian_feedback.measured_pos_distance_to_goal = rec.pos_distance_m
            arm.arm_cartesian_feedback.measured_rot_distance_to_goal = rec.rot_distance_rad
        elif rec.arm == "joint":
            joint = arm_command_pb2.ArmJointMoveCommand.Feedback
            arm.arm_joint_move_feedback.status = {COMPLETE: joint.STATUS_COMPLETE, STALLED: joint.STATUS_STALLED}.get(
                rec.arm_status, joint.STATUS_IN_PROGRESS)
            arm.arm_joint_move_feedback.planner_status = (joint.PLANNER_STATUS_MODIFIED if rec.arm_planner_modified
                                                          else joint.PLANNER_STATUS_SUCCESS)
        elif rec.arm in ("stow", "ready"):
            named = arm_command_pb2.NamedArmPositionsCommand.Feedback
            arm.named_arm_position_feedback.status = {COMPLETE: named.STATUS_COMPLETE,
                                                      HOLDING_ITEM: named.STATUS_STALLED_HOLDING_ITEM}.get(
                rec.arm_status, named.STATUS_IN_PROGRESS)
        else:
            arm.arm_stop_feedback.SetInParent()
    if rec.gripper_target_rad is not None:
        grip = sync.gripper_command_feedback
        grip.status = _top_status(rec.gripper_status)
        claw = gripper_command_pb2.ClawGripperCommand.Feedback
        grip.claw_gripper_feedback.status = {AT_GOAL: claw.STATUS_AT_GOAL,
                                             APPLYING_FORCE: claw.STATUS_APPLYING_FORCE}.get(
            rec.gripper_status, claw.STATUS_IN_PROGRESS)
    if rec.mobility is not None:
        mob = sync.mobility_command_feedback
        mob.status = _top_status(rec.mobility_status)
        done = rec.mobility_status == COMPLETE
        if rec.mobility == "stand":
            stand = basic_command_pb2.StandCommand.Feedback
            mob.stand_feedback.status = stand.STATUS_IS_STANDING if done else stand.STATUS_IN_PROGRESS
            mob.stand_feedback.standing_state = stand.STANDING_CONTROLLED
        else:
            sit = basic_command_pb2.SitCommand.Feedback
            mob.sit_feedback.status = sit.STATUS_IS_SITTING if done else sit.STATUS_IN_PROGRESS


# ---- images -----------------------------------------------------------------------------------------------


class ImageServicer(image_service_pb2_grpc.ImageServiceServicer):  # type: ignore[misc]
    """The hand camera, all sources from one capture.

    ``hand_color_image`` (JPEG or RGB), ``hand_depth_in_hand_color_frame`` (16-bit mm) and
    ``hand_segmentation_image`` (16-bit object ids, see :data:`HAND_SEGMENTATION_SOURCE`).
    """

    SOURCES = (HAND_COLOR_SOURCE, HAND_DEPTH_SOURCE, HAND_SEGMENTATION_SOURCE)

    def __init__(self, spot: SimulatedSpot, intrinsics: Intrinsics) -> None:
        self._spot, self._k = spot, intrinsics
        self._object_lut: np.ndarray | None = None  # geom id -> 1 + object index (0: not an object)

    def _source(self, name: str) -> Any:
        src = image_pb2.ImageSource(name=name, cols=self._k.width, rows=self._k.height)
        pin = src.pinhole.intrinsics
        pin.focal_length.x, pin.focal_length.y = self._k.fx, self._k.fy
        pin.principal_point.x, pin.principal_point.y = self._k.cx, self._k.cy
        if name == HAND_COLOR_SOURCE:
            src.image_type = src.IMAGE_TYPE_VISUAL
            src.pixel_formats.append(image_pb2.Image.PIXEL_FORMAT_RGB_U8)
            src.image_formats.extend([image_pb2.Image.FORMAT_JPEG, image_pb2.Image.FORMAT_RAW])
        elif name == HAND_DEPTH_SOURCE:
            src.image_type = src.IMAGE_TYPE_DEPTH
            src.depth_scale = DEPTH_SCALE
            src.pixel_formats.append(image_pb2.Image.PIXEL_FORMAT_DEPTH_U16)
            src.image_formats.append(image_pb2.Image.FORMAT_RAW)
        else:
            src.image_type = src.IMAGE_TYPE_UNKNOWN
            src.pixel_formats.append(image_pb2.Image.PIXEL_FORMAT_GREYSCALE_U16)
            src.image_formats.append(image_pb2.Image.FORMAT_RAW)
        return src

    def ListImageSources(self, request: Any, context: Any) -> Any:
        """Serve the ``ListImageSources`` RPC."""
        return image_pb2.ListImageSourcesResponse(image_sources=[self._source(n) for n in self.SOURCES])

    def _object_ids(self, sim: Any) -> np.ndarray:
        """Per pixel of the hand camera: 1 + the scene object's index, 0 elsewhere (runs in the physics thread)."""
        if self._object_lut is None:
            index = {o.name: i + 1 for i, o in enumerate(sim.scene.objects)}
            lut = np.zeros(int(sim.model.ngeom) + 1, dtype=np.uint16)  # the last entry: background (-1)
            for geom, name in sim.object_geoms().items():
                lut[geom] = index[name]
            self._object_lut = lut
        geoms = sim.render_segmentation("hand")
        return np.asarray(self._object_lut[np.where(geoms >= 0, geoms, -1)])

    def GetImage(self, request: Any, context: Any) -> Any:
        """Serve the ``GetImage`` RPC."""
        resp = image_pb2.GetImageResponse()
        if not request.image_requests:
            return _invalid(resp, "no image requested")
        wanted = {r.image_source_name for r in request.image_requests}
        want_depth, want_ids = HAND_DEPTH_SOURCE in wanted, HAND_SEGMENTATION_SOURCE in wanted

        def capture(sim: Any) -> tuple[Any, Any, Any, Pose, Pose]:
            rgb, depth = sim.render("hand", depth=want_depth)
            ids = self._object_ids(sim) if want_ids else None
            return rgb, depth, ids, sim.state().body_T_hand, sim.body_T_camera("hand")

        rgb, depth_m, ids, body_T_hand, body_T_camera = self._spot.call(capture)
        snap = self._spot.snapshot()
        tree = self._spot.frame_tree(snap)
        tree["hand"] = ("body", body_T_hand)  # the hand where the image was taken
        tree[HAND_CAMERA_FRAME] = ("hand", body_T_hand.inverse() @ body_T_camera)
        transforms = tree_to_proto(tree)
        for req in request.image_requests:
            out = resp.image_responses.add()
            out.status = self._encode(req, out, rgb, depth_m, ids)
            out.shot.acquisition_time.CopyFrom(timestamp(snap.t_robot_s))
            out.shot.transforms_snapshot.CopyFrom(transforms)
            out.shot.frame_name_image_sensor = HAND_CAMERA_FRAME
        return resp

    def _encode(self, req: Any, out: Any, rgb: Any, depth_m: Any, ids: Any) -> int:
        ir = image_pb2.ImageResponse
        fmt = image_pb2.Image
        name = req.image_source_name
        if name not in self.SOURCES:
            return int(ir.STATUS_UNKNOWN_CAMERA)
        out.source.CopyFrom(self._source(name))
        if req.resize_ratio not in (0.0, 1.0):
            return int(ir.STATUS_UNSUPPORTED_RESIZE_RATIO_REQUESTED)
        image = out.shot.image
        image.cols, image.rows = self._k.width, self._k.height
        if name == HAND_COLOR_SOURCE:
            if req.pixel_format not in (fmt.PIXEL_FORMAT_UNKNOWN, fmt.PIXEL_FORMAT_RGB_U8):
                return int(ir.STATUS_UNSUPPORTED_PIXEL_FORMAT_REQUESTED)
            image.pixel_format = fmt.PIXEL_FORMAT_RGB_U8
            if req.image_format == fmt.FORMAT_RAW:
                image.format, image.data = fmt.FORMAT_RAW, np.ascontiguousarray(rgb).tobytes()
            elif req.image_format in (fmt.FORMAT_UNKNOWN, fmt.FORMAT_JPEG):
                quality = int(req.quality_percent) if 0 < req.quality_percent <= 100 else 75
                ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                        [cv2.IMWRITE_JPEG_QUALITY, quality])
                if not ok:
                    return int(ir.STATUS_IMAGE_DATA_ERROR)
                image.format, image.data = fmt.FORMAT_JPEG, jpeg.tobytes()
            else:
                return int(ir.STATUS_UNSUPPORTED_IMAGE_FORMAT_REQUESTED)
            return int(ir.STATUS_OK)
        want_pixels = fmt.PIXEL_FORMAT_DEPTH_U16 if name == HAND_DEPTH_SOURCE else fmt.PIXEL_FORMAT_GREYSCALE_U16
        if req.pixel_format not in (fmt.PIXEL_FORMAT_UNKNOWN, want_pixels):
            return int(ir.STATUS_UNSUPPORTED_PIXEL_FORMAT_REQUESTED)
        if req.image_format not in (fmt.FORMAT_UNKNOWN, fmt.FORMAT_RAW):
            return int(ir.STATUS_UNSUPPORTED_IMAGE_FORMAT_REQUESTED)
        image.pixel_format, image.format = want_pixels, fmt.FORMAT_RAW
        if name == HAND_SEGMENTATION_SOURCE:
            image.data = np.ascontiguousarray(ids, dtype="<u2").tobytes()
            return int(ir.STATUS_OK)
        mm = np.nan_to_num(depth_m * DEPTH_SCALE, nan=0.0, posinf=0.0)
        image.data = np.clip(np.round(mm), 0, 65535).astype("<u2").tobytes()
        return int(ir.STATUS_OK)


class WorldObjectServicer(world_object_service_pb2_grpc.WorldObjectServiceServicer):  # type: ignore[misc]
    """``ListWorldObjects``: the scene's graspable objects where the simulation has them.

    A real Spot lists what its perception tracks (fiducials, docks, ...), never our objects; the simulated one
    lists each object as a world object named after it (no type filter applies), whose frame (the same name) sits at the
    centre of the object's base in the snapshot's ``body`` frame. It is the simulation's truth, for the demo's
    report of what was placed; the control side never reads it.
    """

    def __init__(self, spot: SimulatedSpot) -> None:
        self._spot = spot

    def ListWorldObjects(self, request: Any, context: Any) -> Any:
        """Serve the ``ListWorldObjects`` RPC."""
        resp = world_object_pb2.ListWorldObjectResponse()
        poses = self._spot.call(lambda sim: [(n, sim.object_pose(n)) for n in sim.object_names])
        snap = self._spot.snapshot()
        tree = self._spot.frame_tree(snap)
        for i, (name, body_T_object) in enumerate(poses):
            obj = resp.world_objects.add(id=i + 1, name=name)
            obj.acquisition_time.CopyFrom(timestamp(snap.t_robot_s))
            obj.transforms_snapshot.CopyFrom(tree_to_proto({**tree, name: ("body", body_T_object)}))
        return resp

    def MutateWorldObjects(self, request: Any, context: Any) -> Any:
        """Serve the ``MutateWorldObjects`` RPC (not supported)."""
        return _invalid(world_object_pb2.MutateWorldObjectResponse(), "the simulated Spot's world objects are "
                                                                      "read-only")


# ---- manipulation -----------------------------------------------------------------------------------------


class ManipulationServicer(manipulation_api_service_pb2_grpc.ManipulationApiServiceServicer):  # type: ignore[misc]
    """``PickObjectInImage`` through the scripted :class:`PickRoutine`, and its feedback."""

    def __init__(self, spot: SimulatedSpot, leases: LeaseAuthority, picks: PickRoutine, intrinsics: Intrinsics,
                 grasp_timeout_s: float = 30.0) -> None:
        self._spot, self._leases, self._picks, self._k = spot, leases, picks, intrinsics
        self._timeout_s = grasp_timeout_s

    def ManipulationApi(self, request: Any, context: Any) -> Any:
        """Serve the ``ManipulationApi`` RPC."""
        resp = manipulation_api_pb2.ManipulationApiResponse()
        resp.lease_use_result.CopyFrom(self._leases.check(request.lease))
        if resp.lease_use_result.status != lease_pb2.LeaseUseResult.STATUS_OK:
            return resp
        kind = request.WhichOneof("manipulation_cmd")
        if kind != "pick_object_in_image":
            return _invalid(resp, f"manipulation command {kind!r} is not supported; use pick_object_in_image")
        pick = request.pick_object_in_image
        intr = pick.camera_model.intrinsics
        fx, fy = intr.focal_length.x, intr.focal_length.y
        if not (fx > 0 and fy > 0 and all(map(math.isfinite, (fx, fy, intr.principal_point.x,
                                                                intr.principal_point.y)))):
            return _invalid(resp, "pick_object_in_image needs the image's pinhole camera model")
        if not all(map(math.isfinite, (pick.pixel_xy.x, pick.pixel_xy.y))):
            return _invalid(resp, "pick_object_in_image pixel_xy must be finite")
        sensor = pick.frame_name_image_sensor
        try:
            body_T_sensor_proto = get_a_tform_b(pick.transforms_snapshot_for_camera, "body", sensor)
        except Exception as exc:  # the SDK raises several validation errors for a malformed tree
            return _invalid(resp, f"transforms_snapshot_for_camera is not a valid frame tree: {exc}")
        if body_T_sensor_proto is None:
            return _invalid(resp, f"frame {sensor!r} is not connected to 'body' in transforms_snapshot_for_camera")
        request_k = Intrinsics(self._k.width, self._k.height, fx, fy, intr.principal_point.x, intr.principal_point.y)
        plan_only = pick.walk_gaze_mode == manipulation_api_pb2.PICK_PLAN_ONLY
        try:
            body_T_sensor = pose_from_proto(body_T_sensor_proto)
        except InvalidInputError as exc:
            return _invalid(resp, f"bad sensor pose in the transforms snapshot: {exc}")
        resp.manipulation_cmd_id = self._picks.start(PickRequest((pick.pixel_xy.x, pick.pixel_xy.y), request_k,
                                                                 body_T_sensor, plan_only, self._timeout_s))
        return resp

    def ManipulationApiFeedback(self, request: Any, context: Any) -> Any:
        """Serve the ``ManipulationApiFeedback`` RPC."""
        resp = manipulation_api_pb2.ManipulationApiFeedbackResponse(manipulation_cmd_id=request.manipulation_cmd_id)
        rec = self._picks.state(request.manipulation_cmd_id)
        if rec is None:
            return _invalid(resp, f"unknown manipulation command id {request.manipulation_cmd_id}")
        resp.current_state = manipulation_api_pb2.ManipulationFeedbackState.Value(rec.state)
        resp.transforms_snapshot_manipulation_data.CopyFrom(tree_to_proto(self._spot.frame_tree()))
        return resp

    def OverrideGrasp(self, request: Any, context: Any) -> Any:
        """Serve the ``OverrideGrasp`` RPC."""
        return _invalid(manipulation_api_pb2.ApiGraspOverrideResponse(), "grasp overrides are not supported")


__all__ = [
    "DEPTH_SCALE",
    "HAND_COLOR_SOURCE",
    "HAND_DEPTH_SOURCE",
    "HAND_SEGMENTATION_SOURCE",
    "SERVICES",
    "AuthServicer",
    "DirectoryServicer",
    "EstopServicer",
    "ImageServicer",
    "LeaseServicer",
    "ManipulationServicer",
    "PowerServicer",
    "RobotCommandServicer",
    "RobotIdServicer",
    "RobotStateServicer",
    "TimeSyncServicer",
    "Users",
    "WorldObjectServicer",
    "decode_arm",
    "pose_from_proto",
    "pose_to_proto",
    "timestamp",
    "tree_to_proto",
]
