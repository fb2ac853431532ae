"""A FlexLink DAQ emulator on a pseudo-terminal: the device protocol with a SimRig behind it.

The emulator opens a pty pair (``os.openpty``), optionally symlinks a stable path to the slave
side (``--link /tmp/flexlink0``) and runs the protocol state machine ``hw.device.DeviceCore``
against a simulated rig. The serial backend opens the slave like any USB serial port, so the
real driver path (pyserial, framing, CRC, watchdog) is exercised without hardware.

Clocks:
- ``realtime``: a thread ticks the device at its rate on the wall clock (select-paced); each
  tick steps the plant one period with the time-weighted average of the torque the device
  applied during that period, samples the sensors, runs the watchdog and streams a SAMPLE.
- ``virtual``: no thread; the caller calls ``tick()`` (and ``poll()``) — deterministic tests.
- ``lockstep``: a thread ticks once per received COMMAND (and once after HELLO): the device
  clock follows the host, which measures the pure link round trip.

Fault switches (methods, CLI flags and control commands on stdin):
``silence on|off`` (stop answering: nothing transmitted, input still obeyed),
``corrupt N`` (flip one bit in every Nth transmitted frame, 0 = off),
``latency S`` (hold every transmitted frame S seconds), ``unplug`` / ``replug`` (close the
pty and remove the link, as a USB cable pull; the board loses power and resets) and
``estop on|off``. ``status`` answers a JSON line with the device's view (output torque,
counters, switches); ``reset`` clears the switches and puts the arm back at rest.

Rooms: ``board`` (DeviceCore + SimRig, no I/O), ``link`` (the pty and the wire's faults),
``clocks`` (what ticks the board), ``emulator`` (``DeviceEmulator``, the three together, the
switches and the status) and ``cli`` (``main(argv)``, the CLI behind ``flexlab emulator``: it
prints the port path on the first stdout line, then one JSON line per control command read from
stdin). A handle that runs the CLI as a child process for tests lives in ``tests/hw``.
"""

from __future__ import annotations

from .board import EMULATOR_RATES_HZ, EmulatedBoard
from .cli import build_parser, handle_command, main, run_emulator
from .clocks import Clock
from .emulator import DeviceEmulator
from .link import PtyLink

__all__ = [
    "EMULATOR_RATES_HZ",
    "Clock",
    "DeviceEmulator",
    "EmulatedBoard",
    "PtyLink",
    "build_parser",
    "handle_command",
    "main",
    "run_emulator",
]
