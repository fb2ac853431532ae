"""The device-side state machine (what the firmware and the emulator run), tick by tick."""

from __future__ import annotations

import math

import pytest

from controlcore.signals import DeviceStatus
from hw.device import DeviceConfig, DeviceCore, InputFlag, elapsed_us
from hw.protocol import (
    Close,
    Command,
    Decoder,
    DeviceCaps,
    Disable,
    Enable,
    FaultCode,
    FaultReport,
    GetStatus,
    Hello,
    Message,
    Sample,
    StatusReport,
    encode,
    parse,
)

G = (1, 2, 3)


class Session:
    """A host talking to a DeviceCore; decodes what the device sends."""

    def __init__(self, rate_hz: int | None = 1000) -> None:
        self.dev = DeviceCore(DeviceConfig())
        self.seq = 0
        self.t_us = 0
        self.rx = Decoder()
        if rate_hz is not None:
            self.send(Hello(rate_hz=rate_hz))

    def send(self, msg: Message, seq: int | None = None) -> list[Message]:
        seq = self.seq if seq is None else seq
        self.seq = seq + 1
        return [parse(f) for f in self.rx.feed(self.dev.receive(encode(msg, seq), self.t_us))]

    def tick(self, inputs: int = 0) -> list[Message]:
        self.t_us += self.dev.period_us
        out = self.dev.tick(self.t_us, 0, G, inputs)
        return [parse(f) for f in self.rx.feed(out)]


def test_hello_answers_capabilities_and_starts_streaming() -> None:
    s = Session(rate_hz=None)
    assert s.tick() == []  # silent before a session
    [caps] = s.send(Hello(rate_hz=500))
    assert isinstance(caps, DeviceCaps) and caps.rate_hz == 500 and caps.watchdog_ms == 50
    [sample] = s.tick()
    assert isinstance(sample, Sample) and sample.gauge_codes == G
    assert s.dev.period_us == 2000


def test_unsupported_rate_keeps_the_current_one() -> None:
    s = Session(rate_hz=500)
    [caps] = s.send(Hello(rate_hz=333))
    assert caps.rate_hz == 500
    [caps] = s.send(Hello(rate_hz=0))
    assert caps.rate_hz == 1000  # the default


@pytest.mark.parametrize("rate_hz", [500, 1000, 2000])
def test_watchdog_trips_after_exactly_50_ms_without_a_command(rate_hz: int) -> None:
    s = Session(rate_hz)
    [ack] = s.send(Enable())
    assert isinstance(ack, StatusReport) and ack.status & DeviceStatus.AMP_ENABLED
    s.send(Command(1.0))
    assert s.dev.output_torque_nm == 1.0  # applied on receipt
    last_cmd = s.t_us
    ticks_ok = 50_000 * rate_hz // 1_000_000  # elapsed == 50 ms exactly does not trip
    for _ in range(ticks_ok):
        [sample] = s.tick()
        assert sample.torque_nm == 1.0 and sample.status & DeviceStatus.AMP_ENABLED
    assert s.t_us - last_cmd == 50_000
    fault, sample = s.tick()
    assert isinstance(fault, FaultReport) and fault.code == FaultCode.WATCHDOG
    assert sample.torque_nm == 0.0 and s.dev.output_torque_nm == 0.0
    assert sample.status & DeviceStatus.WATCHDOG_TRIPPED
    assert sample.status & DeviceStatus.DEVICE_FAULT  # unusable for the host's supervisor
    assert not sample.status & DeviceStatus.AMP_ENABLED
    # Commands are ignored until the host enables again (which clears the latch).
    s.send(Command(2.0))
    assert s.dev.output_torque_nm == 0.0
    [ack] = s.send(Enable())
    assert ack.status == DeviceStatus.AMP_ENABLED and ack.watchdog_trips == 1
    s.send(Command(0.5))
    assert s.dev.output_torque_nm == 0.5


def test_regular_commands_keep_the_watchdog_quiet() -> None:
    s = Session(1000)
    s.send(Enable())
    for k in range(500):
        s.send(Command(0.01 * (k % 7)))
        msgs = s.tick()
        assert len(msgs) == 1 and isinstance(msgs[0], Sample)
    assert s.dev.watchdog_trips == 0


def test_invalid_commands_are_ignored_and_do_not_feed_the_watchdog() -> None:
    s = Session(1000)
    s.send(Enable())
    s.send(Command(7.5))
    assert s.dev.output_torque_nm == 5.0  # clamped to the limit
    s.send(Command(-1e30))
    assert s.dev.output_torque_nm == -5.0
    s.send(Command(0.25))
    for _ in range(30):
        s.tick()
        s.send(Command(math.nan))
        s.send(Command(math.inf))
    assert s.dev.output_torque_nm == 0.25
    for _ in range(25):  # 55 ms after the last valid command
        s.tick()
    assert s.dev.watchdog_trips == 1 and s.dev.output_torque_nm == 0.0


def test_disable_zeroes_now_and_close_stops_streaming() -> None:
    s = Session(1000)
    s.send(Enable())
    s.send(Command(1.0))
    [ack] = s.send(Disable())
    assert s.dev.output_torque_nm == 0.0 and not ack.status & DeviceStatus.AMP_ENABLED
    s.send(Command(1.0))
    assert s.dev.output_torque_nm == 0.0  # disabled: ignored
    [ack] = s.send(Close())
    assert isinstance(ack, StatusReport)
    assert s.tick() == []


def test_estop_latches_and_refuses_enable_while_held() -> None:
    s = Session(1000)
    s.send(Enable())
    s.send(Command(0.5))
    fault, sample = s.tick(InputFlag.ESTOP)
    assert fault.code == FaultCode.ESTOP and sample.torque_nm == 0.0
    assert s.tick(InputFlag.ESTOP)[0].status & DeviceStatus.DEVICE_FAULT  # one FAULT frame
    [ack] = s.send(Enable())
    assert not ack.status & DeviceStatus.AMP_ENABLED and ack.fault_code == FaultCode.ESTOP
    s.tick()  # released
    [ack] = s.send(Enable())
    assert ack.status == DeviceStatus.AMP_ENABLED


def test_encoder_fault_needs_a_new_session() -> None:
    s = Session(1000)
    s.send(Enable())
    fault, sample = s.tick(InputFlag.ENCODER_ERROR)
    assert fault.code == FaultCode.ENCODER and sample.status & DeviceStatus.ENCODER_FAULT
    [ack] = s.send(Enable())
    assert not ack.status & DeviceStatus.AMP_ENABLED
    s.send(Hello(rate_hz=1000))
    [ack] = s.send(Enable())
    assert ack.status == DeviceStatus.AMP_ENABLED


def test_receive_errors_are_counted_and_flagged_once() -> None:
    s = Session(1000)
    bad = bytearray(encode(Enable(), 1))
    bad[-1] ^= 0xFF
    s.dev.receive(bytes(bad), 0)
    [sample] = s.tick()
    assert sample.status & DeviceStatus.COMM_ERROR
    [sample] = s.tick()
    assert not sample.status & DeviceStatus.COMM_ERROR
    s.send(GetStatus(), seq=10)  # frames 1..9 never arrived
    [report] = s.send(GetStatus())
    assert report.rx_crc_errors == 1 and report.rx_lost == 9


def test_elapsed_time_survives_the_clock_wrap() -> None:
    assert elapsed_us(5, 0xFFFFFFFF - 4) == 10
    assert elapsed_us(0xFFFFFFFF - 4, 5) == -10
    assert elapsed_us(50_000, 0) == 50_000
