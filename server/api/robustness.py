"""``GET /api/controller/robustness``: the live controller's margins over a family of rigs.

``controlcore.robustness.family_margins`` with the live controller and gains, designed on
the live design model, closed on every plant of the default family (payload, damping,
stiffness, hub inertia, delay, encoder). A scan takes a few seconds: it runs in a worker
thread (FastAPI runs this sync handler off the event loop), one at a time per key, and its
result is kept per (controller, gains, design model, rate, truth modes).
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from typing import Any

from fastapi import APIRouter

from controlcore.controllers.choice import ControllerChoice
from controlcore.robustness import family_margins

from ..deps import LabDep
from ..errors import LabError
from ..recorder import json_safe
from ..schemas import ERROR_RESPONSES

router = APIRouter(prefix="/api", tags=["controller"], responses=ERROR_RESPONSES)

_CACHE_SIZE = 16
_cache: OrderedDict[str, dict[str, Any]] = OrderedDict()
_lock = threading.Lock()  # one scan at a time: the machine's cores serve the loop first


@router.get("/controller/robustness")
def read_robustness(lab: LabDep) -> dict[str, Any]:
    """The live controller designed on the nominal (design) model, scanned over the family
    of true rigs: worst spectral radius, delay margin and gain margin, and where they occur
    (``controlcore.robustness``)."""
    lab.status.require_alive()
    ctrl = lab.status.get()["controller"]
    design = lab.loop.model
    truth = lab.rig.plant_model()
    n_modes = truth.n_modes if truth is not None else 5
    key = json.dumps(
        [ctrl.get("name"), ctrl.get("gains"), design.params.to_dict(), design.n_modes,
         lab.rate_hz, n_modes],
        sort_keys=True,
        default=str,
    )  # fmt: skip
    with _lock:
        found = _cache.get(key)
        if found is None:
            try:
                choice = ControllerChoice(name=ctrl["name"], gains=ctrl.get("gains") or {})
                found = json_safe(
                    family_margins(
                        choice,
                        nominal=design.params,
                        rate_hz=lab.rate_hz,
                        n_modes=n_modes,
                        design_modes=design.n_modes,
                    ).to_dict()
                )
            except Exception as exc:  # a law without a linear form, a failed design
                raise LabError(
                    409, "conflict", f"no robustness scan for {ctrl.get('name')}: {exc}"
                ) from exc
            _cache[key] = found
            while len(_cache) > _CACHE_SIZE:
                _cache.popitem(last=False)
        _cache.move_to_end(key)
    return found
