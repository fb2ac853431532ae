"""Dependency aliases for the routers: ``LabDep`` (the lab) and ``OperatorDep`` (the lease).

Mutating calls take ``OperatorDep``: it reads ``Authorization: Bearer <token>`` and checks it
against the operator lease, answering 401 (no token), 403 (not the current lease) otherwise.
Watching and e-stop need neither.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.requests import HTTPConnection

from .lab import Lab

__all__ = ["LabDep", "LecturerDep", "OperatorDep", "TokenDep", "get_lab", "bearer_token"]

_bearer = HTTPBearer(
    auto_error=False,
    scheme_name="OperatorLease",
    description="The token from POST /api/lease (or the lecturer token where noted).",
)


def get_lab(conn: HTTPConnection) -> Lab:
    """The lab the app's lifespan built."""
    return conn.app.state.lab


def bearer_token(
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> str | None:
    """The bearer token of the request, if any."""
    return credentials.credentials if credentials is not None else None


def require_operator(
    request: Request,
    lab: Annotated[Lab, Depends(get_lab)],
    token: Annotated[str | None, Depends(bearer_token)],
) -> str:
    """The lease holder's name; raises LeaseError (401/403) otherwise."""
    return lab.lease.require(token)


def require_lecturer(
    lab: Annotated[Lab, Depends(get_lab)],
    token: Annotated[str | None, Depends(bearer_token)],
) -> str:
    """The lecturer token; raises LeaseError (401/403) otherwise. As a dependency it is checked
    before the body is validated, so a caller without the token learns that first."""
    lab.lease.queue.require_lecturer(token)
    assert token is not None  # require_lecturer refused None
    return token


LabDep = Annotated[Lab, Depends(get_lab)]
TokenDep = Annotated[str | None, Depends(bearer_token)]
OperatorDep = Annotated[str, Depends(require_operator)]
LecturerDep = Annotated[str, Depends(require_lecturer)]
