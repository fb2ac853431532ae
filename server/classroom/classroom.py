"""``Classroom``: the class queue wired to a running lab — its database, its slot timer, the
rig's stop and home at each slot's end, the run hook, and change notices for long polls.

Built after ``Lab.start()`` in the app's lifespan (``server.main.create_app``), closed before
``Lab.close()``.
"""

from __future__ import annotations

import asyncio
import logging
import os
from pathlib import Path
from typing import Any

from controlcore.loop_commands import LoopCommandError

from ..db import default_url
from ..errors import LabError
from .persist import BackgroundStore
from .queue import Action, ClassQueue, QueueError
from .ratelimit import RateLimit
from .settings import ClassSettings
from .timer import SlotTimer

__all__ = ["Classroom"]

log = logging.getLogger("flexlab.classroom")


class Classroom:
    """The queue of ``lab.lease.queue`` made persistent and timed."""

    def __init__(self, lab: Any, settings: ClassSettings | None = None) -> None:
        self.lab = lab
        self.settings = settings if settings is not None else ClassSettings()
        self.queue: ClassQueue = lab.lease.queue
        self.queue.config = self.settings.queue_config(lab.lease.ttl_s)
        data_dir = getattr(getattr(lab, "settings", None), "data_dir", self.settings.data_dir)
        self.data_dir = Path(data_dir)
        self.url = self.settings.database_url or default_url(data_dir)
        # Never fails and never waits: a database that refuses leaves the queue in memory
        # (degraded, said in health and the queue) until it answers again.
        self.store = BackgroundStore(self.url, self.settings.rig_id, start=False)
        self.queue.attach_store(self.store)
        self.store.on_restored = self.queue.restore
        self.store.start()
        self.joins = RateLimit(self.settings.join_rate_per_s, self.settings.join_burst)
        self.timer = SlotTimer(self.queue, self.act)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._event: asyncio.Event | None = None
        self._hook_runs()

    # --- lifecycle -----------------------------------------------------------------------
    def start(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Start the slot timer; change notices go to ``loop`` (default: the running one)."""
        self._loop = loop or asyncio.get_running_loop()
        self._event = asyncio.Event()
        self.queue.listeners.append(self._on_change)
        self.timer.start()

    def close(self) -> None:
        self.timer.close()
        try:
            self.queue.listeners.remove(self._on_change)
        except ValueError:
            pass
        self.store.close()

    def check_join_rate(self, address: str) -> None:
        """429 with the wait when ``address`` joins faster than the settings allow."""
        wait = self.joins.take(address)
        if wait > 0:
            raise QueueError(
                429,
                "too_many_requests",
                f"too many joins from {address}: try again in {wait:.1f} s",
                None,
                retry_after_s=wait,
            )

    def storage(self) -> dict[str, Any]:
        """The lab database's and the data directory's state for ``GET /api/health`` (never
        waits on the database; two system calls on the directory)."""
        out = self.store.status()
        out["runs_ok"], out["runs_error"] = data_dir_state(self.data_dir)
        out["ok"] = out["ok"] and out["runs_ok"]
        return out

    # --- the rig -------------------------------------------------------------------------
    def act(self, action: Action) -> None:
        """Make the rig safe for the next person: stop a run, then home it (where the lab can).

        The handover gap runs meanwhile; an e-stop stays available to everyone throughout.
        """
        lab = self.lab
        try:
            if lab.mode() == "RUNNING":
                lab.stop()
        except Exception:  # noqa: BLE001 - the run may have ended by itself meanwhile
            log.exception("stopping the run at the end of a slot failed")
        home = getattr(lab, "home", None)
        homed = False
        if action.home and callable(home):
            try:
                home()
                homed = True
            except (LabError, LoopCommandError) as exc:  # e-stopped, faulted, loop down
                # a refusal, not a bug: the rig stays stopped and latched for the next person
                log.warning("slot ended (%s): the rig was not homed: %s", action.reason, exc)
            except Exception:  # noqa: BLE001 - a rig that cannot home stays stopped
                log.exception("homing the rig at the end of a slot failed")
        log.info("slot ended (%s): rig stopped%s", action.reason, " and homed" if homed else "")
        try:
            state = lab.status.get(fresh=True)
            mode, reason = state["mode"], state["reason"]
        except Exception:  # noqa: BLE001 - a lab without a status (tests): say nothing more
            mode, reason = None, None
        # What the next student (and the console) is told: never "homed" for a rig in FAULT.
        self.queue.rig_after_slot = {
            "reason": action.reason,
            "homed": homed and mode not in ("FAULT", "ESTOP"),
            "mode": mode,
            "mode_reason": reason,
        }

    def on_run_started(self, run_id: int, operator: str | None) -> None:
        """File a run under the slot in progress (the lab calls this as a run starts)."""
        self.queue.note_run(run_id, operator)

    def _hook_runs(self) -> None:
        listeners = getattr(self.lab, "run_listeners", None)
        if isinstance(listeners, list):
            listeners.append(self.on_run_started)
            return
        # Until the lab calls run listeners itself: wrap this lab's run (instance only).
        original = self.lab.run

        def run(duration_s: float | None, operator: str | None = None) -> dict[str, Any]:
            out = original(duration_s, operator)
            if out.get("run_id") is not None:
                self.on_run_started(int(out["run_id"]), operator)
            return out

        self.lab.run = run

    # --- change notices ------------------------------------------------------------------
    def _on_change(self) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._fire)

    def _fire(self) -> None:
        event, self._event = self._event, asyncio.Event()
        if event is not None:
            event.set()

    async def wait_change(self, since: int, timeout_s: float) -> None:
        """Return once the queue's version differs from ``since``, or after ``timeout_s``."""
        event = self._event
        if event is None or self.queue.version != since or timeout_s <= 0:
            return
        try:
            await asyncio.wait_for(event.wait(), timeout_s)
        except TimeoutError:
            pass


#: [B] a data directory with less free space than this takes no run (it would be cut at once).
MIN_FREE_BYTES = 1 << 20


def data_dir_state(path: Path) -> tuple[bool, str | None]:
    """(may a run be recorded in ``path``, why not)."""
    try:
        if not os.access(path, os.W_OK):
            return False, f"the data directory {path} is read-only"
        st = os.statvfs(path)
    except OSError as exc:
        return False, f"the data directory {path}: {exc.strerror or exc}"
    free = st.f_bavail * st.f_frsize
    if free < MIN_FREE_BYTES:
        return False, f"the data directory {path} is full ({free} B free)"
    return True, None
