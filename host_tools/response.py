"""Step-response figures of a position trace: settling time, overshoot, final error.

Why one function: ``track`` reports them for a step trajectory, ``plot`` prints them in the position panel,
and the demo judges them; all three must mean the same thing. Definitions (the usual control ones):
settling time = from the step to the last time |Y − Y*| leaves the band of ``band`` × |step| (2 %);
overshoot = the largest excursion past Y* in the step's direction, in % of |step|; final error = |Y − Y*|
at the last sample. NaN samples (no data) are ignored.
"""

from __future__ import annotations

import math

import numpy as np

SETTLING_BAND = 0.02


def step_metrics(
    t: np.ndarray,
    y: np.ndarray,
    y_final: float,
    step: float,
    t_step: float = 0.0,
    band: float = SETTLING_BAND,
) -> dict[str, float]:
    """``t`` [s], ``y`` [m] after the step at ``t_step`` of ``step`` [m] to ``y_final`` [m].

    Returns settling_time_s (NaN if it never settles within the data), overshoot_pct, final_error_m.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    ok = np.isfinite(t) & np.isfinite(y) & (t >= t_step)
    t, y = t[ok], y[ok]
    nan = {"settling_time_s": math.nan, "overshoot_pct": math.nan, "final_error_m": math.nan}
    if t.size == 0 or step == 0.0:
        return nan
    e = y - y_final
    outside = np.flatnonzero(np.abs(e) > band * abs(step))
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == t.size - 1:
        settling = math.nan  # still outside the band at the end
    else:
        settling = float(t[outside[-1] + 1] - t_step)
    over = max(0.0, float(np.max(e * math.copysign(1.0, step))))
    return {
        "settling_time_s": settling,
        "overshoot_pct": 100.0 * over / abs(step),
        "final_error_m": float(abs(e[-1])),
    }
