"""emulator.api.Emulator: bus-free, fast on an in-process virtual bus, lockstep and realtime threads."""

from __future__ import annotations

import itertools
import threading
import time

import can
import pytest

from emulator.api import Emulator
from firmware_model.types import DeviceState, FaultCode

from .helpers import PositionLaw

_chan = itertools.count()


def channel():
    return f"ieha-api-{next(_chan)}-{time.monotonic_ns()}"


def test_bus_free_fast_closed_loop_inject_and_force():
    ctl = PositionLaw()
    with Emulator(bus=None, mode="fast", seed=4) as emu:
        for k in range(400):
            if k == 100:
                ctl.target[1] += 2e-3
            for m in emu.step(1, [ctl.command(1)]):
                ctl.observe(m)
        assert emu.tick == 400
        st = emu.state(1)
        assert abs(st["Y"] - ctl.target[1]) < 3e-4 and st["state"] == DeviceState.ENABLED
        emu.set_external_force(1, 150.0)
        for m in emu.step(5, [ctl.command(1)]):
            ctl.observe(m)
        assert emu.state(1)["f_ext"] == 150.0
        emu.inject("sensor_bias", node=1, sensor="position", value=5e-3, duration_ticks=3)
        fb = [ctl.observe(m) for m in emu.step(1, [ctl.command(1)])]
        y = [d.signals["Position"] for d in fb if d is not None]
        assert y and abs(y[0] - emu.state(1)["Y"]) > 4e-3
        assert emu.counters["faults.sensor_bias.active_ticks"] == 1


def test_run_until_stops_at_the_exact_tick():
    with Emulator(bus=None, mode="lockstep") as emu:
        # no commands at all: the device boots (BOOT -> DISABLED) and stays there
        hit = emu.run_until(lambda e: e.state(1)["state"] == DeviceState.DISABLED, timeout_ticks=500)
        assert hit and emu.state(1)["state"] == DeviceState.DISABLED
        boot_ticks = emu.tick
        assert 1 < boot_ticks < 500
        assert not emu.run_until(lambda e: e.state(1)["state"] == DeviceState.FAULT, timeout_ticks=20)
        assert emu.tick == boot_ticks + 20


def test_fast_mode_on_a_virtual_bus_with_an_in_process_controller():
    ch = channel()
    with Emulator(interface="virtual", channel=ch, mode="fast", nodes=[1, 2], seed=1) as emu:
        bus = can.Bus(interface="virtual", channel=ch)
        ctl = PositionLaw(nodes=(1, 2))
        try:
            for k in range(500):
                if k == 100:
                    ctl.target[1] += 2e-3
                    ctl.target[2] -= 2e-3
                emu.step(1)
                while (m := bus.recv(0)) is not None:
                    ctl.observe(m)
                for n in (1, 2):
                    bus.send(ctl.command(n))
        finally:
            bus.shutdown()
        for n in (1, 2):
            assert abs(ctl.position[n] - ctl.target[n]) < 3e-4
        assert emu.counters["rx.command"] >= 990


def test_lockstep_on_a_virtual_bus_driven_from_another_thread():
    ch = channel()
    with Emulator(interface="virtual", channel=ch, mode="lockstep") as emu:
        bus = can.Bus(interface="virtual", channel=ch)
        ctl = PositionLaw()
        stop = threading.Event()

        def controller():
            while not stop.is_set():
                bus.send(ctl.command(1))
                bus.send(ctl.sync_frame())
                end = time.monotonic() + 2
                while time.monotonic() < end and not stop.is_set():
                    m = bus.recv(0.05)
                    if m is not None and ctl.observe(m) is not None:
                        break

        t = threading.Thread(target=controller, daemon=True)
        t.start()
        try:
            emu.step(100, timeout=60)
            assert emu.tick >= 100
            assert emu.run_until(
                lambda e: e.state(1)["state"] == DeviceState.ENABLED, timeout_ticks=300, timeout=60
            )
            emu.inject("heartbeat_stop", node=1)
            m = emu.metrics()
            assert m["mode"] == "lockstep" and m["buses"][0]["rx"]["sync"] >= 100
        finally:
            stop.set()
            t.join(5)
            bus.shutdown()


def test_realtime_thread_and_clean_stop_on_exception():
    ch = channel()
    emu = Emulator(interface="virtual", channel=ch, mode="realtime")
    with pytest.raises(RuntimeError, match="test failure"), emu:
        bus = can.Bus(interface="virtual", channel=ch)
        try:
            m = bus.recv(30)
            assert m is not None and m.arbitration_id in (0x181, 0x281, 0x701)
        finally:
            bus.shutdown()
        raise RuntimeError("test failure")
    assert emu._thread is None  # joined
    s = emu.metrics()
    assert s["ticks"] > 0 and s["mode"] == "realtime"
    with pytest.raises(RuntimeError, match="step"):
        emu.step(1)


def test_watchdog_trip_visible_in_state():
    ctl = PositionLaw()
    with Emulator(bus=None, mode="fast") as emu:
        emu.run_until(lambda e: e.state(1)["state"] == DeviceState.DISABLED, timeout_ticks=500)
        for _ in range(20):
            emu.step(1, [ctl.command(1)])
        assert emu.state(1)["state"] == DeviceState.ENABLED
        emu.step(40)  # the controller went quiet
        assert emu.state(1)["fault"] == FaultCode.COMMAND_TIMEOUT


def test_realtime_in_a_subprocess():
    from .conftest import unique_udp

    group, port = unique_udp()
    bus = can.Bus(interface="udp_multicast", channel=group, port=port, fd=False)
    try:
        with Emulator(
            interface="udp_multicast", channel=group, bus_kwargs={"port": port}, mode="realtime", process=True
        ) as emu:
            m = None
            end = time.monotonic() + 60
            while time.monotonic() < end and (m is None or m.arbitration_id != 0x181):
                m = bus.recv(0.5)
            assert m is not None and m.arbitration_id == 0x181
            with pytest.raises(RuntimeError, match="process=True"):
                emu.state(1)
        s = emu.metrics()
    finally:
        bus.shutdown()
    assert s["ticks"] > 0 and s["exit_code"] == 0 and s["stop_latency_ms"] < 100
