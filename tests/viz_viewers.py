"""The scripted 3D-view viewers: the shared ones in ``devkit.viewers`` (the benchmarks use
them too). Kept so that tests import them by their old name."""

from devkit.viewers import CAMERA_HELLO, VISER_PROTOCOL, Viewer, decode_viser_frame, relay_server

__all__ = ["CAMERA_HELLO", "VISER_PROTOCOL", "Viewer", "decode_viser_frame", "relay_server"]
