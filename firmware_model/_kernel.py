"""The compiled inner loop: one 1 ms tick of a batch of actuators, with fixed internal sub-steps.

Numerics (why it is accurate and stable at 25 µs sub-steps although the fastest physical time constants are
~1 µs): inside each sub-step h the sub-systems are advanced in causal order — spool -> carriage -> pump ->
distributor -> cylinder. The coupling is one-way along that chain (the paper has no reaction of the pump on
the carriage, nor of the cylinder on the pump, except the optional pump leakage C_lp), so each stage can use
its upstream input at the start and at the end of the sub-step and the sequence adds no splitting error.

1. ``coil.py``: exact matrix-exponential step of the linear inner loop + coil + spool; implicit fallback
   when a limit is active.
2. ``carriage.py``: the follower (P_e1, P_e2, E, Ė) by ROS2, a second-order L-stable Rosenbrock-W method —
   the µs chamber modes are damped onto their quasi-static values, the 0.7 ms follower motion stays accurate.
3. ``pump.py``: exact per-piston displaced volume over the sub-step (mass-conserving, includes ∂r/∂E·dE/dt).
4. ``distributor.py``: ideal or first-order return opening.
5. ``cylinder.py``: (W_A, W_B, Y, Ẏ) by ROS2; pressure algebraic in (W, V(Y)), cavitation as a void.

Subnormal floats (why ``_ftz``): at rest — setpoint exactly 0, NEUTRAL, the settled closed loop on quantised
feedback — the states that decay to zero (the exact LTI step of i, z_i, z_x, X, Ẋ, the carriage velocity Ė,
E, Ẏ, the distributor) shrink geometrically through the subnormal range (< 2.2e-308, down to ±5e-324) and
some sit there on a rounding fixed point (Ė = −2.3e-322 with the spool held at 1e-9 m). x86 handles subnormal
operands in microcode, 10–100× slower: a tick cost 45–70 µs instead of ~10 µs. So once per sub-step each of
those carried values, and the tick's inputs X*/i* and F_ext, is flushed to a signed zero when its magnitude is
below FTZ = 1e-100 (SI units throughout). Why 1e-100: 65 orders of magnitude below any physical resolution
(the Planck length is 1.6e-35 m, the sensors resolve ≥ 1e-9 of their unit, float64 resolves 1e-16 of each
state's working scale), and high enough that a product of two unflushed states (Ẏ² in the Stribeck term,
E² sin²θ in the piston kinematics, ≥ 1e-200) times any of the model's coefficients (all far above 1e-100)
stays normal. States that never approach zero (jack pressures, oil contents W, θ) and differences of them are
multiples of their ulp, far above the subnormal range: left alone (Y is flushed too, for the end stop at 0).
Plain comparisons: same inputs -> same bits, with and without JIT; no fastmath and no process-wide FTZ/DAZ
CPU mode (both would change float semantics well beyond this kernel). Only a value within 1e-100 of zero
ever changes; the one tie that can move is the pump's port routing at E0 + E = 0 (matters only if C_lp > 0).

Speed (the sub-step is bound by the CPU's one divide/square-root unit: ~60 divisions and ~26 square roots
each): the component functions are ``inline="always"``, so the compiler sees one body and drops what is
never used (the Jacobian of the second ROS2 stage, the repeated (I − γhJ) eliminations); what is constant
over a tick is computed once per actuator before the sub-step loop (``follower_consts``, the feed-forward
current, the piston phases at reset), and a sub-step's end chamber state is the next one's start. Each is
the same expression on the same values as before, so the result is the same to the bit (checked against
bc97102's kernel in tests/firmware_model/test_kernel_bit_identity.py; no fastmath, no reassociation).

Everything is plain scalar float64 code: with NUMBA_DISABLE_JIT=1 the same functions run as Python.
Developers: numba's on-disk cache (``cache=True``) is invalidated by changes to the file of the cached
function only, not of the component functions inlined into it — after editing a component module, delete
``firmware_model/__pycache__/*.nb[ic]`` (a clean clone, as in CI, is always fresh).
"""

from __future__ import annotations

import math

from numba import njit

from firmware_model import _layout as L_
from firmware_model.carriage import follower_consts, follower_step
from firmware_model.coil import fallback_step
from firmware_model.cylinder import chambers, cylinder_step
from firmware_model.distributor import distributor_step, return_openings
from firmware_model.pump import piston_phases, piston_radius, pump_volumes

KERNEL_PARAMS = L_.KERNEL_PARAMS
NP = L_.NP

# State columns.
S_I, S_ZI, S_ZX, S_X, S_XD, S_U, S_PE1, S_PE2, S_E, S_ED = range(10)
S_TH, S_DIST, S_Y, S_YD, S_WA, S_WB, S_PA, S_PB, S_QP, S_PSUP = range(10, 20)
S_VOIDA, S_VOIDB, S_VPA, S_VPB, S_IREF, S_XREF = range(20, 26)
NS = 26

# Recorded columns per sub-step (``Plant.step(record=True)``).
REC_NAMES = (
    "X",
    "E",
    "Q_pump",
    "P_A",
    "P_B",
    "Y",
    "Ydot",
    "i_coil",
    "u_coil",
    "P_e1",
    "P_e2",
    "Xdot",
    "Edot",
)
NR = len(REC_NAMES)

NEUTRAL, SPOOL_POSITION, COIL_CURRENT = 0, 1, 2

# Flush-to-zero threshold (SI) for values decaying to rest; see the module docstring.
FTZ = 1e-100


@njit(cache=True, inline="always")
def _ftz(x):
    """x, or a zero of x's sign if |x| < FTZ: keeps the kernel out of subnormal arithmetic (NaN passes)."""
    if abs(x) < FTZ:
        return math.copysign(0.0, x)
    return x


@njit(cache=True)
def init_pistons(par, st, rp, ph):
    """Piston foot radii at the current rotor angle and eccentricity (after any external state change),
    and each piston's phase (cos, sin of 2πk/N) into ``ph`` (n, 2, N_max) for ``step_kernel``."""
    for a in range(st.shape[0]):
        n_p = int(par[a, 11])
        piston_phases(n_p, ph[a])
        for k in range(n_p):
            ang = st[a, S_TH] + 2.0 * math.pi * k / n_p
            rp[a, k] = piston_radius(math.cos(ang), math.sin(ang), st[a, S_E], par[a, 13])


@njit(cache=True)
def check_inputs(mode, setp, fext):
    """0 if the tick's inputs are valid; 1 bad mode, 2 non-finite setpoint outside NEUTRAL, 3 bad f_ext."""
    for a in range(mode.shape[0]):
        if mode[a] < 0 or mode[a] > 2:
            return 1
        if mode[a] != NEUTRAL and not math.isfinite(setp[a]):
            return 2
        if not math.isfinite(fext[a]):
            return 3
    return 0


@njit(cache=True, inline="always")
def _row(phi, r, i, zi, zx, X, Xd, ref):
    """Row r of the exact LTI step [Φ | Γ] applied to (i, zi, zx, X, Ẋ; ref)."""
    return phi[r, 0] * i + phi[r, 1] * zi + phi[r, 2] * zx + phi[r, 3] * X + phi[r, 4] * Xd + phi[r, 5] * ref


@njit(cache=True)
def step_kernel(par, lti, st, rp, ph, mode, setp, fext, leak, supf, stuck, n_sub, dt, rec, do_rec):
    """Advance every actuator by one tick dt = n_sub sub-steps; ``st`` and ``rp`` are updated in place.

    ``ph``: the piston phases from ``init_pistons``. Per actuator, everything that does not change within
    the tick is computed once before the sub-step loop, by the same expression as before (same bits).
    """
    n = st.shape[0]
    h = dt / n_sub
    two_pi = 2.0 * math.pi
    for a in range(n):
        p = par[a]
        P_s = p[L_.P_S] * supf[a]
        C_d, rho, omega, n_p = p[L_.C_D], p[L_.RHO], p[L_.OMEGA], int(p[L_.N_P])
        K_f, k_s, X_lim, i_max, u_max = p[L_.K_F], p[L_.K_S], p[L_.X_LIM], p[L_.I_MAX], p[L_.U_MAX]
        K_px, K_dx, K_ix, K_pi, K_ii = p[L_.K_PX], p[L_.K_DX], p[L_.K_IX], p[L_.K_PI], p[L_.K_II]
        beta, C_lp = p[L_.BETA], p[L_.C_LP]
        k_geo = C_d * two_pi * p[L_.R_V] * math.sqrt(2.0 / rho)
        c_pcr = 0.5 * rho * (p[L_.RE_CR] * p[L_.NU] / (2.0 * C_d)) ** 2
        stiff_e = beta / p[L_.V_E]
        fill = min(1.0, max(0.0, p[L_.P_RP] * supf[a] / p[L_.P_FILL]))  # pistons fill with charge pressure
        lf = leak[a]
        md = mode[a]
        fx = _ftz(fext[a])
        is_stuck = stuck[a]
        if md == COIL_CURRENT:
            ref = _ftz(min(i_max, max(-i_max, setp[a])))
            phi = lti[a, 1]
        else:
            ref = 0.0 if md == NEUTRAL else _ftz(min(X_lim, max(-X_lim, setp[a])))
            phi = lti[a, 0]
        fc = follower_consts(
            p[L_.S_E], p[L_.M_E], p[L_.X_LK], p[L_.B_E], p[L_.K_STOP_E], p[L_.C_STOP_E], c_pcr
        )
        ph_a, rp_a = ph[a], rp[a]
        i_ff = k_s * ref / K_f  # the position loop's feed-forward current (ref is constant over the tick)
        c_half = math.cos(0.5 * omega * h)
        s_half = math.sin(0.5 * omega * h)

        i, zi, zx, X, Xd = st[a, S_I], st[a, S_ZI], st[a, S_ZX], st[a, S_X], st[a, S_XD]
        u = st[a, S_U]
        Pe1, Pe2, E, Ed = st[a, S_PE1], st[a, S_PE2], st[a, S_E], st[a, S_ED]
        th, dist, Y, Yd = st[a, S_TH], st[a, S_DIST], st[a, S_Y], st[a, S_YD]
        WA, WB = st[a, S_WA], st[a, S_WB]
        vpa, vpb = st[a, S_VPA], st[a, S_VPB]
        PA, PB = st[a, S_PA], st[a, S_PB]
        ch = chambers(WA, WB, Y, p)  # (V_A, V_B, P_A, ., void_A, P_B, ., void_B) at the sub-step's start
        qacc = 0.0
        istar = 0.0

        for j in range(n_sub):
            # 1. inner loop + coil + spool: exact LTI step unless a limit is active
            X0 = X
            istar = ref if md == COIL_CURRENT else i_ff + K_px * (ref - X) + K_ix * zx - K_dx * Xd
            u_now = K_pi * (istar - i) + K_ii * zi
            if (
                not is_stuck
                and abs(X) <= X_lim
                and abs(istar) <= i_max
                and abs(u_now) <= u_max
                and abs(K_ix * zx) <= i_max
            ):
                i1 = _row(phi, 0, i, zi, zx, X, Xd, ref)
                zi1 = _row(phi, 1, i, zi, zx, X, Xd, ref)
                zx1 = _row(phi, 2, i, zi, zx, X, Xd, ref)
                X1 = _row(phi, 3, i, zi, zx, X, Xd, ref)
                Xd1 = _row(phi, 4, i, zi, zx, X, Xd, ref)
                i, zi, X, Xd = i1, zi1, X1, Xd1
                zx = zx1 if (K_ix > 0.0 and md != COIL_CURRENT) else 0.0
                if md != COIL_CURRENT:
                    istar = i_ff + K_px * (ref - X) + K_ix * zx - K_dx * Xd
                u = K_pi * (istar - i) + K_ii * zi
            else:
                i, zi, zx, X, Xd, u, istar = fallback_step(i, zi, zx, X, Xd, md, ref, h, is_stuck, p)
            i, zi, zx, X, Xd = _ftz(i), _ftz(zi), _ftz(zx), _ftz(X), _ftz(Xd)
            u, istar = _ftz(u), _ftz(istar)
            # 2. micro-valve -> carriage follower
            E0 = E
            Pe1, Pe2, E, Ed = follower_step(
                Pe1, Pe2, E, Ed, X0, X, h, P_s, p[L_.S_E], p[L_.M_E], p[L_.E_MAX], stiff_e, p[L_.X_LK],
                p[L_.B_E], p[L_.K_STOP_E], p[L_.C_STOP_E], k_geo, c_pcr, fc,
            )  # fmt: skip
            E, Ed = _ftz(E), _ftz(Ed)
            # 3. pump
            vol1, vol2 = pump_volumes(th, omega, h, E, p[L_.R_B], p[L_.S_P], n_p, ph_a, c_half, s_half, rp_a)
            th += omega * h
            if th >= two_pi:
                th -= two_pi
            if E0 + E >= 0.0:
                qA = fill * vol2 / h - C_lp * PA
                qB = 0.0
            else:
                qA = 0.0
                qB = fill * vol1 / h - C_lp * PB
            # 4. distributor
            phiA0, phiB0 = return_openings(dist)
            dist = _ftz(distributor_step(dist, E, p[L_.E_DIST], p[L_.TAU_D], h))
            phiA1, phiB1 = return_openings(dist)
            # 5. cylinder
            WA, WB, Y, Yd = cylinder_step(WA, WB, Y, Yd, qA, qB, fx, phiA0, phiB0, phiA1, phiB1, lf, h, p, ch)
            Y, Yd = _ftz(Y), _ftz(Yd)
            ch = chambers(WA, WB, Y, p)
            PA, PB = ch[2], ch[5]
            vpa += h * qA
            vpb += h * qB
            qacc += h * (qA - qB)
            if do_rec:
                r = rec[j, a]
                r[0], r[1], r[2], r[3], r[4], r[5], r[6] = X, E, qA - qB, PA, PB, Y, Yd
                r[7], r[8], r[9], r[10], r[11], r[12] = i, u, Pe1, Pe2, Xd, Ed

        st[a, S_I], st[a, S_ZI], st[a, S_ZX], st[a, S_X], st[a, S_XD], st[a, S_U] = i, zi, zx, X, Xd, u
        st[a, S_PE1], st[a, S_PE2], st[a, S_E], st[a, S_ED] = Pe1, Pe2, E, Ed
        st[a, S_TH], st[a, S_DIST], st[a, S_Y], st[a, S_YD] = th, dist, Y, Yd
        st[a, S_WA], st[a, S_WB], st[a, S_PA], st[a, S_PB] = WA, WB, PA, PB
        st[a, S_QP] = qacc / dt
        st[a, S_PSUP] = P_s
        st[a, S_VOIDA], st[a, S_VOIDB], st[a, S_VPA], st[a, S_VPB] = ch[4], ch[7], vpa, vpb
        st[a, S_IREF], st[a, S_XREF] = istar, (X if md == COIL_CURRENT else ref)
