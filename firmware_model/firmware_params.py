"""Configuration of the device firmware and the parameter-access table it serves over the bus.

Two kinds of numbers live here:

* :class:`ActuatorLimits` — physical facts of one actuator (end stops, spool travel, coil peak current, sensor
  ranges). They come from the plant parameters (``IEHAParams``) and cannot be written over the bus.
* :class:`FirmwareParams` — the firmware's configuration (watchdog time, soft limits, thresholds). SI inside.
  Ten of them are reachable over the bus through Parameter access (:class:`ParamIndex`); their wire unit,
  range and access right are in :data:`PARAM_TABLE`. The DBC's ParamIndex / ParamStatus value tables carry
  the same numbers.

Wire values (``ParamValue`` in a request or response) are in the wire unit of the parameter (ms, mm, bar, A),
because one DBC signal cannot carry a different physical unit per index.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from enum import IntEnum
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from firmware_model.plant_params import IEHAParams

#: Device tick: the firmware runs once per plant step (1 ms, the 1 kHz loop).
TICK_S = 1e-3

#: Firmware version (major, minor); on the wire (Heartbeat.FirmwareVersion, parameter 9): major * 256 + minor.
FIRMWARE_VERSION = (1, 0)


def firmware_version_number(version: tuple[int, int] = FIRMWARE_VERSION) -> int:
    """The 16-bit wire form of a firmware version: major * 256 + minor (as the DBC states)."""
    major, minor = version
    if not (0 <= major < 256 and 0 <= minor < 256):
        raise ValueError(f"firmware version {version} does not fit major*256 + minor in 16 bits")
    return major * 256 + minor


class ParamIndex(IntEnum):
    """Parameter-access index (ParamRequest.ParamIndex, ParamResponse.ParamIndex)."""

    WATCHDOG_TIMEOUT = 1  # ms
    POSITION_SOFT_LIMIT_MIN = 2  # mm
    POSITION_SOFT_LIMIT_MAX = 3  # mm
    PRESSURE_LIMIT = 4  # bar
    FEEDBACK_RATE_DIVIDER = 5  # -
    E2E_MAX_COUNTER_DELTA = 6  # -
    E2E_MAX_CONSECUTIVE_ERRORS = 7  # -
    COIL_CURRENT_LIMIT = 8  # A
    FIRMWARE_VERSION = 9  # - (read-only)
    NODE_ID = 10  # - (read-only)


class ParamStatus(IntEnum):
    """Result of a parameter access (ParamResponse.ParamStatus)."""

    OK = 0
    UNKNOWN_INDEX = 1
    READ_ONLY = 2
    OUT_OF_RANGE = 3  # value outside the range, not finite, not integral for an integer parameter
    WRONG_ACCESS = 4  # access code is neither READ nor WRITE
    WRONG_STATE = 5  # write to a guarded (protection) parameter while the drive is ENABLED


class ParamAccess(IntEnum):
    """Access code of a request (ParamRequest.ParamAccess)."""

    READ = 0
    WRITE = 1


@dataclass(frozen=True, slots=True)
class ParamRequest:
    """One decoded parameter-access request for this node.

    ``access`` is a :class:`ParamAccess` value (any other number is answered with WRONG_ACCESS); ``value`` is
    in the parameter's wire unit and ignored for a read.
    """

    index: int
    access: int
    value: float = 0.0


@dataclass(frozen=True, slots=True)
class ActuatorLimits:
    """Physical facts of one actuator, derived from the plant parameters (SI).

    ``y_min``/``y_max``: piston end stops (0 and the stroke V_c / S_c); ``x_max``: spool stroke limit X_lim;
    ``e_max``: E_max, maximum eccentricity; ``i_max``: coil amplifier current limit; ``v_max``: piston speed
    at E_max with no load (eq. 5 flow, Ω in rev/s, over S_c); ``p_supply_nominal``: the supply pressure the
    supply sensor reads when healthy (the valve supply P_s, as the plant reports it);
    ``p_sensor_min``/``p_sensor_max``: range of the pressure sensors. Pressures are gauge, as in the plant.
    """

    y_min: float = 0.0
    y_max: float = 0.1
    x_max: float = 4.0e-4
    e_max: float = 2.5e-4
    i_max: float = 3.0
    v_max: float = 0.0139
    p_supply_nominal: float = 10e5
    p_sensor_min: float = -1e5
    p_sensor_max: float = 250e5

    @classmethod
    def from_plant_params(cls, p: IEHAParams) -> ActuatorLimits:
        """The limits of the actuator an ``IEHAParams`` describes (the DeviceBatch does this per node)."""
        return cls(
            y_min=0.0,
            y_max=p.stroke,
            x_max=p.X_lim,
            e_max=p.E_max,
            i_max=p.i_max,
            v_max=p.q_eq5 / p.S_c,
            p_supply_nominal=p.P_s,
            p_sensor_min=p.p_min,
            p_sensor_max=p.p_max,
        )

    def __post_init__(self) -> None:
        if not self.y_min < self.y_max:
            raise ValueError(f"ActuatorLimits: y_min {self.y_min} must be < y_max {self.y_max}")
        if not self.p_sensor_min < self.p_sensor_max:
            raise ValueError("ActuatorLimits: p_sensor_min must be < p_sensor_max")
        for name in ("x_max", "e_max", "i_max", "v_max", "p_supply_nominal"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ActuatorLimits.{name} must be > 0")


def _c(default: float | None, lo: float, hi: float, what: str) -> Any:
    """A firmware build constant with its meaningful range (inclusive) and what it is, for the message."""
    return field(default=default, metadata={"range": (lo, hi, what)})


_INTEGER = frozenset(
    {"feedback_rate_divider", "e2e_max_counter_delta", "e2e_max_consecutive_errors", "boot_ticks",
     "pressure_debounce_ticks", "supply_debounce_ticks", "limit_debounce_ticks", "stuck_ticks"}
)
_OPTIONAL = frozenset(
    {"position_soft_limit_min", "position_soft_limit_max", "coil_current_limit", "end_stop_speed_max"}
)


@dataclass(slots=True)
class FirmwareParams:
    """Firmware configuration, SI. ``None`` means "derive from the actuator" (see :meth:`resolved`).

    Bus-accessible (index, wire unit, range in :data:`PARAM_TABLE`):

    * ``watchdog_timeout`` [s] (1): no valid command for this long while ENABLED -> COMMAND_TIMEOUT. Counted
      in device ticks: trips on the ``round(watchdog_timeout / TICK_S)``-th consecutive tick without one.
    * ``position_soft_limit_min`` / ``_max`` [m] (2, 3): default 5 mm inside the end stops.
    * ``pressure_limit`` [Pa] (4): over-pressure threshold on P_A and P_B. Default 40 bar: below the top of
      the Feedback pressure signals (50 bar), so every pressure reported before the fault can be encoded.
    * ``feedback_rate_divider`` (5): Feedback is sent every n-th tick (the emulator schedules it).
    * ``e2e_max_counter_delta`` (6): N, the receiver accepts an alive-counter advance of 1..N (the emulator's
      E2E check applies it; the firmware only owns the value).
    * ``e2e_max_consecutive_errors`` (7): K consecutive rejected Command frames -> E2E_ERRORS.
    * ``coil_current_limit`` [A] (8): continuous coil current of the I²t monitor; default half of i_max.

    Not on the bus (firmware build constants):

    * ``boot_ticks``: ticks spent in BOOT after power-on.
    * ``i2t_overload_time`` [s]: time the coil may carry twice ``coil_current_limit`` from cold before
      COIL_OVERCURRENT; the I²t capacity is (2² − 1)·I_lim²·t.
    * ``i2t_reset_fraction``: COIL_OVERCURRENT's cause is gone once the I²t integral fell below this fraction.
    * ``pressure_debounce_ticks``, ``pressure_reset_fraction``: over-pressure must persist this many ticks;
      its cause is gone below ``pressure_reset_fraction * pressure_limit``.
    * ``supply_loss_fraction``, ``supply_debounce_ticks``: supply pressure below this fraction of nominal for
      this many ticks -> SUPPLY_PRESSURE_LOSS.
    * ``limit_debounce_ticks``, ``limit_velocity_epsilon`` [m/s]: a soft-limit violation is "outside the limit
      and moving outward (velocity beyond epsilon, or |E| beyond 5 % E_max pumping outward)" for this many
      ticks; the end-stop monitor uses the same debounce.
    * ``end_stop_zone`` [m], ``end_stop_speed_max`` [m/s]: closer than the zone to an end stop and approaching
      it faster than the speed -> END_STOP_SPEED. Default speed: 1.5 × v_max (the pump alone cannot do it).
    * ``position_range_margin`` [m], ``max_position_accel`` [m/s²], ``max_velocity`` [m/s]: a position
      reading beyond the end stops by more than the margin, three consecutive readings whose second
      difference implies more than ``max_position_accel`` (default 1000 m/s², 1 mm per tick²: 1.4 times what
      250 bar on S_c gives the 8 kg load), or a velocity reading above ``max_velocity`` -> SENSOR_IMPLAUSIBLE.
      Acceleration, not speed, separates a sensor jump from motion: an aiding load that makes the fed
      chamber cavitate really drives the piston at > 1 m/s.
    * ``pressure_range_margin`` [Pa]: a pressure reading more than this below the sensor range, or within
      this of its full scale (a saturated transducer: the true pressure is unknown), is implausible. The
      bottom of the range is not a fault: cavitation really reaches it.
    * ``soft_limit_margin`` [m]: where the default soft limits sit inside the end stops.
    * ``stuck_ticks``, ``stuck_eccentricity_fraction``: a bit-identical position reading for this many ticks
      while |E| (measured) exceeds this fraction of E_max, i.e. while the pump is moving the load ->
      SENSOR_IMPLAUSIBLE (stuck).
    """

    watchdog_timeout: float = 0.020
    position_soft_limit_min: float | None = None
    position_soft_limit_max: float | None = None
    pressure_limit: float = 40e5
    feedback_rate_divider: int = 1
    e2e_max_counter_delta: int = 3
    e2e_max_consecutive_errors: int = 5
    coil_current_limit: float | None = None

    # build constants: (default, lo, hi, what) — the meaningful range, checked on construction
    boot_ticks: int = _c(50, 0, 10_000, "ticks in BOOT")
    i2t_overload_time: float = _c(0.5, 1e-3, 100.0, "I²t overload time [s]")
    i2t_reset_fraction: float = _c(0.5, 0.0, 1.0, "I²t reset fraction")
    pressure_debounce_ticks: int = _c(3, 1, 1000, "over-pressure debounce [ticks]")
    pressure_reset_fraction: float = _c(0.9, 0.0, 1.0, "over-pressure reset fraction")
    supply_loss_fraction: float = _c(0.5, 0.0, 1.0, "supply-loss fraction")
    supply_debounce_ticks: int = _c(10, 1, 10_000, "supply-loss debounce [ticks]")
    limit_debounce_ticks: int = _c(3, 1, 1000, "limit debounce [ticks]")
    limit_velocity_epsilon: float = _c(1e-3, 0.0, 1.0, "limit velocity epsilon [m/s]")
    end_stop_zone: float = _c(10e-3, 0.0, 0.5, "end-stop zone [m]")
    end_stop_speed_max: float | None = _c(None, 1e-5, 100.0, "end-stop speed [m/s]")
    position_range_margin: float = _c(2e-3, 0.0, 0.5, "position range margin [m]")
    max_position_accel: float = _c(1000.0, 1.0, 1e7, "plausible acceleration [m/s²]")
    max_velocity: float = _c(10.0, 1e-3, 1000.0, "plausible velocity [m/s]")
    pressure_range_margin: float = _c(0.5e5, 0.0, 1e7, "pressure range margin [Pa]")
    stuck_ticks: int = _c(100, 1, 1_000_000, "stuck detection [ticks]")
    stuck_eccentricity_fraction: float = _c(0.5, 0.0, 1.5, "stuck eccentricity fraction")
    soft_limit_margin: float = _c(5e-3, 0.0, 0.5, "soft-limit margin [m]")

    def __post_init__(self) -> None:
        """Types and finiteness of every field, the ranges of the build constants; the bus-accessible
        ones' ranges depend on the actuator and are checked by :meth:`resolved`."""
        for f in fields(self):
            v = getattr(self, f.name)
            optional = f.name in _OPTIONAL
            if v is None and optional:
                continue
            integer = f.name in _INTEGER
            kind = "an integer" if integer else "a number"
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"{f.name} = {v!r}: expected {kind}, got {type(v).__name__}")
            if not math.isfinite(v):
                raise ValueError(f"{f.name} = {v!r}: must be finite")
            if integer and v != int(v):
                raise ValueError(f"{f.name} = {v!r}: expected an integer")
            rng = f.metadata.get("range")
            if rng is not None and not rng[0] <= v <= rng[1]:
                raise ValueError(f"{f.name} = {v!r}: {rng[2]} must be {rng[0]:g}..{rng[1]:g}")
            if integer:
                setattr(self, f.name, int(v))

    def resolved(self, limits: ActuatorLimits) -> FirmwareParams:
        """A copy with every ``None`` replaced by its actuator-derived default; ValueError if inconsistent."""
        p = replace(self)
        if p.position_soft_limit_min is None:
            p.position_soft_limit_min = limits.y_min + p.soft_limit_margin
        if p.position_soft_limit_max is None:
            p.position_soft_limit_max = limits.y_max - p.soft_limit_margin
        if p.coil_current_limit is None:
            p.coil_current_limit = 0.5 * limits.i_max
        if p.end_stop_speed_max is None:
            p.end_stop_speed_max = 1.5 * limits.v_max
        for spec in PARAM_TABLE.values():
            if spec.attr is None:
                continue
            si = getattr(p, spec.attr)
            wire = spec.to_wire(si)
            lo, hi = spec.wire_range(limits)
            if not lo <= wire <= hi:
                unit = "" if spec.unit == "-" else f" {spec.unit}"
                raise ValueError(
                    f"{spec.attr} = {si!r} (SI) is {wire:g}{unit} on the bus: {spec.name} must be "
                    f"{lo:g}..{hi:g}{unit} for this actuator"
                )
        if not p.position_soft_limit_min < p.position_soft_limit_max:
            raise ValueError("FirmwareParams: position_soft_limit_min must be < position_soft_limit_max")
        if p.boot_ticks < 0 or p.stuck_ticks < 1:
            raise ValueError("FirmwareParams: boot_ticks must be >= 0 and stuck_ticks >= 1")
        return p


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One row of the parameter-access table. ``scale``: SI value per wire unit (ms -> s is 1e-3)."""

    index: ParamIndex
    name: str
    attr: str | None  # FirmwareParams attribute, None for read-only identity values
    unit: str
    scale: float
    integer: bool
    writable: bool
    lo: float | str  # wire unit; a str names an ActuatorLimits-derived bound
    hi: float | str
    #: writable only while the drive is not ENABLED (it changes what protects the actuator), as real drives
    #: refuse a protection change in operation ("not in the present device state"; the wire's abort code is
    #: the protocol layer's, dbc/)
    guarded: bool = False

    def to_wire(self, si: float) -> float:
        if self.integer:
            return float(int(si)) if self.scale == 1.0 else float(round(si / self.scale))
        return round(si / self.scale, 9)

    def to_si(self, wire: float) -> float:
        return round(wire) if self.integer and self.scale == 1.0 else wire * self.scale

    def wire_range(self, limits: ActuatorLimits) -> tuple[float, float]:
        return _bound(self.lo, limits), _bound(self.hi, limits)

    def check(self, wire: float, limits: ActuatorLimits) -> bool:
        """Is a written wire value acceptable on its own (finite, integral if needed, inside the range)?"""
        if not math.isfinite(wire):
            return False
        if self.integer and wire != math.floor(wire):
            return False
        lo, hi = self.wire_range(limits)
        return lo <= wire <= hi


def _bound(b: float | str, limits: ActuatorLimits) -> float:
    if isinstance(b, str):
        return {
            "y_min_mm": limits.y_min / 1e-3,
            "y_max_mm": limits.y_max / 1e-3,
            "p_max_bar": limits.p_sensor_max / 1e5,
            "i_max": limits.i_max,
        }[b]
    return float(b)


#: The parameter-access table (the DBC and docs/firmware.md carry the same rows).
PARAM_TABLE: dict[int, ParamSpec] = {
    s.index: s
    for s in (
        ParamSpec(ParamIndex.WATCHDOG_TIMEOUT, "WatchdogTimeout", "watchdog_timeout", "ms", 1e-3, True, True,
                  1, 1000, guarded=True),
        ParamSpec(ParamIndex.POSITION_SOFT_LIMIT_MIN, "PositionSoftLimitMin", "position_soft_limit_min", "mm",
                  1e-3, False, True, "y_min_mm", "y_max_mm", guarded=True),
        ParamSpec(ParamIndex.POSITION_SOFT_LIMIT_MAX, "PositionSoftLimitMax", "position_soft_limit_max", "mm",
                  1e-3, False, True, "y_min_mm", "y_max_mm", guarded=True),
        ParamSpec(ParamIndex.PRESSURE_LIMIT, "PressureLimit", "pressure_limit", "bar", 1e5, False, True,
                  1, "p_max_bar", guarded=True),
        ParamSpec(ParamIndex.FEEDBACK_RATE_DIVIDER, "FeedbackRateDivider", "feedback_rate_divider", "-", 1.0,
                  True, True, 1, 100, guarded=True),
        ParamSpec(ParamIndex.E2E_MAX_COUNTER_DELTA, "E2EMaxCounterDelta", "e2e_max_counter_delta", "-", 1.0,
                  True, True, 1, 14, guarded=True),
        ParamSpec(ParamIndex.E2E_MAX_CONSECUTIVE_ERRORS, "E2EMaxConsecutiveErrors",
                  "e2e_max_consecutive_errors", "-", 1.0, True, True, 1, 255, guarded=True),
        ParamSpec(ParamIndex.COIL_CURRENT_LIMIT, "CoilCurrentLimit", "coil_current_limit", "A", 1.0, False,
                  True, 0.01, "i_max", guarded=True),
        ParamSpec(ParamIndex.FIRMWARE_VERSION, "FirmwareVersion", None, "-", 1.0, True, False, 0, 65535),
        ParamSpec(ParamIndex.NODE_ID, "NodeId", None, "-", 1.0, True, False, 1, 16),
    )
}
