"""The simulated Spot's e-stop system: software endpoints and a hardware button.

Endpoints check in with challenge/response; the server owner (or a test) can press the button.

The stop level is the most severe of: the button, every registered endpoint's last valid check-in (an
endpoint that has not checked in within its timeout counts as CUT) and, with ``require_endpoint``, CUT while
no endpoint is registered.
"""

from __future__ import annotations

import ctypes
import logging
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Any

from bosdyn.api import estop_pb2

log = logging.getLogger(__name__)

LEVEL_CUT = estop_pb2.ESTOP_LEVEL_CUT
LEVEL_SETTLE_THEN_CUT = estop_pb2.ESTOP_LEVEL_SETTLE_THEN_CUT
LEVEL_NONE = estop_pb2.ESTOP_LEVEL_NONE
ROLE = "PDB_rooted"


def _seconds(duration: Any) -> float:
    return float(duration.seconds) + float(duration.nanos) * 1e-9


@dataclass
class _Endpoint:
    proto: Any
    timeout_s: float
    level: int = LEVEL_CUT
    last_valid_s: float = 0.0
    challenge: int | None = None


class EstopAuthority:
    """E-stop configuration, endpoints and the resulting stop level (thread-safe).

    Args:
        require_endpoint: Stop (CUT) while no endpoint is registered, as a real robot does; False lets a
            simulated robot run without an e-stop client.
    """

    def __init__(self, require_endpoint: bool = False) -> None:
        self._lock = threading.Lock()
        self._require_endpoint = require_endpoint
        self._config_count = 1
        self._config = estop_pb2.EstopConfig(unique_id="config-1")
        self._config.endpoints.add(role=ROLE, name="", timeout=_duration(10.0))
        self._endpoints: dict[str, _Endpoint] = {}
        self._button: str | None = None
        self._motors_on = False

    # ---- server-side button (tests, operator) -------------------------------------------------------------

    def press_button(self, reason: str = "hardware e-stop pressed") -> None:
        """Engage the hardware e-stop (CUT) until :meth:`release_button`."""
        with self._lock:
            self._button = reason
        log.warning("e-stop engaged: %s", reason)

    def release_button(self) -> None:
        """Release the hardware e-stop (software endpoints still count)."""
        with self._lock:
            self._button = None
        log.info("hardware e-stop released")

    def set_motors_on(self, on: bool) -> None:
        """Tell the authority whether motors are on (configuration changes need them off)."""
        with self._lock:
            self._motors_on = on

    # ---- the stop level ----------------------------------------------------------------------------------

    def level(self) -> tuple[int, str]:
        """The current stop level (``ESTOP_LEVEL_*``) and why."""
        now = time.monotonic()
        with self._lock:
            if self._button is not None:
                return LEVEL_CUT, self._button
            if not self._endpoints:
                if self._require_endpoint:
                    return LEVEL_CUT, "no e-stop endpoint is registered"
                return LEVEL_NONE, ""
            worst, why = LEVEL_NONE, ""
            for ep in self._endpoints.values():
                level = ep.level if now - ep.last_valid_s <= ep.timeout_s else LEVEL_CUT
                if level != LEVEL_NONE and (worst == LEVEL_NONE or level < worst):
                    worst = level
                    timed_out = now - ep.last_valid_s > ep.timeout_s
                    why = f"e-stop endpoint {ep.proto.name!r} " + ("timed out" if timed_out else
                                                                  f"asserts {estop_pb2.EstopStopLevel.Name(level)}")
            return worst, why

    def _endpoint_status(self, ep: _Endpoint, now: float) -> Any:
        status = estop_pb2.EstopEndpointWithStatus(endpoint=ep.proto)
        status.stop_level = ep.level if now - ep.last_valid_s <= ep.timeout_s else LEVEL_CUT
        status.time_since_valid_response.CopyFrom(_duration(max(0.0, now - ep.last_valid_s)))
        return status

    # ---- RPC handlers (each returns the response message without its header) ------------------------------

    def get_config(self) -> Any:
        """``GetEstopConfig``."""
        with self._lock:
            return estop_pb2.GetEstopConfigResponse(active_config=self._config)

    def set_config(self, request: Any) -> Any:
        """``SetEstopConfig`` (only with motors off)."""
        resp = estop_pb2.SetEstopConfigResponse(request=request)
        with self._lock:
            if request.target_config_id != self._config.unique_id:
                resp.status = resp.STATUS_INVALID_ID
            elif self._motors_on:
                resp.status = resp.STATUS_MOTORS_ON
            else:
                self._config_count += 1
                config = estop_pb2.EstopConfig(unique_id=f"config-{self._config_count}")
                for ep in request.config.endpoints:
                    new = config.endpoints.add()
                    new.CopyFrom(ep)
                    new.unique_id = ep.unique_id or secrets.token_hex(6)
                self._config = config
                self._endpoints.clear()
                resp.status = resp.STATUS_SUCCESS
            resp.active_config.CopyFrom(self._config)
        return resp

    def register(self, request: Any) -> Any:
        """``RegisterEstopEndpoint``: a new occupant for a configured endpoint slot."""
        resp = estop_pb2.RegisterEstopEndpointResponse(request=request)
        with self._lock:
            slot = next((ep for ep in self._config.endpoints
                         if (request.target_endpoint.unique_id and ep.unique_id == request.target_endpoint.unique_id)
                         or (not request.target_endpoint.unique_id and ep.role == request.target_endpoint.role)),
                        None)
            new = request.new_endpoint
            if request.target_config_id != self._config.unique_id:
                resp.status = resp.STATUS_CONFIG_MISMATCH
            elif slot is None:
                resp.status = resp.STATUS_ENDPOINT_MISMATCH
            elif not new.name or _seconds(new.timeout) <= 0.0 or new.role != slot.role:
                resp.status = resp.STATUS_INVALID_ENDPOINT
            else:
                for uid in [u for u, ep in self._endpoints.items() if ep.proto.role == slot.role]:
                    del self._endpoints[uid]  # the slot gets a new occupant
                proto = estop_pb2.EstopEndpoint()
                proto.CopyFrom(new)
                proto.unique_id = secrets.token_hex(6)
                slot.CopyFrom(proto)
                self._endpoints[proto.unique_id] = _Endpoint(proto, _seconds(proto.timeout))
                resp.new_endpoint.CopyFrom(proto)
                resp.status = resp.STATUS_SUCCESS
                log.info("e-stop endpoint %r registered (timeout %.2f s)", proto.name, _seconds(proto.timeout))
        return resp

    def deregister(self, request: Any) -> Any:
        """``DeregisterEstopEndpoint`` (only with motors off)."""
        resp = estop_pb2.DeregisterEstopEndpointResponse(request=request)
        with self._lock:
            uid = request.target_endpoint.unique_id
            if request.target_config_id != self._config.unique_id:
                resp.status = resp.STATUS_CONFIG_MISMATCH
            elif uid not in self._endpoints:
                resp.status = resp.STATUS_ENDPOINT_MISMATCH
            elif self._motors_on:
                resp.status = resp.STATUS_MOTORS_ON
            else:
                del self._endpoints[uid]
                resp.status = resp.STATUS_SUCCESS
        return resp

    def check_in(self, request: Any) -> Any:
        """``EstopCheckIn``: apply the stop level when the challenge response is right."""
        resp = estop_pb2.EstopCheckInResponse(request=request)
        with self._lock:
            ep = self._endpoints.get(request.endpoint.unique_id)
            if ep is None:
                resp.status = resp.STATUS_ENDPOINT_UNKNOWN
                return resp
            expected = None if ep.challenge is None else ctypes.c_ulonglong(~ep.challenge).value
            if expected is not None and request.challenge == ep.challenge and request.response == expected:
                if ep.level == LEVEL_NONE and request.stop_level != LEVEL_NONE:
                    log.warning("e-stop endpoint %r asserts %s", ep.proto.name,
                                estop_pb2.EstopStopLevel.Name(request.stop_level))
                ep.level = int(request.stop_level)
                ep.last_valid_s = time.monotonic()
                resp.status = resp.STATUS_OK
            else:
                resp.status = resp.STATUS_INCORRECT_CHALLENGE_RESPONSE
            ep.challenge = secrets.randbits(64)
            resp.challenge = ep.challenge
        return resp

    def system_status(self) -> Any:
        """``GetEstopSystemStatus``."""
        level, why = self.level()
        now = time.monotonic()
        resp = estop_pb2.GetEstopSystemStatusResponse()
        resp.status.stop_level = level
        resp.status.stop_level_details = why
        with self._lock:
            for ep in self._endpoints.values():
                resp.status.endpoints.append(self._endpoint_status(ep, now))
        return resp


def _duration(seconds: float) -> Any:
    from google.protobuf import duration_pb2

    d = duration_pb2.Duration()
    d.FromNanoseconds(int(seconds * 1e9))
    return d


__all__ = ["LEVEL_CUT", "LEVEL_NONE", "LEVEL_SETTLE_THEN_CUT", "ROLE", "EstopAuthority"]
