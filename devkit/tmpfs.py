"""A small tmpfs mounted for one test (root only): a disk that fills, or can be made read-only."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

__all__ = ["mounted_tmpfs"]


@contextmanager
def mounted_tmpfs(mnt: Path, size: str, *, skip_if_refused: bool = True) -> Iterator[Path]:
    """Mount a tmpfs of ``size`` (e.g. ``"4m"``) at ``mnt`` (created), lazily unmounted after.

    Skips the calling test when not root; a refused mount skips it too, or fails it with
    ``skip_if_refused=False``.
    """
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mnt.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
        check=False,
    )
    if r.returncode != 0:
        if not skip_if_refused:
            pytest.fail(f"mount -t tmpfs failed: {r.stderr.strip()}")
        pytest.skip(f"mount -t tmpfs is not permitted here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)
