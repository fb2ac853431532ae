"""``GET /api/schema``: the columns of every sample (name, unit, kind, description)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from ..deps import LabDep
from ..schemas import SampleSchemaOut

router = APIRouter(prefix="/api", tags=["state"])


@router.get("/schema", response_model=SampleSchemaOut)
def read_schema(lab: LabDep) -> dict[str, Any]:
    """The live loop's sample schema: the stream's and the CSV's columns in row order, with
    SI units ("1" = dimensionless; strain is m/m) and kinds (true, measured, estimate...)."""
    return lab.schema.to_json()
