"""Where the 3D view finds its inputs in a ring row: indices taken once from the sample schema.

``SceneColumns.from_schema(schema)`` reads the column indices of ``t``, ``hub_angle``,
``reference``, the strain block and the modal block from the schema's ``index`` and slices
(``controlcore.signals.SampleSchema``, or the older ``SampleLayout`` with the same members), so a
row becomes a ``SceneInput`` by indexing alone, with no dict on the way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

__all__ = ["SceneColumns", "SceneInput", "SchemaLike"]

FloatArray = npt.NDArray[np.float64]


class SchemaLike(Protocol):
    """What the scene needs of a sample schema."""

    @property
    def index(self) -> Mapping[str, int]: ...
    @property
    def strain_slice(self) -> slice: ...
    @property
    def modal_slice(self) -> slice: ...


def _finite(value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        return 0.0
    return v if math.isfinite(v) else 0.0


@dataclass(frozen=True)
class SceneColumns:
    """Column indices of the scene's inputs in a row."""

    t: int
    hub_angle: int
    reference: int
    strains: slice
    modal: slice

    @classmethod
    def from_schema(cls, schema: SchemaLike) -> SceneColumns:
        ix = schema.index
        try:
            return cls(
                ix["t"], ix["hub_angle"], ix["reference"], schema.strain_slice, schema.modal_slice
            )
        except KeyError as exc:
            raise ValueError(f"the sample schema has no column {exc.args[0]!r}") from None


@dataclass(frozen=True)
class SceneInput:
    """One sample as the scene draws it: time [s], hub angle and reference [rad], modal
    coordinates [m] and strains [-]. Non-finite values are drawn as 0 (a NaN vertex would
    make every viewer's beam vanish)."""

    t: float = 0.0
    theta: float = 0.0
    reference: float = 0.0
    q: FloatArray = field(default_factory=lambda: np.zeros(0))
    strains: FloatArray = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def from_row(cls, row: npt.ArrayLike, cols: SceneColumns) -> SceneInput:
        r = np.asarray(row, dtype=float)
        q = np.nan_to_num(r[cols.modal], nan=0.0, posinf=0.0, neginf=0.0)
        strains = np.nan_to_num(r[cols.strains], nan=0.0, posinf=0.0, neginf=0.0)
        return cls(
            _finite(r[cols.t]), _finite(r[cols.hub_angle]), _finite(r[cols.reference]), q, strains
        )

    @classmethod
    def from_mapping(cls, sample: Mapping[str, Any], reference: float | None = None) -> SceneInput:
        """From a name → value mapping (``q_0``.., ``strain_0``..), for callers without a row."""

        def block(prefix: str) -> FloatArray:
            vals: list[float] = []
            while f"{prefix}{len(vals)}" in sample:
                vals.append(_finite(sample[f"{prefix}{len(vals)}"]))
            return np.array(vals)

        ref = sample.get("reference", 0.0) if reference is None else reference
        return cls(
            _finite(sample.get("t", 0.0)),
            _finite(sample.get("hub_angle", 0.0)),
            _finite(ref),
            block("q_"),
            block("strain_"),
        )
