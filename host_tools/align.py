"""Which recorded SYNC was which device tick: the alignment ``ieha-ctl verify`` replays against.

A recorder sees SYNCs the device did not (sent before the emulator was up, or lost by a loaded device's
socket) and may lose some the device saw. Replaying every recorded SYNC then shifts every later tick.
The device says which tick each Feedback belongs to (its ``Tick`` signal, 0-based, modulo 2^bits), so
the offset D = (SYNCs recorded before a Feedback) − (its Tick) is known at each Feedback:

* before the first Feedback: D SYNCs the device never saw — dropped, with the robot frames before them
  ("not seen by the device");
* a lasting rise of D by k: the device missed k SYNCs — the first k after the previous Feedback are dropped;
* a lasting fall by k: the device ticked on k SYNCs the trace lacks — k SYNCs are inserted before it;
* a one-off rise by 1 is a Feedback seen after the next SYNC (a race between two senders), not a change.

Each recorded device frame gets the device tick it belongs to (exact for Feedback, ±1 for the others).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import can

from . import protocol

LOOKAHEAD = 4  # Feedbacks that must agree before a change of offset is believed


@dataclass
class Alignment:
    robot: list[can.Message]  # what to replay, one tick per SYNC
    device: dict[int, list[tuple[int, can.Message]]]  # per ID: (device tick, frame), arrival order
    exact_ids: set[int]  # IDs whose tick is exact (Feedback); others ±1
    unseen_at_start: int = 0  # SYNCs before the device's first answer
    robot_before_start: int = 0  # robot frames dropped with them (Commands, ParamRequests, SYNCs)
    unanswered: list[int] = field(default_factory=list)  # trace SYNC numbers the device did not answer
    inserted: list[int] = field(default_factory=list)  # device ticks without a recorded SYNC
    aligned: bool = False  # False: no Feedback with a Tick to align on (every SYNC replayed)


def _wrap(x: int, m: int) -> int:
    """x mod m in [-m/2, m/2)."""
    return (x + m // 2) % m - m // 2


def align(
    frames: list[can.Message], nodes: list[int], fd: bool, start_offset: int | None = None
) -> Alignment:
    """Align ``frames`` (arrival order). ``start_offset``: force D before the first Feedback (the caller's
    second try when the first Feedback may have been seen after the next SYNC)."""
    from dbc.codec import Codec, Decoded

    codec = Codec(fd=fd)
    ref = min(nodes) if nodes else 1
    fb_id = protocol.frame_id("Feedback", ref)
    modulo = codec.tick_modulo()
    device_fns = ("Feedback", "Diagnostics", "Heartbeat", "Emergency", "ParamResponse")
    # pass 1: positions of SYNCs and of the reference node's Feedbacks with their Tick
    syncs: list[int] = []  # frame index of each recorded SYNC
    fbs: list[tuple[int, int, int]] = []  # (frame index, SYNCs before it, Tick)
    for i, m in enumerate(frames):
        if m.is_extended_id:
            continue
        if m.arbitration_id == protocol.SYNC_ID:
            syncs.append(i)
        elif m.arbitration_id == fb_id:
            d = codec.decode_si(m, check_crc=False)
            if isinstance(d, Decoded) and "Tick" in d.signals:
                fbs.append((i, len(syncs), int(d.signals["Tick"]) + 1))  # Tick is 0-based
    drop: set[int] = set()  # frame indices of SYNCs not replayed
    insert_before: dict[int, int] = {}  # frame index -> synthetic SYNCs to put before it
    al = Alignment(robot=[], device={}, exact_ids=set())
    if fbs:
        al.aligned = True
        i0, s0, t0 = fbs[0]
        t_abs = (t0 - 1) % modulo + 1  # a fresh device's first Feedback says Tick 0: its SYNC #1
        d = s0 - t_abs if start_offset is None else start_offset
        if d < 0:  # the recorder started after the device's first ticks
            insert_before[syncs[0] if syncs else i0] = -d
            al.inserted.extend(range(1, -d + 1))
            d = 0
        al.unseen_at_start = d
        drop.update(syncs[:d])
        cut = syncs[d - 1] if d > 0 else -1
        al.robot_before_start = sum(
            1
            for m in frames[: cut + 1]
            if not m.is_extended_id
            and (c := protocol.classify(m.arbitration_id)) is not None
            and c[0] in protocol.HOST_FUNCTIONS
        )
        prev_pos = i0
        for k in range(1, len(fbs)):
            pos, s, t = fbs[k]
            delta = _wrap(t - (s - d), modulo)
            if delta != 0:
                ahead = [_wrap(tt - (ss - d), modulo) for _, ss, tt in fbs[k + 1 : k + 1 + LOOKAHEAD]]
                if len(ahead) == LOOKAHEAD and all(a == delta for a in ahead):
                    if delta < 0:  # the device missed -delta SYNCs since the previous Feedback
                        between = [j for j in syncs if prev_pos < j < pos and j not in drop]
                        for j in between[:-delta]:
                            drop.add(j)
                            al.unanswered.append(syncs.index(j) + 1)
                    else:  # the device ticked on SYNCs the recorder lost
                        insert_before[pos] = insert_before.get(pos, 0) + delta
                        al.inserted.extend(range(s - d + 1, s - d + delta + 1))
                    d -= delta
            prev_pos = pos
    # pass 2: the replay input and the device frames with their ticks
    sync_msg = can.Message(arbitration_id=protocol.SYNC_ID, is_extended_id=False, data=b"\x00\x00")
    start_cut = syncs[al.unseen_at_start - 1] if al.aligned and al.unseen_at_start > 0 else -1
    replayed = 0  # SYNCs replayed so far = the device tick of frames that follow
    for i, m in enumerate(frames):
        for _ in range(insert_before.get(i, 0)):
            al.robot.append(can.Message(timestamp=m.timestamp, **_sync_fields(sync_msg)))
            replayed += 1
        if m.is_extended_id:
            continue
        c = protocol.classify(m.arbitration_id)
        if m.arbitration_id == protocol.SYNC_ID:
            if i not in drop:
                al.robot.append(m)
                replayed += 1
            continue
        if c is None:
            continue
        if c[0] in protocol.HOST_FUNCTIONS:
            if i > start_cut:
                al.robot.append(m)
        elif c[0] in device_fns and c[1] in nodes:
            tick = replayed
            if c[0] == "Feedback":
                dd = codec.decode_si(m, check_crc=False)
                if isinstance(dd, Decoded) and "Tick" in dd.signals:
                    tick = replayed + _wrap(int(dd.signals["Tick"]) + 1 - replayed, modulo)
                    al.exact_ids.add(m.arbitration_id)
            al.device.setdefault(m.arbitration_id, []).append((tick, m))
    return al


def _sync_fields(m: can.Message) -> dict:
    return {"arbitration_id": m.arbitration_id, "is_extended_id": False, "data": bytes(m.data)}
