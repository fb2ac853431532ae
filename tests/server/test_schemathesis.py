"""Property-based requests generated from the server's own OpenAPI schema: no 5xx, ever.

Every operation gets a few generated requests (valid and invalid ones) sent with the operator
token, so the mutating operations are exercised past the lease check too. Bounded: a handful of
examples per operation, no shrinking deadline, to stay within a few seconds.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import httpx
import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from schemathesis.checks import not_a_server_error, response_schema_conformance
from server_harness import LECTURER_TOKEN, LiveServer


@pytest.fixture(scope="module")
def api_schema(live: LiveServer) -> schemathesis.BaseSchema:
    return schemathesis.openapi.from_url(live.url + "/openapi.json")


@pytest.fixture(scope="module")
def token(live: LiveServer) -> Iterator[str]:
    lecturer = {"Authorization": f"Bearer {LECTURER_TOKEN}"}
    httpx.delete(live.url + "/api/lease", headers=lecturer)
    r = httpx.post(live.url + "/api/lease", json={"name": "schemathesis"})
    value = r.json()["token"]
    yield value
    auth = {"Authorization": f"Bearer {value}"}
    httpx.post(live.url + "/api/stop", headers=auth)
    httpx.post(live.url + "/api/reset", headers=auth)
    httpx.delete(live.url + "/api/lease", headers=lecturer)


def test_no_server_errors(
    api_schema: schemathesis.BaseSchema, live: LiveServer, token: str
) -> None:
    """Every operation, generated inputs (positive and negative): status < 500, and responses
    that match their declared schema."""
    headers = {"Authorization": f"Bearer {token}"}
    seen = []
    session = requests.Session()
    for result in api_schema.get_all_operations():
        operation = result.ok()
        if operation.method.upper() == "DELETE" and operation.path == "/api/lease":
            continue  # would drop the token the other cases use (see test_lease_restart)
        if operation.method.upper() == "GET" and operation.path == "/api/queue":
            continue  # a long poll: a generated wait_s holds the case for up to 30 s
        seen.append(operation.label)

        @given(case=operation.as_strategy())
        @settings(
            max_examples=3,
            deadline=None,
            phases=[Phase.explicit, Phase.generate],
            suppress_health_check=list(HealthCheck),
            database=None,
        )
        def check(case: schemathesis.Case) -> None:
            response = case.call(base_url=live.url, session=session, headers=headers, timeout=30)
            assert response.status_code < 500, (
                f"{case.method} {case.formatted_path}: {response.text[:500]}"
            )
            case.validate_response(
                response, checks=[not_a_server_error, response_schema_conformance]
            )

        httpx.post(live.url + "/api/lease/heartbeat", headers=headers)
        t0 = time.perf_counter()
        check()
        print(f"{operation.label}: {time.perf_counter() - t0:.2f} s")
    assert len(seen) >= 15
