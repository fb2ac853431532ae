"""The hardware-backend contract; it lives in ``controlcore.backend`` (the loop depends on it)
and is re-exported here so backends keep writing ``from .base import ...``."""

from __future__ import annotations

from controlcore.backend import *  # noqa: F403 - the re-export is this module's only job
from controlcore.backend import __all__  # noqa: F401
