from __future__ import annotations

import pytest

from host_tools import track, trajectories


def _cfg(nodes=(1,), spec="step:0.002", duration=0.5, **kw):
    return track.TrackConfig(
        nodes=list(nodes),
        trajectories={n: trajectories.parse(spec) for n in nodes},
        duration=duration,
        connect_timeout=kw.pop("connect_timeout", 1.0),
        **kw,
    )


def test_sync_tracks_two_nodes_and_is_deterministic(fake_device, ctl_bus):
    dev = fake_device(nodes=(1, 2), lockstep=True)
    r1 = track.run(ctl_bus, _cfg((1, 2), "sine:0.001:2", duration=0.6, sync=True), "virtual")
    ticks1 = dev.tick
    assert r1["ok"] and r1["mode"] == "sync" and r1["ticks"] == 600
    assert r1["missed_feedback"] == 0 and r1["e2e_rejections"]["total"] == 0
    assert dev.rejections == 0  # every command's counter and CRC passed the device's E2E check
    assert r1["per_node"]["1"]["final_state"] == "DISABLED"
    assert r1["rms_error_m"] < 0.1e-3  # sine of 1 mm amplitude tracked within 0.1 mm rms
    # a second run from the same device state: the same closed loop, tick for tick
    dev.y = dict.fromkeys(dev.nodes, 0.05)
    dev.e = dict.fromkeys(dev.nodes, 0.0)
    r2 = track.run(ctl_bus, _cfg((1, 2), "sine:0.001:2", duration=0.6, sync=True), "virtual")
    assert dev.tick > ticks1
    for key in ("rms_error_m", "max_error_m", "final_error_m"):
        assert r2[key] == r1[key]


def test_step_converges(fake_device, ctl_bus):
    fake_device(lockstep=True)
    r = track.run(ctl_bus, _cfg(spec="step:0.002", duration=0.8, sync=True), "virtual")
    assert r["max_error_m"] == pytest.approx(0.002, abs=2e-6)  # the step itself
    assert r["final_error_m"] < 20e-6
    assert r["per_node"]["1"]["saturated_fraction"] > 0  # 2 mm asks more than E_max gives at first


def test_free_running(fake_device, ctl_bus):
    fake_device(lockstep=False)
    r = track.run(ctl_bus, _cfg(spec="ramp:0.002", duration=0.5), "virtual")
    # on a loaded machine the loop may skip late slots (counted); every slot is either run or skipped
    assert r["mode"] == "free-running" and r["ticks"] + r["loop"]["skipped_ticks"] == 500
    # a 1 mm ramp: standing still would be 0.58 mm RMS; stalls of a loaded machine cost accuracy here
    # (the deterministic accuracy checks are the --sync tests)
    assert r["rms_error_m"] < 0.25e-3
    assert "wake_lateness_s" in r["loop"]


# A dropped feedback is only known by its timeout; a loaded machine can stall this process (controller and
# fake device) for tens of ms, so the timeout is well above such a stall (each real drop costs it once).
DROP_TIMEOUT = 0.3


def test_missed_feedback_is_counted(fake_device, ctl_bus):
    fake_device(lockstep=True, drop_every=50)
    r = track.run(ctl_bus, _cfg(duration=0.5, sync=True, feedback_timeout=DROP_TIMEOUT), "virtual")
    assert r["missed_feedback"] == pytest.approx(10, abs=1)


def test_sync_recovers_when_the_device_misses_a_sync(fake_device, ctl_bus):
    # a SYNC lost in the middle of the run: the device's tick count lags ours from then on; the controller
    # must re-anchor on the next feedback instead of timing out on every later tick
    fake_device(lockstep=True, ignore_syncs=(200,))
    r = track.run(ctl_bus, _cfg(duration=0.5, sync=True, feedback_timeout=DROP_TIMEOUT), "virtual")
    assert r["ok"] and 1 <= r["missed_feedback"] <= 3


def test_missed_feedback_free_running(fake_device, ctl_bus):
    dev = fake_device(lockstep=False, drop_every=10)
    r = track.run(ctl_bus, _cfg(duration=0.5), "virtual")
    received = r["per_node"]["1"]["feedback_frames"]
    # every 10th tick is dropped (one per 9 received, however long the run took in wall time), plus the
    # slots the device itself skipped when the shared machine made it late
    assert received / 9 - 2 <= r["missed_feedback"] <= received / 9 + dev.skipped + 2


def test_fault_is_reset_with_a_rising_edge(fake_device, ctl_bus):
    dev = fake_device(lockstep=True, start_fault=1)
    r = track.run(ctl_bus, _cfg(duration=0.2, sync=True), "virtual")
    assert r["ok"] and dev.fault[1] == 0


def test_sticky_fault_names_the_code(fake_device, ctl_bus):
    fake_device(lockstep=True, start_fault=8, fault_sticky=True)
    with pytest.raises(
        track.TrackError, match=r"node 1 on virtual stays in FAULT.*SUPPLY_PRESSURE_LOSS \(8\)"
    ):
        track.run(ctl_bus, _cfg(duration=0.2, sync=True), "virtual")


def test_no_reset_requested(fake_device, ctl_bus):
    fake_device(lockstep=True, start_fault=1)
    with pytest.raises(track.TrackError, match=r"is in FAULT: COMMAND_TIMEOUT \(1\)"):
        track.run(ctl_bus, _cfg(duration=0.2, sync=True, reset_faults=False), "virtual")


def test_fault_during_the_run(fake_device, ctl_bus):
    fake_device(lockstep=True, fault_at_tick=200)
    with pytest.raises(track.TrackError, match=r"went to FAULT at tick \d+: POSITION_LIMIT \(4\)") as e:
        track.run(ctl_bus, _cfg(duration=1.0, sync=True), "virtual")
    assert e.value.result["fault"]["code"] == 4 and not e.value.result["ok"]


@pytest.mark.parametrize("sync", [True, False])
def test_no_device_names_node_and_bus(ctl_bus, sync):
    with pytest.raises(track.TrackError, match=r"no feedback from nodes 3, 4 on my-bus within 0.3 s"):
        track.run(ctl_bus, _cfg((3, 4), duration=0.1, sync=sync, connect_timeout=0.3), "my-bus")


def test_sync_reads_a_queued_feedback_when_its_own_wait_was_cut_short(fake_device, ctl_bus):
    # a stalled controller wakes after its deadline with the answer already in its socket: not missed
    import time

    fake_device(lockstep=True)
    ctl = track.Controller(ctl_bus, _cfg(sync=True), "virtual")
    ctl.send_sync()
    t_guard = time.monotonic() + 60  # hang guard only
    while ctl_bus.queue.qsize() == 0 and time.monotonic() < t_guard:
        time.sleep(0.001)  # the device answers while we "stall"
    assert ctl.wait_feedback_tick(0.0) == []
