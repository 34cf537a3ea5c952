"""The simulated Spot's lease authority for the ``body`` resource.

Rules as the real robot applies them: ``AcquireLease`` fails while another client holds a live lease,
``TakeLease`` always succeeds and makes every older lease stale, a lease whose holder stops retaining it for
``stale_after_s`` is free again, and a command is accepted only with the active lease or a sub-lease of it.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from typing import Any

from bosdyn.api import lease_pb2
from bosdyn.client.lease import Lease

log = logging.getLogger(__name__)

RESOURCE = "body"


class LeaseAuthority:
    """Issues and checks leases (thread-safe).

    Args:
        stale_after_s: A lease not retained or used for this long no longer blocks ``AcquireLease``.
    """

    def __init__(self, stale_after_s: float = 5.0) -> None:
        self._lock = threading.Lock()
        self._epoch = secrets.token_hex(8)
        self._sequence = 0
        self._active: Lease | None = None
        self._owner = lease_pb2.LeaseOwner()
        self._last_use_s = 0.0
        self._returned = True
        self._stale_after_s = stale_after_s

    def _stale(self) -> bool:
        return self._returned or time.monotonic() - self._last_use_s > self._stale_after_s

    def _issue(self, owner: Any) -> Any:
        self._sequence += 1
        proto = lease_pb2.Lease(resource=RESOURCE, epoch=self._epoch, sequence=[self._sequence])
        self._active = Lease(proto)
        self._owner = lease_pb2.LeaseOwner()
        self._owner.CopyFrom(owner)
        self._returned = False
        self._last_use_s = time.monotonic()
        return proto

    def acquire(self, resource: str, owner: Any) -> Any:
        """Handle ``AcquireLease``; returns the response fields as an ``AcquireLeaseResponse``."""
        resp = lease_pb2.AcquireLeaseResponse()
        with self._lock:
            if resource != RESOURCE:
                resp.status = resp.STATUS_INVALID_RESOURCE
            elif not self._stale():
                resp.status = resp.STATUS_RESOURCE_ALREADY_CLAIMED
                resp.lease_owner.CopyFrom(self._owner)
            else:
                resp.lease.CopyFrom(self._issue(owner))
                resp.lease_owner.CopyFrom(self._owner)
                resp.status = resp.STATUS_OK
                log.info("lease %s acquired by %s", list(resp.lease.sequence), owner.client_name)
        return resp

    def take(self, resource: str, owner: Any) -> Any:
        """Handle ``TakeLease`` (succeeds even when another client holds the lease)."""
        resp = lease_pb2.TakeLeaseResponse()
        with self._lock:
            if resource != RESOURCE:
                resp.status = resp.STATUS_INVALID_RESOURCE
            else:
                previous = self._owner.client_name if not self._stale() else None
                resp.lease.CopyFrom(self._issue(owner))
                resp.lease_owner.CopyFrom(self._owner)
                resp.status = resp.STATUS_OK
                log.warning("lease %s taken by %s%s", list(resp.lease.sequence), owner.client_name,
                            f" from {previous}" if previous else "")
        return resp

    def return_lease(self, lease: Any) -> Any:
        """Handle ``ReturnLease``."""
        resp = lease_pb2.ReturnLeaseResponse()
        with self._lock:
            if lease.resource != RESOURCE:
                resp.status = resp.STATUS_INVALID_RESOURCE
            elif self._active is None or self._returned or not Lease.is_valid_proto(lease) or \
                    Lease(lease).compare(self._active) not in (Lease.CompareResult.SAME,
                                                               Lease.CompareResult.SUB_LEASE):
                resp.status = resp.STATUS_NOT_ACTIVE_LEASE
            else:
                self._returned = True
                resp.status = resp.STATUS_OK
                log.info("lease returned by %s", self._owner.client_name)
        return resp

    def check(self, lease: Any) -> Any:
        """Check a lease that accompanies a command (and count it as use); returns a ``LeaseUseResult``."""
        result = lease_pb2.LeaseUseResult()
        result.attempted_lease.CopyFrom(lease)
        with self._lock:
            if self._active is not None:
                result.latest_known_lease.CopyFrom(self._active.lease_proto)
                result.owner.CopyFrom(self._owner)
            if not Lease.is_valid_proto(lease):
                result.status = result.STATUS_INVALID_LEASE
                return result
            if lease.resource != RESOURCE:
                result.status = result.STATUS_UNMANAGED
                return result
            if self._active is None or self._returned:
                result.status = result.STATUS_REVOKED if self._active is not None else result.STATUS_INVALID_LEASE
                return result
            cmp = Lease(lease).compare(self._active)
            if cmp == Lease.CompareResult.DIFFERENT_EPOCHS:
                result.status = result.STATUS_WRONG_EPOCH
            elif cmp in (Lease.CompareResult.SAME, Lease.CompareResult.SUB_LEASE, Lease.CompareResult.NEWER):
                result.status = result.STATUS_OK
                self._last_use_s = time.monotonic()
            else:
                result.status = result.STATUS_OLDER
        return result

    def list_leases(self) -> Any:
        """Handle ``ListLeases``."""
        resp = lease_pb2.ListLeasesResponse()
        with self._lock:
            entry = resp.resources.add(resource=RESOURCE)
            if self._active is not None and not self._returned:
                entry.lease.CopyFrom(self._active.lease_proto)
                entry.lease_owner.CopyFrom(self._owner)
                entry.is_stale = self._stale()
        return resp

    @property
    def holder(self) -> str | None:
        """Client name of the live lease holder, or None when the lease is free."""
        with self._lock:
            return None if self._stale() else str(self._owner.client_name)


__all__ = ["RESOURCE", "LeaseAuthority"]
