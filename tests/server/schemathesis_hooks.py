"""Schemathesis hooks (loaded through ``SCHEMATHESIS_HOOKS``) that keep each case cheap.

Only valid-looking values are changed, so the negative cases reach the server as generated:
- POST /api/simulate: a duration_s in (0.05, 5] s becomes 0.05 s of virtual time (the wall time
  of a simulation grows with it; bad values, above the server's 5 s bound, are kept);
- POST /api/run: a body without ``home`` gets ``home: false`` (homing blocks for seconds).
"""

from __future__ import annotations

from typing import Any

import schemathesis

SIMULATE_MAX_S = 0.05


@schemathesis.hook
def before_call(ctx: schemathesis.HookContext, case: schemathesis.Case, **kwargs: Any) -> None:
    body = case.body
    if not isinstance(body, dict) or case.method.upper() != "POST":
        return
    if case.path == "/api/simulate":
        d = body.get("duration_s")
        if isinstance(d, float | int) and not isinstance(d, bool) and SIMULATE_MAX_S < d <= 5:
            body["duration_s"] = SIMULATE_MAX_S
    elif case.path == "/api/run":
        body.setdefault("home", False)
