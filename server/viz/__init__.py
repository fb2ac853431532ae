"""The live 3D view of the rig (viser), in rooms with one job each.

- ``geometry``: the beam's shape from modal coordinates, mesh vertices, gauge colours, the tip
  trail (pure numpy).
- ``columns``: where the scene's inputs sit in a ring row, from the sample schema.
- ``controls``: each viewer's own settings and the server-side check of every GUI value.
- ``nodes``: the static rig and the beam, gauge and trail nodes (shared or a viewer's own).
- ``scene``: ``BeamScene``, the viser server, per-viewer GUI and the render thread.
- ``process``: ``SceneProcess``, the same scene in its own process, reading the shared ring.
- ``relay``: the FastAPI routes (``/api/viz``, ``/viser``) and the websocket relay with its cap.
"""

from __future__ import annotations

from .columns import SceneColumns, SceneInput
from .controls import ViewerPrefs
from .geometry import (
    BEAM_HEIGHT,
    DEFAULT_STRAIN_SCALE,
    N_STATIONS,
    TRAIL_SECONDS,
    BeamGeometry,
    beam_faces,
    beam_vertices,
    strain_colors,
)
from .process import RingRef, SceneProcess
from .relay import (
    DEFAULT_MAX_RELAY_CLIENTS,
    RelayLimit,
    SceneView,
    attach_scene,
    model_summary,
    relay_limit_of,
    router,
    scene_of,
)
from .scene import BeamScene, SceneSnapshot

__all__ = [
    "BEAM_HEIGHT",
    "DEFAULT_MAX_RELAY_CLIENTS",
    "DEFAULT_STRAIN_SCALE",
    "N_STATIONS",
    "TRAIL_SECONDS",
    "BeamGeometry",
    "BeamScene",
    "RelayLimit",
    "RingRef",
    "SceneColumns",
    "SceneInput",
    "SceneProcess",
    "SceneSnapshot",
    "SceneView",
    "ViewerPrefs",
    "attach_scene",
    "beam_faces",
    "beam_vertices",
    "model_summary",
    "relay_limit_of",
    "router",
    "scene_of",
    "strain_colors",
]
