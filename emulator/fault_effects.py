"""What each fault type does to a tick, as objects the Engine applies through one interface.

``emulator.faults`` parses and validates scenarios into :class:`~emulator.faults.Fault` windows (type,
nodes, ticks, parameters); this module turns each into a :class:`FaultEffect` that knows how it changes
the tick: device-side effects write the plant's and sensors' fault modifiers (and add external forces)
before the devices step, transmit-side effects change each encoded frame (drop, copy, delay, corrupt,
jitter). The Engine only asks an effect whether it is active and applies it, in scenario order, so a new
fault type is one class here (and its parameters in ``emulator.faults``), not another branch in the loop.

Every random draw comes from the Engine's fault generator in a fixed order (frames in transmit order, the
active effects in scenario order, jitter last), so a faulty run replays exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import can

from .faults import DEVICE_FAULTS, Fault


@dataclass(slots=True)
class TxFrame:
    """One encoded frame on its way out, as the transmit effects see and change it."""

    function: str
    node: int
    off: int  # send offset after the start of the tick [ns]
    msg: can.Message
    keep: bool = True
    copies: int = 0
    corrupted_counter: bool = False


class FaultEffect:
    """A fault window and its effect. ``device``: applied to the devices before they step (per hosted node
    it applies to, :meth:`apply_device`); else to each transmitted frame (:meth:`apply_frame`), in a first
    pass (loss, copies, delay, corruption) or, with ``late``, after it (timing jitter)."""

    device = False
    late = False

    def __init__(self, fault: Fault) -> None:
        self.fault = fault
        self.type = fault.type
        self.p = fault.params

    def active(self, tick: int) -> bool:
        return self.fault.active(tick)

    def applies(self, node: int) -> bool:
        return self.fault.applies(node)

    def apply_device(self, eng: Any, k: int, node: int, i: int, tin: dict[int, Any]) -> None:
        """Change device ``i`` (node ``node``) for tick ``k``; its modifiers were reset before."""

    def apply_frame(self, eng: Any, k: int, fr: TxFrame) -> None:
        """Change one outgoing frame of an applicable node."""


# ---------------------------------------------------------------------------------------- device side
class ExternalForce(FaultEffect):
    device = True

    def apply_device(self, eng, k, node, i, tin):
        tin[node].f_ext = (tin[node].f_ext or 0.0) + self.fault.force(k, eng.rate)


class Leakage(FaultEffect):
    device = True

    def apply_device(self, eng, k, node, i, tin):
        eng.device.plant.leak_factor[i] *= self.p["factor"]


class SupplyLoss(FaultEffect):
    device = True

    def apply_device(self, eng, k, node, i, tin):
        plant = eng.device.plant
        plant.supply_factor[i] = min(plant.supply_factor[i], self.p["factor"])


class StuckSpool(FaultEffect):
    device = True

    def apply_device(self, eng, k, node, i, tin):
        eng.device.plant.spool_stuck[i] = True


class SensorBias(FaultEffect):
    device = True

    def apply_device(self, eng, k, node, i, tin):
        eng.device.sensors.bias[self.p["sensor"]][i] += self.p["value"]


class SensorNoise(FaultEffect):
    device = True

    def apply_device(self, eng, k, node, i, tin):
        noise = eng.device.sensors.noise[self.p["sensor"]]
        noise[i] = max(noise[i], self.p["std"])


class SensorStuck(FaultEffect):
    device = True

    def apply_device(self, eng, k, node, i, tin):
        eng.device.sensors.stuck[self.p["sensor"]][i] = True


# --------------------------------------------------------------------------------------- transmit side
class HeartbeatStop(FaultEffect):
    def apply_frame(self, eng, k, fr):
        if fr.function == "Heartbeat":
            fr.keep = False
            eng.counters["faults.heartbeat_stop.suppressed"] += 1


class _FeedbackEffect(FaultEffect):
    """Acts on Feedback frames only, each with probability ``probability`` (one draw per Feedback)."""

    def apply_frame(self, eng, k, fr):
        if fr.function == "Feedback" and eng.rng.random() < self.p["probability"]:
            self.hit(eng, fr)

    def hit(self, eng: Any, fr: TxFrame) -> None:
        raise NotImplementedError


class DropFeedback(_FeedbackEffect):
    def hit(self, eng, fr):
        fr.keep = False
        eng.counters["faults.drop_feedback.dropped"] += 1


class DuplicateFeedback(_FeedbackEffect):
    def hit(self, eng, fr):
        fr.copies += self.p["copies"]
        eng.counters["faults.duplicate_feedback.duplicated"] += self.p["copies"]


class DelayFeedback(_FeedbackEffect):
    def hit(self, eng, fr):
        if self.p["delay_ticks"] is not None:
            fr.off += self.p["delay_ticks"] * eng.period_ns
        else:
            fr.off += round(self.p["delay_us"] * 1000)
        eng.counters["faults.delay_feedback.delayed"] += 1


class CorruptCrc(_FeedbackEffect):
    def hit(self, eng, fr):
        data = bytearray(fr.msg.data)
        data[0] ^= int(eng.rng.integers(1, 256))
        fr.msg = _copy(fr.msg, data)
        eng.counters["faults.corrupt_crc.corrupted"] += 1


class CorruptCounter(_FeedbackEffect):
    """A frozen alive counter: repeat the last one that went on the wire, with a CRC right for it."""

    def hit(self, eng, fr):
        msg = fr.msg
        data = bytearray(msg.data)
        last = eng._wire_counter.get(msg.arbitration_id, (data[1] - 1) & 0x0F)
        data[1] = (data[1] & 0xF0) | last
        data[0] = eng.codec.crc.frame_crc(msg.arbitration_id, bytes(data))
        fr.msg = _copy(msg, data)
        fr.corrupted_counter = True
        eng.counters["faults.corrupt_counter.corrupted"] += 1


class TxJitter(FaultEffect):
    late = True

    def apply_frame(self, eng, k, fr):
        fns = self.p["functions"]
        if fns is not None and fr.function not in fns:
            return
        p = self.p
        d = p["distribution"]
        rng = eng.rng
        if d == "uniform":
            us = rng.uniform(p["low_us"], p["high_us"])
        elif d == "normal":
            us = rng.normal(p["mean_us"], p["std_us"])
        else:
            us = rng.exponential(p["mean_us"]) if p["mean_us"] > 0 else 0.0
        fr.off += max(0, round(us * 1000))
        eng.counters["faults.tx_jitter.jittered"] += 1


def _copy(msg: can.Message, data: bytes | bytearray) -> can.Message:
    return can.Message(
        arbitration_id=msg.arbitration_id,
        data=bytes(data),
        is_extended_id=False,
        is_fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch,
    )


EFFECTS: dict[str, type[FaultEffect]] = {
    "external_force": ExternalForce,
    "leakage": Leakage,
    "supply_loss": SupplyLoss,
    "stuck_spool": StuckSpool,
    "sensor_bias": SensorBias,
    "sensor_noise": SensorNoise,
    "sensor_stuck": SensorStuck,
    "heartbeat_stop": HeartbeatStop,
    "drop_feedback": DropFeedback,
    "duplicate_feedback": DuplicateFeedback,
    "delay_feedback": DelayFeedback,
    "corrupt_crc": CorruptCrc,
    "corrupt_counter": CorruptCounter,
    "tx_jitter": TxJitter,
}
assert all(EFFECTS[t].device == (t in DEVICE_FAULTS) for t in EFFECTS)


def effect(fault: Fault) -> FaultEffect:
    """The effect of a validated fault window (KeyError for a type no effect implements)."""
    return EFFECTS[fault.type](fault)
