"""The recording room: which loop rows belong to the run being recorded, and how it ends.

Owns the protocol around :class:`~server.recorder.RunRecorder`:

- ``begin`` checks the run's limits (``run_max_s``, the data budget, free disk) and opens the
  run's files *before* the loop is asked to start, so a refusal leaves the rig IDLE
  (507 ``insufficient_storage`` when the disk refuses, 422 naming ``duration_s`` for limits);
- ``step`` appends the run's new rows (the pump calls it) and closes the run at its first
  non-RUNNING row (the loop marks a run's end that way, whichever runner holds it);
- ``close`` closes it otherwise (superseded, shutdown, loop died, write failure), with the
  transitions, faults and timing of the run and ``faulted`` when it did not end cleanly.

May import: server.recorder, server.status, server.errors, controlcore (analysis, experiment,
safety).
"""

from __future__ import annotations

import logging
import math
import os
import threading
from typing import Any

import numpy as np

from controlcore.analysis import run_metrics
from controlcore.experiment import RunResult
from controlcore.safety import Mode

from .errors import LabError
from .recorder import ROW_BYTES_MAX, RecordingFailed, RunRecorder
from .status import Status

__all__ = ["Recording"]


def recorded_metrics(
    fields: list[str], rows: np.ndarray, reference: dict[str, Any]
) -> dict[str, Any]:
    """The metrics of a recorded run: ``controlcore.analysis.run_metrics``, as for any run."""
    return run_metrics(RunResult.from_rows(fields, rows, reference=reference, metrics=False))


#: The reason the loop gives when a run's duration elapsed.
RUN_COMPLETE = "run complete"

log = logging.getLogger("flexlab.recording")


class Recording:
    """The active run's bookkeeping between the loop's ring and the recorder."""

    def __init__(
        self,
        recorder: RunRecorder,
        status: Status,
        *,
        mode_col: int,
        rate_hz: float,
        run_max_s: float,
        data_max_bytes: int | None,
    ) -> None:
        self.recorder = recorder
        self.status = status
        self._mode_col = mode_col
        self.rate_hz = rate_hz
        self.run_max_s = run_max_s
        self.data_max_bytes = data_max_bytes
        self.lock = threading.RLock()  # run start/finish, recorder, backend swaps
        self.last_error: str | None = None

    # --- start ---------------------------------------------------------------------------
    def check_limits(self, duration_s: float | None) -> float:
        """The duration the run will have [s]; refuses what the settings do not allow."""
        if duration_s is not None and duration_s > self.run_max_s:
            raise LabError(
                422,
                "invalid",
                f"duration_s must be <= {self.run_max_s:g} s on this server (FLEXLAB_RUN_MAX_S)",
                "duration_s",
            )
        duration = self.run_max_s if duration_s is None else float(duration_s)
        need = int(math.ceil(duration * self.rate_hz + 2)) * ROW_BYTES_MAX
        if self.data_max_bytes is not None:
            used = self.recorder.used_bytes()
            if used + need > self.data_max_bytes:
                raise LabError(
                    422,
                    "over_budget",
                    f"a {duration:g} s run may take {need / 1e6:.1f} MB; the data directory "
                    f"holds {used / 1e6:.1f} MB of its {self.data_max_bytes / 1e6:.1f} MB "
                    "budget (FLEXLAB_DATA_MAX_BYTES): delete runs or shorten the run",
                    "duration_s",
                    need_bytes=need,
                    used_bytes=used,
                )
        try:
            free = self.recorder.free_bytes()
        except OSError:
            free = None
        if free is not None and free < need:
            raise LabError(
                507,
                "insufficient_storage",
                f"the disk has {free / 1e6:.1f} MB free; a {duration:g} s run may take "
                f"{need / 1e6:.1f} MB",
                "duration_s",
            )
        return duration

    def preflight(self, duration_s: float | None) -> None:
        """Refuse, before the arm moves (a homing first), a run that cannot be recorded: the
        limits, free space, and a data directory that takes no new file (read-only)."""
        self.check_limits(duration_s)
        path = self.recorder.data_dir
        if not os.access(path, os.W_OK):
            raise LabError(
                507,
                "insufficient_storage",
                f"the data directory {path} is read-only: the run cannot be recorded; "
                "the rig stays idle",
                None,
            )

    def begin(self, meta: dict[str, Any]) -> int:
        """Open the run's files (lock held by the caller); 507 if the disk refuses."""
        self.flush_previous()
        try:
            run_id = self.recorder.open(meta)
        except OSError as exc:
            raise LabError(
                507,
                "insufficient_storage",
                f"the run cannot be recorded: {exc.strerror or exc}; the rig stays idle",
                None,
            ) from exc
        self.last_error = None
        return run_id

    # --- rows ----------------------------------------------------------------------------
    def step(self, ring: Any, final_seq: int) -> None:
        """Append the run's rows up to (not including) ``final_seq``; close it at its end."""
        rec = self.recorder
        cursor = rec.active_next_seq
        if cursor is None or final_seq <= cursor:
            return
        rows, nxt = ring.read_since(cursor, max_rows=final_seq - cursor)
        if rows.shape[0] == 0:
            return
        first = nxt - rows.shape[0]
        stopped = np.flatnonzero(rows[:, self._mode_col] != float(Mode.RUNNING))
        if stopped.size:
            rows = rows[: stopped[0] + 1]
        try:
            rec.append(rows, first)
        except RecordingFailed as exc:
            self.last_error = str(exc)
            self._stop_loop()
            self.close(None, str(exc), faulted=True)
            return
        if stopped.size:
            self.close(first + int(stopped[0]))

    def _stop_loop(self) -> None:
        """A run that cannot be recorded is stopped (safe torque), not left running blind."""
        try:
            self.status.loop.stop()
        except Exception as exc:  # noqa: BLE001 - a loop not running has stopped anyway
            log.warning("stopping the run after a recording failure: %s", exc)
        self.status.changed()

    # --- end -----------------------------------------------------------------------------
    def close(
        self, end_seq: int | None, forced_reason: str | None = None, *, faulted: bool = False
    ) -> None:
        """Close the active run with what the loop says about how it ended."""
        if self.recorder.active_id is None:
            return
        status = self.status.get(fresh=True)
        meta = self.recorder.get(self.recorder.active_id)
        t0 = meta.get("t0_s")
        t0 = t0 if t0 is not None else math.inf
        transitions = [tr for tr in status["transitions"] if tr["t"] >= t0 - 1e-9]
        ended = [tr for tr in transitions if tr["from"] == "RUNNING"]
        reason = forced_reason or (ended[0]["reason"] if ended else status["reason"])
        ended_in = ended[0]["to"] if ended else status["mode"]
        # A loop killed to enforce an E-STOP is dead in mode ESTOP: an e-stop, not a crash.
        killed_for_estop = not status["alive"] and status["mode"] == "ESTOP"
        if killed_for_estop:
            end_state = "estopped"
        elif faulted or not status["alive"] or ended_in == "FAULT":
            end_state = "faulted"
        elif ended_in == "ESTOP":
            end_state = "estopped"
        elif end_seq is not None and reason == RUN_COMPLETE:
            end_state = "complete"
        else:
            end_state = "stopped"
        faults = [tr for tr in transitions if tr["to"] in ("FAULT", "ESTOP")]
        if not status["alive"]:  # the loop died: no transition was ever published
            faults.append(
                {"t": None, "from": "RUNNING", "to": status["mode"], "reason": reason}
            )
        self.recorder.finish(
            {
                "end_seq": end_seq,
                "end_reason": reason,
                "mode_after": status["mode"],
                "transitions": transitions,
                "faults": faults,
                "loop_timing": status["timing"],
                "backend_error": status["backend_error"],
            },
            end_state=end_state,
            metrics=recorded_metrics,
        )

    def flush_previous(self) -> None:
        """Before a new run: write the previous run's last rows and close it."""
        if self.recorder.active_id is None:
            return
        self.close(None, "superseded by a new run")
