"""Parameters of one IEHA: Appendix I of the paper in SI, plus the assumptions the paper does not give.

Every field carries metadata: ``unit``, ``source`` ("Appendix I" or "assumed"), the paper's ``symbol``
and, for assumed values, a one-line ``why``. ``IEHAParams.describe()`` renders that as a table.

Conventions (also for the plant and the sensors):
- SI throughout (m, s, kg, Pa, A, V); oil temperature in °C.
- Pressures are **gauge**, relative to the atmospheric reservoir (``p_atm`` is only used to place the vapour
  pressure on that scale). The paper's P_s = 5 bar and P_rp = 10 bar are read as gauge supply pressures.
- Rotational speed is stored in rad/s (SI). Eq. 5 needs revolutions per second: see ``pump.py``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import tomli_w

__all__ = ["IEHAParams", "ParamError"]


class ParamError(ValueError):
    """A parameter is missing, unknown, non-numeric or out of range; the message names it and the file.

    A plain ``ValueError``: firmware_model imports nothing of the project, so not the exception family of
    ``dbc.errors``; the tools that load parameters turn it into a ``UsageError`` naming the option."""


def _p(
    default: float,
    unit: str,
    source: str,
    symbol: str = "",
    why: str = "",
    check: str = "pos",
    rng: tuple[float, float, str] = (-math.inf, math.inf, ""),
) -> Any:
    """A parameter field. ``check``: pos (> 0), nonneg (>= 0), any (finite), int_pos (integer >= 1).

    ``rng`` = (lo, hi, what): the physically meaningful range (inclusive) and what the number is, for the
    message. Wide on purpose (about two decades around Appendix I, where physics sets no tighter bound,
    so fits and studies are free); it catches typos and unit slips (bar for Pa, mm for m) before a run
    whose values no DBC signal can carry."""
    return field(
        default=default,
        metadata={"unit": unit, "source": source, "symbol": symbol, "why": why, "check": check, "range": rng},
    )


def _g(x: float) -> str:
    """A number as a person writes it: 1e7, 0.5, 1e-300."""
    return re.sub(r"e([+-])0*(\d)", lambda m: "e" + ("-" if m[1] == "-" else "") + m[2], f"{x:g}")


_APP = "Appendix I"
_ASM = "assumed"


@dataclass(frozen=True)
class IEHAParams:
    """One actuator's parameter set (SI, gauge pressures). Frozen: use ``replace(**kw)`` for variants."""

    # --- micro-valve and carriage (eqs. 7-11) -------------------------------------------------------------
    P_s: float = _p(5e5, "Pa", _APP, "P_s, supply pressure of the micro-valve, eq. 11 (5 bar)",
        rng=(10000.0, 1e8, "valve supply pressure"))
    r_v: float = _p(0.25e-2, "m", _APP, "r_tig = R, micro-valve radius, Σ = 2πR(X − E), eq. 8 (0.25 cm)",
        rng=(1e-4, 0.05, "micro-valve radius"))
    S_e: float = _p(1.644e-4, "m^2", _APP, "S_e, carriage jack active area CH_e1/CH_e2 (1.644 cm²)",
        rng=(1e-7, 0.01, "carriage jack area"))
    m_e: float = _p(0.091, "kg", _APP, "m_e, carriage mass", rng=(1e-4, 10, "carriage mass"))
    E_max: float = _p(0.025e-2, "m", _APP, "E_max, maximum eccentricity (0.025 cm)",
        rng=(1e-6, 0.01, "maximum eccentricity"))
    v_e: float = _p(0.0822e-6, "m^3", _APP, "v_e, carriage jack chamber volume, each (0.0822 cm³)",
        rng=(1e-10, 1e-4, "carriage jack chamber volume"))
    beta: float = _p(800e6, "Pa", _APP, "β, bulk modulus of the oil", rng=(1e7, 1e11, "bulk modulus"))
    C_d: float = _p(0.62, "1", _APP, "C_d, vena contracta (discharge) coefficient, eq. 9",
        rng=(0.1, 1.0, "discharge coefficient"))
    rho: float = _p(840.0, "kg/m^3", _APP, "ρ, oil density, eq. 10", rng=(100.0, 5000.0, "oil density"))
    # --- micro-pump (eqs. 1-5, 14-15) -------------------------------------------------------------------
    P_rp: float = _p(10e5, "Pa", _APP, "P_rp, supply (charge) pressure of the micro-pump (10 bar)",
        rng=(10000.0, 1e8, "pump charge pressure"))
    omega: float = _p(
        2000.0 * 2.0 * math.pi / 60.0, "rad/s", _APP, "ω = Ω, motor speed, 2000 rpm = 209.44 rad/s",
        rng=(1.0, 10000.0, "motor speed")
    )
    N: int = _p(10, "1", _APP, "N = N_p, number of micro-pistons, eq. 5", check="int_pos",
        rng=(1, 100, "number of micro-pistons"))
    r_rp: float = _p(0.2e-2, "m", _APP, "r_rp, micro-pump in-out radius (not used by eqs. 1-17)",
        rng=(1e-4, 0.1, "pump in-out radius"))
    m_p: float = _p(0.5e-3, "kg", _APP, "m_p, micro-piston mass (pistons assumed always on the ring)",
        rng=(1e-6, 1.0, "micro-piston mass"))
    S_p: float = _p(0.197e-4, "m^2", _APP, "S_p, micro-piston area, eq. 4 (0.197 cm²)",
        rng=(1e-8, 0.01, "micro-piston area"))
    L_p: float = _p(0.3e-2, "m", _APP, "L_p, micro-piston length, eqs. 1-2 (cancels in eq. 3)",
        rng=(1e-4, 0.1, "micro-piston length"))
    R_b: float = _p(0.3e-2, "m", _APP, "R_b, interior ring (carriage) radius, eqs. 1, 14",
        rng=(1e-4, 0.1, "ring radius"))
    d: float = _p(0.4e-2, "m", _APP, "d, chamber bottom to shaft centre, eqs. 1-2 (cancels in eq. 3)",
        rng=(1e-4, 0.1, "chamber bottom to shaft distance"))
    # --- cylinder and load (eqs. 6, 16-17) --------------------------------------------------------------
    m: float = _p(8.0, "kg", _APP, "m, load mass, eq. 17", rng=(0.001, 10000.0, "load mass"))
    V_c: float = _p(23.562e-6, "m^3", _APP, "v_c, swept cylinder chamber volume; stroke V_c/S_c",
        rng=(1e-8, 0.01, "swept cylinder volume"))
    S_c: float = _p(2.356e-4, "m^2", _APP, "S_c = S_v, cylinder piston area (both sides), eqs. 6, 17",
        rng=(1e-7, 0.1, "cylinder piston area"))

    # --- assumed: fluid -----------------------------------------------------------------------------------
    nu: float = _p(3.2e-5, "m^2/s", _ASM, "ν, kinematic viscosity", "ISO VG 32 mineral oil at 40 °C",
        rng=(1e-7, 0.01, "kinematic viscosity"))
    Re_cr: float = _p(12.0, "1", _ASM, "Re_cr, laminar-turbulent orifice transition", "sharp edges, 10-12",
        rng=(1.0, 10000.0, "critical Reynolds number"))
    p_atm: float = _p(101325.0, "Pa", _ASM, "atmospheric (reservoir) absolute pressure", "sea level",
        rng=(1000.0, 2e5, "atmospheric pressure"))
    p_vap: float = _p(
        2e3, "Pa", _ASM, "absolute cavitation (vapour/gas release) pressure", "oil with dissolved air",
        rng=(1.0, 1e5, "absolute cavitation pressure")
    )
    T_oil: float = _p(40.0, "degC", _ASM, "oil temperature (constant, no thermal model)", "ISO VG reference",
        "any", rng=(-40.0, 150.0, "oil temperature"))
    # --- assumed: voice coil, spool and the device's inner spool-position loop -------------------------
    K_f: float = _p(2.5, "N/A", _ASM, "K_f, voice-coil force constant = back-EMF constant", "issue: 1-4 N/A",
        rng=(0.01, 100.0, "force constant"))
    R_coil: float = _p(4.0, "ohm", _ASM, "R, coil resistance", "issue: 2-8 Ω",
        rng=(0.01, 1000.0, "coil resistance"))
    L_coil: float = _p(0.2e-3, "H", _ASM, "L, coil inductance", "issue: 0.05-0.5 mH",
        rng=(1e-6, 1.0, "coil inductance"))
    m_s: float = _p(1.0e-3, "kg", _ASM, "spool + coil former mass", "issue: ~1 g spool",
        rng=(1e-5, 1.0, "spool mass"))
    k_s: float = _p(2000.0, "N/m", _ASM, "centring spring", "spool natural frequency 225 Hz, 0.5 N at E_max",
        rng=(1.0, 1e7, "centring spring stiffness"))
    b_s: float = _p(0.5, "N s/m", _ASM, "spool viscous damping", "ζ ≈ 0.18 on the spring alone",
        rng=(1e-4, 10000.0, "spool damping"))
    X_lim: float = _p(4.0e-4, "m", _ASM, "spool stroke limit ±X_lim", "beyond E_max: carriage can reach it",
        rng=(1e-6, 0.01, "spool stroke limit"))
    k_stop_s: float = _p(1e7, "N/m", _ASM, "spool end-stop penalty stiffness", "0.7 µm at full coil force",
        rng=(1000.0, 1e11, "spool end-stop stiffness"))
    u_max: float = _p(12.0, "V", _ASM, "coil amplifier voltage limit", "12 V robot bus",
        rng=(0.1, 1000.0, "amplifier voltage limit"))
    i_max: float = _p(3.0, "A", _ASM, "coil amplifier current limit", "7.5 N, 15x the spring force at E_max",
        rng=(0.01, 100.0, "amplifier current limit"))
    K_px: float = _p(621.0, "A/m", _ASM, "inner loop proportional gain", "300 Hz spool-position bandwidth",
        rng=(0.001, 1e7, "inner loop proportional gain"))
    K_dx: float = _p(1.0, "A s/m", _ASM, "inner loop derivative gain (on Ẋ)", "ζ ≈ 0.8 with K_px",
        rng=(1e-6, 10000.0, "inner loop derivative gain"))
    K_ix: float = _p(
        0.0, "A/(m s)", _ASM, "inner loop integral gain", "0: the k_s X*/K_f feed-forward is exact", "nonneg",
        rng=(0.0, 1e9, "inner loop integral gain")
    )
    K_pi: float = _p(6.28, "V/A", _ASM, "current loop proportional gain", "5 kHz current bandwidth (K_pi/L)",
        rng=(0.001, 1e5, "current loop proportional gain"))
    K_ii: float = _p(1.256e5, "V/(A s)", _ASM, "current loop integral gain", "zero cancels the coil pole R/L",
        rng=(0.001, 1e9, "current loop integral gain"))
    # --- assumed: carriage follower details ---------------------------------------------------------------
    x_lk: float = _p(1e-6, "m", _ASM, "leakage opening of each valve edge", "1 µm radial clearance",
        rng=(1e-9, 0.001, "leakage opening"))
    b_e: float = _p(5.0, "N s/m", _ASM, "carriage viscous friction", "small; the oil jacks dominate",
        rng=(0.001, 1e5, "carriage friction"))
    k_stop_e: float = _p(1e8, "N/m", _ASM, "carriage stop (±E_max) penalty stiffness", "0.8 µm at S_e P_s",
        rng=(1000.0, 1e12, "carriage stop stiffness"))
    c_stop_e: float = _p(200.0, "N s/m", _ASM, "carriage stop damping", "about critical with m_e",
        rng=(0.01, 1e6, "carriage stop damping"))
    # --- assumed: pump and distributor --------------------------------------------------------------------
    theta0: float = _p(0.0, "rad", _ASM, "pump rotor angle at t = 0", "fixes the ripple phase", check="any",
        rng=(-1000.0, 1000.0, "initial rotor angle"))
    p_fill: float = _p(1e5, "Pa", _ASM, "charge pressure for full piston filling", "fill ∝ supply below it",
        rng=(100.0, 1e8, "full-filling charge pressure"))
    C_lp: float = _p(0.0, "m^3/(s Pa)", _ASM, "pump internal leakage", "eq. 6 has none", check="nonneg",
        rng=(0.0, 1e-6, "pump leakage"))
    E_dist: float = _p(2.5e-6, "m", _ASM, "|E| at which the return side is fully open", "1 % of E_max",
        rng=(1e-9, 0.001, "distributor opening eccentricity"))
    G_d: float = _p(3.3e-10, "m^3/(s Pa)", _ASM, "return-path conductance", "0.1 bar at eq. 5 flow",
        rng=(1e-14, 1e-5, "return-path conductance"))
    tau_d: float = _p(0.0, "s", _ASM, "distributor switching time", "0 = ideal, as the paper", "nonneg",
        rng=(0.0, 1.0, "distributor switching time"))
    # --- assumed: cylinder ------------------------------------------------------------------------------
    V_dA: float = _p(1.0e-6, "m^3", _ASM, "dead volume of chamber A", "ports and distributor passages",
        rng=(1e-10, 0.01, "dead volume"))
    V_dB: float = _p(1.0e-6, "m^3", _ASM, "dead volume of chamber B", "ports and distributor passages",
        rng=(1e-10, 0.01, "dead volume"))
    C_in: float = _p(1e-13, "m^3/(s Pa)", _ASM, "internal leakage A↔B", "0.05 cm³/s at 5 bar", "nonneg",
        rng=(0.0, 1e-8, "internal leakage"))
    C_ex: float = _p(1e-14, "m^3/(s Pa)", _ASM, "external leakage of each chamber", "rod seal", "nonneg",
        rng=(0.0, 1e-8, "external leakage"))
    F_c: float = _p(5.0, "N", _ASM, "Coulomb friction", "seals of a 17 mm piston", "nonneg",
        rng=(0.0, 1e5, "Coulomb friction"))
    F_s: float = _p(8.0, "N", _ASM, "static (breakaway) friction", "Stribeck peak 1.6 F_c", "nonneg",
        rng=(0.0, 1e5, "static friction"))
    v_s: float = _p(2e-3, "m/s", _ASM, "Stribeck velocity", "typical for elastomer seals",
        rng=(1e-6, 10.0, "Stribeck velocity"))
    v_t: float = _p(1e-4, "m/s", _ASM, "tanh width of the smooth friction sign", "smooth through zero",
        rng=(1e-8, 1.0, "friction sign width"))
    b_v: float = _p(100.0, "N s/m", _ASM, "viscous friction", "1.4 N at 1.4 cm/s", "nonneg",
        rng=(0.0, 1e6, "viscous friction"))
    k_stop: float = _p(5e7, "N/m", _ASM, "cylinder end-stop penalty stiffness", "steel stop, 0.1 mm at 5 kN",
        rng=(1000.0, 1e12, "end-stop stiffness"))
    c_stop: float = _p(2e4, "N s/m", _ASM, "cylinder end-stop damping", "≈ critical with m",
        rng=(0.01, 1e8, "end-stop damping"))
    P_relief: float = _p(150e5, "Pa", _ASM, "chamber relief valve cracking pressure", "bounds a stalled pump",
        rng=(1e5, 1e9, "relief cracking pressure"))
    G_relief: float = _p(1e-10, "m^3/(s Pa)", _ASM, "relief valve conductance", "+0.3 bar at eq. 5 flow",
        rng=(1e-15, 1e-5, "relief conductance"))
    Y0: float = _p(0.05, "m", _ASM, "initial piston position", "mid-stroke", "nonneg",
        rng=(0.0, 10.0, "initial position"))
    # --- numerics -------------------------------------------------------------------------------------------
    dt: float = _p(1e-3, "s", _ASM, "device tick; one Plant.step", "1 kHz device loop",
        rng=(1e-5, 0.1, "device tick"))
    n_sub: int = _p(20, "1", _ASM, "internal sub-steps per tick", "50 µs: converged, see tests", "int_pos",
        rng=(1, 10000, "sub-steps per tick"))
    # --- sensors (sensors.py) ---------------------------------------------------------------------------
    enc_res: float = _p(1e-6, "m", _ASM, "position encoder resolution", "1 µm linear encoder",
        rng=(1e-15, 0.001, "encoder resolution"))
    vel_fc: float = _p(200.0, "Hz", _ASM, "velocity filter cut-off", "tick difference, 1st order",
        rng=(0.1, 1e5, "velocity filter cut-off"))
    p_noise: float = _p(2e3, "Pa", _ASM, "pressure sensor noise std", "0.02 bar, 0.01 % of 250 bar", "nonneg",
        rng=(0.0, 1e7, "pressure noise"))
    p_offset_std: float = _p(5e3, "Pa", _ASM, "per-sensor offset std (seeded)", "0.05 bar", "nonneg",
        rng=(0.0, 1e7, "pressure offset spread"))
    p_min: float = _p(-1e5, "Pa", _ASM, "pressure sensor range low (gauge)", "sealed gauge, -1 bar", "any",
        rng=(-2e5, 1e8, "sensor range low (gauge: not below vacuum)"))
    p_max: float = _p(250e5, "Pa", _ASM, "pressure sensor range high (gauge)", "250 bar transducer",
        rng=(10000.0, 1e9, "sensor range high"))
    p_res: float = _p(250e5 / 4096, "Pa", _ASM, "pressure ADC resolution", "12-bit over range", "nonneg",
        rng=(0.0, 1e7, "ADC resolution"))
    x_noise: float = _p(1e-7, "m", _ASM, "spool position sensor noise std", "LVDT/Hall", "nonneg",
        rng=(0.0, 0.001, "spool sensor noise"))
    e_noise: float = _p(5e-7, "m", _ASM, "eccentricity sensor noise std", "Hall", "nonneg",
        rng=(0.0, 0.001, "eccentricity sensor noise"))
    i_noise: float = _p(2e-3, "A", _ASM, "coil current sensor noise std", "shunt amplifier", "nonneg",
        rng=(0.0, 10.0, "current sensor noise"))
    ps_noise: float = _p(1e3, "Pa", _ASM, "supply pressure sensor noise std", "0.01 bar", "nonneg",
        rng=(0.0, 1e7, "supply sensor noise"))
    T_noise: float = _p(0.05, "degC", _ASM, "oil temperature sensor noise std", "NTC", "nonneg",
        rng=(0.0, 100.0, "temperature sensor noise"))

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            check = f.metadata["check"]
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ParamError(f"parameter {f.name!r}: expected a number, got {v!r} ({type(v).__name__})")
            if not math.isfinite(v):
                raise ParamError(f"parameter {f.name!r}: must be finite, got {v!r}")
            if check == "int_pos":
                if float(v) != int(v) or v < 1:
                    raise ParamError(f"parameter {f.name!r}: expected an integer >= 1, got {v!r}")
                lo, hi, what = f.metadata["range"]
                if not lo <= v <= hi:
                    raise ParamError(f"{f.name} = {_g(v)}: {what} must be {_g(lo)}..{_g(hi)}")
                object.__setattr__(self, f.name, int(v))
                continue
            object.__setattr__(self, f.name, float(v))
            if check == "pos" and not v > 0:
                raise ParamError(f"parameter {f.name!r}: must be > 0 [{f.metadata['unit']}], got {v!r}")
            if check == "nonneg" and v < 0:
                raise ParamError(f"parameter {f.name!r}: must be >= 0 [{f.metadata['unit']}], got {v!r}")
            lo, hi, what = f.metadata["range"]
            if not lo <= v <= hi:
                unit = f.metadata["unit"]
                raise ParamError(f"{f.name} = {_g(v)} {unit}: {what} must be {_g(lo)}..{_g(hi)} {unit}")
        if self.stroke < self.Y0:
            raise ParamError(f"parameter 'Y0': {self.Y0} m is beyond the stroke V_c/S_c = {self.stroke} m")
        if self.p_min >= self.p_max:
            raise ParamError("parameters 'p_min'/'p_max': empty pressure sensor range")
        if self.F_s < self.F_c:
            raise ParamError(f"parameter 'F_s': static friction {self.F_s} N < Coulomb F_c = {self.F_c} N")

    # --- derived -------------------------------------------------------------------------------------------
    @property
    def stroke(self) -> float:
        """Cylinder stroke L = v_c / S_c (10 cm with Appendix I)."""
        return self.V_c / self.S_c

    @property
    def rev_per_s(self) -> float:
        """Ω of eq. 5 in revolutions per second (each piston sweeps 2E once per revolution)."""
        return self.omega / (2.0 * math.pi)

    @property
    def q_eq5(self) -> float:
        """Eq. 5 at E_max: Q_p = 2 N E S_p Ω, Ω in rev/s (3.28 cm³/s with Appendix I)."""
        return 2.0 * self.N * self.E_max * self.S_p * self.rev_per_s

    # --- API -----------------------------------------------------------------------------------------------
    def replace(self, **kw: Any) -> IEHAParams:
        unknown = set(kw) - {f.name for f in fields(self)}
        if unknown:
            raise ParamError(f"unknown parameter(s): {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict[str, float | int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<dict>") -> IEHAParams:
        """Defaults overridden by ``data``; unknown keys and bad values raise ParamError naming ``source``."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ParamError(f"{source}: unknown parameter(s): {', '.join(unknown)}")
        try:
            return cls(**data)
        except ParamError as exc:
            raise ParamError(f"{source}: {exc}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> IEHAParams:
        """Load a flat TOML table ``name = value`` (any subset of the fields; the rest keep defaults)."""
        path = Path(path)
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            raise ParamError(f"{path}: parameter file not found") from None
        except IsADirectoryError:
            raise ParamError(f"{path}: is a folder, not a parameter file") from None
        except OSError as exc:
            raise ParamError(f"{path}: cannot read: {exc.strerror or exc}") from None
        try:
            data = tomllib.loads(raw.decode("utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ParamError(f"{path}: not valid TOML: {exc}") from None
        nested = sorted(k for k, v in data.items() if isinstance(v, dict))
        if nested:
            raise ParamError(f"{path}: expected a flat table of parameters, found section(s) {nested}")
        return cls.from_dict(data, source=str(path))

    def to_toml(self, path: str | Path) -> None:
        Path(path).write_text(tomli_w.dumps(self.to_dict()), encoding="utf-8")

    @classmethod
    def describe(cls) -> list[dict[str, str]]:
        """One row per parameter: name, default, unit, source, symbol, why."""
        return [
            {"name": f.name, "default": repr(f.default)}
            | {k: v for k, v in f.metadata.items() if k not in ("check", "range")}
            for f in fields(cls)
        ]
