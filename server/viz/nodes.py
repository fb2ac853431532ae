"""The nodes of the 3D view: the static rig (ground, motor, hub, clamp, angle ring, ghost) and the
beam, gauge and trail nodes that are made the same way for the shared scene and for a viewer's
own copies (``scene`` is ``server.scene`` or ``client.scene``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import viser

from .geometry import BEAM_HEIGHT, BeamGeometry

__all__ = ["RigNodes", "add_rig", "add_beam", "add_gauges", "add_trail", "ghost_vertices"]

_BEAM_COLOR = (40, 100, 215)
_GHOST_COLOR = (255, 140, 0)


@dataclass
class RigNodes:
    """Handles of the shared nodes a frame or a model change moves."""

    hub: Any  # frame turned by θ
    clamp: Any  # box at the clamp, moved when the hub radius changes
    ghost: Any  # frame turned by the reference
    ghost_mesh: Any
    beam: Any
    gauges: Any
    trail: Any


def ghost_vertices(geo: BeamGeometry) -> npt.NDArray[np.float64]:
    # Drawn 4× thicker than the beam so that it stays visible from above.
    return geo.straight(width_scale=0.98, thickness_scale=4.0)


def add_rig(
    server: viser.ViserServer,
    geo: BeamGeometry,
    camera: tuple[tuple[float, ...], tuple[float, ...]],
) -> RigNodes:
    """The whole shared scene; ``camera`` is the initial (position, look_at)."""
    s = server
    s.gui.configure_theme(show_share_button=False, show_logo=False, control_width="medium")
    s.scene.set_up_direction("+z")
    # No shadows and no image-based lighting: both cost a lot on machines without a GPU
    # (software WebGL spent ~20 s compiling and prefiltering the environment map at load)
    # and show nothing about the beam. A hemisphere light keeps the shading readable.
    s.scene.configure_default_lights(cast_shadow=False)
    s.scene.configure_environment_map(hdri=None)
    s.scene.add_light_hemisphere(
        "/sky", sky_color=(255, 255, 255), ground_color=(90, 90, 100), intensity=1.2
    )
    s.initial_camera.position, s.initial_camera.look_at = camera
    s.scene.add_grid("/ground", width=3.0, height=3.0, cell_size=0.1, section_size=0.5, plane="xy")
    # Motor body under the hub, the hub, and a clamp block that turns with the hub.
    s.scene.add_cylinder(
        "/motor", radius=0.05, height=0.09, color=(60, 60, 66), position=(0.0, 0.0, 0.045)
    )
    hub = s.scene.add_frame("/hub", show_axes=False)
    s.scene.add_cylinder(
        "/hub/disc", radius=0.035, height=0.05, color=(150, 150, 160), position=(0, 0, 0.115)
    )
    clamp = s.scene.add_box(
        "/hub/clamp",
        dimensions=(0.06, 0.02, 0.045),
        color=(90, 90, 100),
        position=(geo.hub_radius + 0.03, 0.0, BEAM_HEIGHT),
    )
    _add_protractor(s.scene, geo)
    ghost = s.scene.add_frame("/ghost", show_axes=False)
    ghost_mesh = s.scene.add_mesh_simple(
        "/ghost/beam",
        ghost_vertices(geo),
        geo.faces,
        color=_GHOST_COLOR,
        opacity=0.35,
        flat_shading=True,
        side="double",
        cast_shadow=False,
        receive_shadow=False,
    )
    return RigNodes(
        hub,
        clamp,
        ghost,
        ghost_mesh,
        add_beam(s.scene, geo),
        add_gauges(s.scene, geo),
        add_trail(s.scene),
    )


def add_beam(scene: Any, geo: BeamGeometry) -> Any:
    return scene.add_mesh_simple(
        "/beam",
        geo.straight(),
        geo.faces,
        color=_BEAM_COLOR,
        flat_shading=True,
        side="double",
        cast_shadow=False,
        receive_shadow=False,
    )


def add_gauges(scene: Any, geo: BeamGeometry) -> Any:
    n_g = geo.n_gauges
    return scene.add_point_cloud(
        "/gauges",
        points=np.zeros((n_g, 3), dtype=np.float32),
        colors=np.full((n_g, 3), 235, dtype=np.uint8),
        point_size=0.035,
        point_shape="circle",
        precision="float32",
        point_shading="flat",
    )


def add_trail(scene: Any, visible: bool = True) -> Any:
    return scene.add_line_segments(
        "/trail",
        points=np.zeros((1, 2, 3)),
        colors=(255, 255, 255),
        thickness=3.0,
        thickness_units="screen",
        visible=visible,
    )


def _add_protractor(scene: Any, geo: BeamGeometry) -> None:
    """A ring of angle ticks on the ground: every 15°, long ticks and labels every 90°."""
    radius = geo.arm + 0.12
    segs = []
    for k in range(24):
        a = math.radians(15 * k)
        inner = radius - (0.08 if k % 6 == 0 else 0.035)
        segs.append(
            [
                [inner * math.cos(a), inner * math.sin(a), 0.002],
                [radius * math.cos(a), radius * math.sin(a), 0.002],
            ]
        )
    ring = np.linspace(0, 2 * math.pi, 97)
    for a0, a1 in zip(ring[:-1], ring[1:], strict=True):
        segs.append(
            [
                [radius * math.cos(a0), radius * math.sin(a0), 0.002],
                [radius * math.cos(a1), radius * math.sin(a1), 0.002],
            ]
        )
    scene.add_line_segments(
        "/protractor", points=np.array(segs), colors=(110, 110, 120), thickness=0.006
    )
    for deg in (0, 90, 180, 270):
        a = math.radians(deg)
        scene.add_label(
            f"/protractor/label_{deg}",
            f"{deg if deg <= 180 else deg - 360}°",
            position=((radius + 0.1) * math.cos(a), (radius + 0.1) * math.sin(a), 0.01),
            font_screen_scale=1.2,
        )
