"""The compiled loops of :mod:`dbc.batch`: one call decodes a tick's Command frames or encodes one frame kind
for every node of a bus.

Why compiled: per frame, the Python codec costs a few µs of interpreter work (CRC table lookups, the alive
counter, shifts and masks per signal); at 16 nodes × 1 kHz that is most of the device's budget. Here the
same arithmetic runs over all frames of a tick in one call. The expressions are those of ``dbc.fastcodec``
and ``dbc.e2e`` in the same IEEE order (``round`` half-to-even = ``np.rint``, ``raw * scale + offset``,
``value / factor``), which is what keeps every byte and verdict equal (``tests/dbc/test_batch.py``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# verdict codes of the decode kernel; dbc.batch maps them to dbc.codec.Reason strings
R_CRC, R_COUNTER, R_OUT_OF_RANGE, R_NAN, R_MALFORMED = range(5)
T_VALID, T_SUPERSEDED = 5, 6  # totals[5], totals[6]: accepted frames, accepted frames that replaced one
COUNTER_MODULO = 16


@njit(cache=True)
def _bits(data, base, start, length):
    """Raw little-endian (Intel) bits of one signal of the frame at ``data[base:]``."""
    u = 0
    pos = start
    got = 0
    while got < length:
        byte = pos >> 3
        off = pos & 7
        take = min(8 - off, length - got)
        u |= ((np.int64(data[base + byte]) >> off) & ((1 << take) - 1)) << got
        got += take
        pos += take
    return u


@njit(cache=True)
def decode_commands(data, idx, table, e2e, isig, fsig, branch_of, values, present, cmd, rej, cfg, totals):
    """Check and decode the frames of ``data`` (bytes: ``len(idx)`` payloads of ``cfg[7]`` bytes, frame j of
    node column ``idx[j]``) in arrival order.

    ``e2e`` rows: data-ID CRC register, last accepted counter (< 0: none yet), max counter delta, per node.
    ``isig`` rows: start, length, signed, check_raw, raw min, raw max, branch (-1 root), target (-1 none);
    ``fsig`` rows: scale, offset, SI factor; ``cfg``: CRC xor-out, multiplexer signal (-1 none), then the
    ``rej`` column of each verdict code. E2E as ``dbc.e2e``: CRC over the data-ID register and bytes
    1..L-1, then the alive counter (low nibble of byte 1). A valid frame writes its signals to
    ``values[target][i]`` / ``present[target][i]`` and sets ``cmd[i]``; a rejected one counts in
    ``rej[i, cfg[2 + reason]]``. ``totals``: per verdict code, then valid, superseded."""
    m, L = len(idx), cfg[7]
    nsig = isig.shape[1]
    xor_out, mux = cfg[0], cfg[1]
    crc_reg, last, max_delta = e2e[0], e2e[1], e2e[2]
    start, length, signed, check_raw, rmin, rmax, group, target = (
        isig[0], isig[1], isig[2], isig[3], isig[4], isig[5], isig[6], isig[7])  # fmt: skip
    scale, offset, factor = fsig[0], fsig[1], fsig[2]
    tmp = np.empty(nsig)
    tpres = np.zeros(nsig, dtype=np.int8)
    for j in range(m):
        i = idx[j]
        base = j * L
        r = crc_reg[i]
        for b in range(1, L):
            r = table[r ^ data[base + b]]
        reason = -1
        if (r ^ xor_out) != data[base]:
            reason = R_CRC
        else:
            c = np.int64(data[base + 1] & 0x0F)
            lst = last[i]
            if lst >= 0:
                delta = (c - lst) % COUNTER_MODULO
                if delta == 0:
                    reason = R_COUNTER
                elif delta > max_delta[i]:
                    last[i] = c
                    reason = R_COUNTER
                else:
                    last[i] = c
            else:
                last[i] = c
        if reason < 0:
            for s in range(nsig):
                tpres[s] = 0
            sel = -1  # root signals first (DBC order), then the multiplexer's branch
            for phase in range(2):
                for s in range(nsig):
                    if (phase == 0 and group[s] != -1) or (phase == 1 and group[s] != sel):
                        continue
                    raw = _bits(data, base, start[s], length[s])
                    if signed[s] and raw & (1 << (length[s] - 1)):
                        raw -= 1 << length[s]
                    if check_raw[s] and not (rmin[s] <= raw <= rmax[s]):
                        reason = R_OUT_OF_RANGE
                        break
                    v = raw * scale[s] + offset[s]
                    if factor[s] != 1.0:
                        v = v * factor[s]
                    tmp[s] = v
                    tpres[s] = 1
                    if s == mux:
                        sel = branch_of[raw] if 0 <= raw < branch_of.shape[0] else -2
                if reason >= 0 or phase == 1:
                    break
                if mux < 0 or sel == -1:
                    break  # no multiplexer, or a value of its range without signals: root signals only
                if sel == -2:
                    reason = R_MALFORMED
                    break
        if reason >= 0:
            rej[i, cfg[2 + reason]] += 1
            totals[reason] += 1
            continue
        if cmd[i]:
            totals[T_SUPERSEDED] += 1
        cmd[i] = 1
        totals[T_VALID] += 1
        for s in range(nsig):
            t = target[s]
            if t >= 0:
                if tpres[s]:
                    values[t][i] = tmp[s]
                present[t][i] = tpres[s]


@njit(cache=True)
def encode_frames(vals, isig, fsig, period, phase, counters, crc_reg, table, cfg, out, status):
    """Encode the frames due this tick: node i is due when ``period[i] > 0`` and ``(k + phase[i]) %
    period[i] == 0``. ``isig`` rows: source row in ``vals`` (< 0: CRC/Counter of an E2E frame), start,
    length; ``fsig`` rows: min - tolerance, max + tolerance, min, max, scale, offset, SI factor; ``cfg``: k,
    E2E, the first counter value, CRC xor-out, saturate. Signal s of node i is ``vals[row, i]`` (SI).
    ``status[i]``: -1 not due, 0 encoded into ``out[i]``, else 1 + 2·s + (0 NaN | 1 out of range).

    E2E frames draw the node's alive counter before anything else (``E2ESender.next_counter`` is an argument
    of the per-frame encoder, so it advances even when a value then fails) and get their CRC in byte 0."""
    n, L = out.shape
    nsig = isig.shape[1]
    k, e2e, cnt_start, xor_out, saturate = cfg[0], cfg[1], cfg[2], cfg[3], cfg[4]
    rows, start, length = isig[0], isig[1], isig[2]
    emin, emax, mn, mx, scale, offset, factor = fsig[0], fsig[1], fsig[2], fsig[3], fsig[4], fsig[5], fsig[6]
    done = 0
    for i in range(n):
        p = period[i]
        if p <= 0 or (k + phase[i]) % p != 0:
            status[i] = -1
            continue
        for b in range(L):
            out[i, b] = 0
        c = 0
        if e2e:
            c = counters[i]
            c = cnt_start if c < 0 else (c + 1) % COUNTER_MODULO
            counters[i] = c
        st = 0
        for s in range(nsig):
            r = rows[s]
            if r < 0:
                continue
            v = vals[r, i]
            if factor[s] != 1.0:
                v = v / factor[s]
            if not (emin[s] <= v <= emax[s]):
                if v != v:
                    st = 1 + 2 * s
                    break
                if not saturate:
                    st = 2 + 2 * s
                    break
                v = mn[s] if v < mn[s] else mx[s]
            raw = np.int64(np.rint((v - offset[s]) / scale[s])) & ((1 << length[s]) - 1)
            pos = start[s]
            got = 0
            while got < length[s]:
                take = min(8 - (pos & 7), length[s] - got)
                out[i, pos >> 3] |= np.uint8(((raw >> got) & ((1 << take) - 1)) << (pos & 7))
                got += take
                pos += take
        status[i] = st
        if st != 0:
            continue
        done += 1
        if e2e:
            out[i, 1] |= np.uint8(c & 0x0F)
            reg = crc_reg[i]
            for b in range(1, L):
                reg = table[reg ^ out[i, b]]
            out[i, 0] = np.uint8(reg ^ xor_out)
    return done


def compiled(dispatcher, *args):
    """The compiled function of ``dispatcher`` for exactly these argument types, called without numba's
    per-call type dispatch (≈ 0.3 µs per argument, more than the work for one bus's frames). Only for
    calls whose arguments keep these types (the caller's arrays are allocated once); falls back to the
    dispatcher where numba does not expose the entry point."""
    from numba import typeof

    dispatcher(*args)
    try:
        return dispatcher.overloads[tuple(typeof(a) for a in args)].entry_point
    except Exception:  # pragma: no cover - another numba version
        return dispatcher
