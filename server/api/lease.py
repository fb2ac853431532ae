"""The operator lease: ``POST/GET/DELETE /api/lease`` and ``POST /api/lease/heartbeat``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from ..deps import LabDep, TokenDep
from ..schemas import ERROR_RESPONSES, LeaseInfo, LeaseOut, LeaseRequest

router = APIRouter(prefix="/api", tags=["lease"], responses=ERROR_RESPONSES)


@router.post("/lease", response_model=LeaseOut)
def acquire_lease(lab: LabDep, request: LeaseRequest, token: TokenDep) -> dict[str, Any]:
    """Take the operator lease (409 naming the holder if someone has it); renew it with
    ``POST /api/lease/heartbeat`` within ``ttl_s`` [s] or it expires."""
    new_token, lease = lab.lease.acquire(request.name, token)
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


@router.delete("/lease", response_model=LeaseInfo)
def release_lease(lab: LabDep, token: TokenDep) -> dict[str, Any]:
    """Give the lease back (holder's token) or revoke it (the lecturer token)."""
    holder = lab.lease.release(token)
    return {"held": False, "holder": holder or None, "ttl_s": lab.lease.ttl_s}
