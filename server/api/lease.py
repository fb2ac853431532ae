"""The operator lease: ``POST/GET/DELETE /api/lease``, ``POST /api/lease/heartbeat``, and the
lecturer's ``POST /api/lease/preempt`` and ``POST /api/lease/release``.

The lease is the class queue's slot (``server.lease``): on a free rig nobody waits for,
``POST /api/lease`` hands it out at once; otherwise 409 points at ``/api/queue``.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from pydantic import Field

from ..deps import LabDep, TokenDep
from ..schemas import ERROR_RESPONSES, LeaseInfo, LeaseOut, LeaseRequest
from .queue import TabDep

router = APIRouter(prefix="/api", tags=["lease"], responses=ERROR_RESPONSES)


class LeaseAsk(LeaseRequest):
    """Ask for the operator lease (with the class code, where the lab sets one)."""

    code: str | None = Field(None, max_length=128, description="The class code, if required.")


class LeaseReleased(LeaseInfo):
    """The lease is free again; ``released``: who lost it (None if nobody held it)."""

    released: str | None = None


@router.post("/lease", response_model=LeaseOut)
def acquire_lease(
    lab: LabDep, request: LeaseAsk, token: TokenDep, tab: TabDep = None
) -> dict[str, Any]:
    """Take the operator lease (409 naming the holder and the queue if someone has it); renew
    it with ``POST /api/lease/heartbeat`` within ``ttl_s`` [s] or it expires."""
    new_token, lease = lab.lease.acquire(request.name, token, request.code, tab)
    return {
        "token": new_token,
        "holder": lease.holder,
        "ttl_s": lab.lease.ttl_s,
        "expires_in_s": lease.expires_in_s,
    }


@router.get("/lease", response_model=LeaseInfo)
def read_lease(lab: LabDep) -> dict[str, Any]:
    """Who holds the lease and for how long yet [s]."""
    lease = lab.lease.current()
    if lease is None:
        return {"held": False, "ttl_s": lab.lease.ttl_s}
    return {
        "held": True,
        "holder": lease.holder,
        "expires_in_s": lease.expires_in_s,
        "ttl_s": lab.lease.ttl_s,
    }


@router.post("/lease/heartbeat", response_model=LeaseInfo)
def renew_lease(lab: LabDep, token: TokenDep) -> dict[str, Any]:
    """Keep the lease (bearer token of the holder)."""
    lease = lab.lease.heartbeat(token)
    return {
        "held": True,
        "holder": lease.holder,
        "expires_in_s": lease.expires_in_s,
        "ttl_s": lab.lease.ttl_s,
    }


@router.delete("/lease", response_model=LeaseReleased)
def release_lease(lab: LabDep, token: TokenDep) -> dict[str, Any]:
    """Give the lease back (holder's token) or revoke it (the lecturer token; the student may
    not rejoin for ``rejoin_block_s``). The rig is stopped and homed before the next slot."""
    released = lab.lease.release(token)
    return _after(lab, released or None)


def _after(lab: Any, released: str | None) -> dict[str, Any]:
    lease = lab.lease.current()
    return {
        "held": lease is not None,
        "holder": lease.holder if lease else None,
        "expires_in_s": lease.expires_in_s if lease else None,
        "ttl_s": lab.lease.ttl_s,
        "released": released,
    }


@router.post("/lease/preempt", response_model=LeaseReleased)
def preempt_lease(lab: LabDep, token: TokenDep) -> dict[str, Any]:
    """Lecturer: take the rig now. The student's run is stopped; they keep the head of the
    queue. ``released``: the student who lost the rig."""
    return _after(lab, lab.lease.queue.preempt(token))


@router.post("/lease/release", response_model=LeaseReleased)
def hand_back_lease(lab: LabDep, token: TokenDep) -> dict[str, Any]:
    """Lecturer: hand the rig back to the queue (stop, home, handover, then the next)."""
    lab.lease.queue.lecturer_release(token)
    return _after(lab, "lecturer")
