"""Tests of the bus-load arithmetic: frame lengths, the schedule's load, refusal and max rate."""

from __future__ import annotations

import math

import pytest

from dad_hil.config import load_config
from dad_hil.wire.busload import (
    BusLoadError,
    classical_frame_bits,
    fd_frame_bits,
    fd_payload_length,
    frame_time_s,
    max_rate_hz,
    schedule_load,
    schedule_load_from_config,
)
from dad_hil.wire.protocol import MessageKind


def test_classical_base_frame_lengths_follow_the_worst_case_formula() -> None:
    for n in range(9):
        assert classical_frame_bits(n) == 8 * n + 44 + (34 + 8 * n - 1) // 4 + 3
        assert classical_frame_bits(n, worst_case=False) == 8 * n + 47
    assert classical_frame_bits(8) == 135
    assert classical_frame_bits(0) == 55
    assert classical_frame_bits(8, worst_case=False) == 111
    assert classical_frame_bits(0, worst_case=False) == 47


def test_classical_extended_frame_lengths() -> None:
    assert classical_frame_bits(8, extended=True) == 160
    assert classical_frame_bits(0, extended=True) == 80
    assert classical_frame_bits(8, extended=True, worst_case=False) == 131
    for n in range(9):
        assert classical_frame_bits(n, extended=True) - classical_frame_bits(n) >= 20


def test_classical_payload_is_limited() -> None:
    for bad in (-1, 9, 64):
        with pytest.raises(ValueError, match=r"0\.\.8"):
            classical_frame_bits(bad)


def test_fd_model() -> None:
    assert [fd_payload_length(n) for n in (0, 3, 8, 9, 13, 17, 33, 64)] == [0, 3, 8, 12, 16, 20, 48, 64]
    with pytest.raises(ValueError):
        fd_payload_length(65)
    slow, fast = fd_frame_bits(8)
    # Arbitration 17 + tail 13 + 4 stuff bits at nominal rate; ESI, DLC, 64 data, stuff count 4,
    # CRC17 and 6 fixed stuff bits + the remaining dynamic stuff bits at the data rate.
    assert slow == 17 + 13 + 4
    assert fast == 5 + 64 + 4 + 17 + 6 + ((17 + 5 + 64 - 1) // 4 - 4)
    # CRC21 and 7 fixed stuff bits above 16 bytes.
    assert fd_frame_bits(20, worst_case=False)[1] == 5 + 160 + 4 + 21 + 7
    assert fd_frame_bits(8, extended=True)[0] > slow
    t_fd = frame_time_s(8, 1e6, fd=True, data_bitrate=5e6)
    t_classical = frame_time_s(8, 1e6)
    assert t_classical == pytest.approx(135e-6)
    assert 45e-6 < t_fd < 60e-6  # docs/design.md §2: "~50 µs"
    assert frame_time_s(8, 1e6, fd=True, data_bitrate=5e6, worst_case=False) < t_fd
    # Without a bit-rate switch FD is longer than classical (more overhead bits).
    assert frame_time_s(8, 1e6, fd=True) > t_classical


def test_default_schedule_at_1_mbit_fits_and_at_500_kbit_is_refused() -> None:
    s = schedule_load(0.001, 1_000_000)
    # 1 SYNC (1 B) + 2 SETPOINT (3 B) + 2 FEEDBACK (8 B) per ms, 2 STATUS (4 B) per 100 ms.
    assert s.frames_per_cycle == 5
    assert s.worst_bits_per_s == pytest.approx((65 + 2 * 85 + 2 * 135) * 1000 + 20 * 95)
    assert s.nominal_bits_per_s == pytest.approx((55 + 2 * 71 + 2 * 111) * 1000 + 20 * 79)
    assert 0.50 <= s.worst_load <= 0.51
    assert s.nominal_load < s.worst_load
    s.check(0.7)
    slow = schedule_load(0.001, 500_000)
    assert slow.worst_load > 1.0
    with pytest.raises(BusLoadError) as err:
        slow.check(0.7)
    msg = str(err.value)
    assert "\n" not in msg
    for part in ("1000 Hz", "507 kbit/s", "101.4 %", "500 kbit/s", "70 %", "≤ 689 Hz"):
        assert part in msg, (part, msg)
    assert isinstance(err.value, ValueError)


def test_max_rate_is_the_edge_of_the_limit() -> None:
    for bitrate in (125_000, 250_000, 500_000, 1_000_000):
        f = max_rate_hz(bitrate, 0.7)
        assert schedule_load(1 / f, bitrate).worst_load == pytest.approx(0.7)
        schedule_load(1 / math.floor(f), bitrate).check(0.7)
        with pytest.raises(BusLoadError):
            schedule_load(1 / (math.floor(f) + 1), bitrate).check(0.7)
    assert max_rate_hz(500_000, 0.7) == pytest.approx(689.3, abs=0.1)


def test_heartbeats_alone_can_exhaust_a_tiny_bus() -> None:
    s = schedule_load(1.0, 1000, heartbeat_s=0.1)  # 20 heartbeats/s of 95 bits on 1 kbit/s
    assert s.heartbeat_load > 1.0
    assert s.max_rate_hz(0.7) == 0.0
    with pytest.raises(BusLoadError, match=r"raise the bitrate$"):
        s.check(0.7)


def test_fd_schedule_is_lighter_with_bit_rate_switch() -> None:
    classical = schedule_load(0.001, 1_000_000)
    fd = schedule_load(0.001, 1_000_000, fd=True, data_bitrate=5_000_000)
    assert fd.worst_load < 0.6 * classical.worst_load
    assert fd.worst_bits_per_s == pytest.approx(fd.worst_load * 1_000_000)
    assert max_rate_hz(1_000_000, 0.7, fd=True, data_bitrate=5_000_000) > max_rate_hz(1_000_000, 0.7)
    assert "FD" in fd.describe()


def test_load_scales_with_rate_and_drives() -> None:
    a = schedule_load(0.001, 1_000_000, n_drives=2)
    b = schedule_load(0.0005, 1_000_000, n_drives=2)
    assert b.worst_load - b.heartbeat_load == pytest.approx(2 * (a.worst_load - a.heartbeat_load))
    c = schedule_load(0.001, 1_000_000, n_drives=3)
    assert c.frames_per_cycle == 7 and c.worst_load > a.worst_load
    custom = schedule_load(
        0.001,
        1_000_000,
        dlcs={MessageKind.SYNC: 0, MessageKind.SETPOINT: 8, MessageKind.FEEDBACK: 8, MessageKind.STATUS: 1},
    )
    assert custom.worst_bits_per_s == pytest.approx((55 + 4 * 135) * 1000 + 20 * 65)


def test_config_schedule_matches_the_explicit_call() -> None:
    cfg = load_config()
    s = schedule_load_from_config(cfg)
    ref = schedule_load(
        cfg.control.period_s,
        cfg.bus.bitrate,
        n_drives=len(cfg.drives),
        heartbeat_s=cfg.firmware.heartbeat_s,
        fd=cfg.bus.fd,
        data_bitrate=cfg.bus.data_bitrate,
    )
    assert s == ref
    s.check(cfg.bus.max_load)


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError):
        schedule_load(0.0, 1_000_000)
    with pytest.raises(ValueError):
        schedule_load(0.001, 0)
    with pytest.raises(ValueError):
        schedule_load(0.001, 1_000_000, heartbeat_s=0)
    with pytest.raises(ValueError):
        schedule_load(0.001, 1_000_000).check(1.5)
    with pytest.raises(ValueError):
        max_rate_hz(1_000_000, 0.0)
