"""Compiled (numba) kernels of the closed loop.

Three concepts live here, each once:

- **FastRosco's control law** (:func:`rosco_member`): one ROSCO 2.10 call for one batch
  member, on plain arrays: the parameters ``P``, the modes and layout ``MI``, the filter
  coefficients ``FC``, the tables ``TB`` and the state ``S`` (one row per member).
  :class:`~dfsm_core.control.fast.FastRosco` parses the ``DISCON.IN``, discretizes the
  blocks, packs these arrays and calls :func:`rosco_step` (all members, one call); the fused
  engine loop calls :func:`rosco_member` directly. The module docstring of
  :mod:`dfsm_core.control.fast` documents the law; the arithmetic follows ROSCO's
  expressions operation by operation.
- **The discretized DFSM step** (:func:`_dfsm_advance`, :func:`_dfsm_outputs`,
  :func:`_dfsm_check`): exact (zero-order hold) discrete matrices on a grid of the
  scheduling wind, the nearest grid point per member, the scheduling low-pass and the
  failure check. :class:`~dfsm_core.simulate.DFSMPlant` uses them through
  :func:`dfsm_advance` and :func:`dfsm_outputs` (the generic engine loop), the fused loops
  through :func:`_plant_step`, so every path computes the same numbers.
- **Fused time loops**, run by :func:`dfsm_core.simulate.simulate` when the plant is a
  :class:`~dfsm_core.simulate.DFSMPlant` and the controller a FastRosco
  (:func:`run_dfsm_fast`) or the compiled ROSCO library (:func:`run_dfsm_discon`, which calls
  ``DISCON`` through a function pointer, :class:`DisconFunction`). Members are independent,
  so the loops run member by member over a window of steps (the member's state stays in
  cache); all state is in arrays, so a window can be resumed (progress reports).

Every function is compiled on first use and cached on disk (``cache=True``, in
``__pycache__`` beside this file or numba's cache folder): compiling them all takes about a
minute of CPU once per machine, numba version and change of this file; loading them from
the cache a fraction of a second. ``error_model="numpy"``: a division by zero gives inf/NaN
as in NumPy instead of raising.
"""
from __future__ import annotations

import math

import numba as nb
import numba.experimental.function_type  # noqa: F401 - lets compiled code take DisconFunction arguments
import numpy as np
from numba.core import types as _nbt

# No NRT (``_nrt=False``): the kernels allocate nothing (scratch arrays are passed in), and
# without it array arguments and views carry no atomic reference counting, which would
# otherwise dominate these few-nanosecond functions (numba issues #2345, #2350).
_JIT = dict(cache=True, nogil=True, error_model="numpy", _nrt=False)

_PI = math.pi
_EPS = float(np.finfo(float).eps)
_TWO_PI = 2.0 * math.pi
_C018 = 0.18**2
_Q_VM = 2.0**2 / 600.0

# ----------------------------------------------------------------------------- FastRosco layout
# float parameters P[...]
(P_DT, P_PC_REFSPD, P_PRC_R_SPEED, P_PRC_R_TORQUE, P_PRC_R_PITCH, P_PRC_MIN_PITCH, P_VS_TSROPT,
 P_WE_R, P_WE_G, P_VS_GENEFF, P_VS_RGN2K, P_VS_REFSPD, P_VS_MINOMSPD, P_PC_SWITCH, P_VS_MAXOMTQ,
 P_VS_MINOMTQ, P_SS_VSGAIN, P_SS_PCGAIN, P_VS_RTPWR, P_VS_MAXTQ, P_VS_RTTQ, P_VS_KP, P_VS_KI,
 P_VS_MINTQ, P_VS_ARSATTQ, P_VS_MAXRAT, P_PC_MAXPIT, P_PC_MINPIT, P_PC_MINRAT, P_PC_MAXRAT,
 P_PC_FINEPIT, P_FA_KI, P_FA_INTSAT, P_WE_GAMMA, P_WE_JTOT, P_WE_RHO, P_MAX_OP_PITCH) = range(37)
N_PARAMS = 37
# integer modes and layout MI[...]: the modes, then where things are in FC, TB and S
(M_LPF_TYPE, M_VS, M_VS_CONSTPWR, M_PC, M_SS, M_PRC, M_WE, M_PS, M_FL, M_TD, M_PA, M_MEASURED,
 M_NGEN, M_NTWR, M_FL_SCHED,
 M_NOTCH0, M_FLC0, M_FLC_ROWS,                   # FC rows: notches, floating low-pass (1 or n)
 M_GS0, M_GS_N, M_GS_ROWS, M_FL0, M_FL_N, M_FL_ROWS,  # TB rows and lengths of the tables
 M_PS0, M_PS_N, M_PRC0, M_PRC_N, M_FOP0, M_FOP_N,
 M_CPP, M_CPP_N, M_CPT, M_CPT_N, M_CPF, M_CPD,
 M_NS0, M_SIG0) = range(38)                      # S columns: notch states, internal signals
N_MODES = 38
# filters: coefficient rows FC[f] and state slots S[4 f : 4 f + 4] = (x1, x2, y1, y2); FC has
# N_FILTERS rows, then one per notch (generator speed, then tower top), then the floating
# low-pass of each of 1 or n members
(F_GEN, F_ROT, F_FL_LP, F_FL_HP, F_FA_HP, F_WE, F_HUB, F_TQ, F_PIT, F_VSREF, F_PRC, F_SS,
 F_PA) = range(13)
N_FILTERS = 13
# other state slots S[...]
(S_WE_VW, S_WE_VWI, S_WE_OP, S_SS_DW, S_GEN_TQ, S_LAST_TQ, S_PC_MINPIT, S_LAST_PWR, S_GEN_AR,
 S_GEN_BR, S_VS_STATE, S_PIT_ACT, S_PI_VS, S_PI_VS_BR, S_PI_PC, S_PI_FA, S_PI_FL, S_RL_TQ,
 S_RL_PCT, S_RL_PIT, S_RL_ACT, S_OM_R, S_V_T, S_V_M, S_V_H, S_XH, _S_XH1, _S_XH2, S_P,
 ) = range(4 * N_FILTERS, 4 * N_FILTERS + 29)
S_K = S_P + 9
S_TMP = S_K + 3              # 18 scratch slots of the extended Kalman filter
# last table cells found (the lookups start there: the signals move slowly)
(S_G_FOP, S_G_GS, S_G_PS, S_G_FL, S_G_PRC, S_G_CPP, S_G_CPT0, S_G_CPT1) = range(S_TMP + 18, S_TMP + 26)
N_STATE = S_TMP + 26          # then 4 per notch (MI[M_NS0]) and the signals (MI[M_SIG0])
#: internal signals of the last call, columns MI[M_SIG0]... of the state (FastRosco.internals)
SIGNALS = ("gen_speed_f", "pitch_f", "pc_kp", "pc_ki", "pc_ref_speed", "vs_ref_speed", "ss_del_omega",
           "wind_estimate", "wind_estimate_f", "min_pitch", "fl_pitch", "pitch_pi", "gen_torque", "vs_state")
N_SIG = len(SIGNALS)
#: rows of the measurement block ``vals`` FastRosco reads
MEAS_ROWS = ("time", "gen_speed", "rot_speed", "pitch", "wind", "gen_power", "tt_acc", "nac_rot_acc")


# ----------------------------------------------------------------------------- scalar helpers
# The small helpers called per step are inlined into their callers (numba IR); the control
# law (rosco_member) is compiled once and called by rosco_step and the fused loop. Helpers
# index 2-D arrays by row rather than taking row views.
_INLINE = dict(inline="always", **_JIT)


@nb.njit(**_INLINE)
def _fmax(a, b):
    """``np.maximum`` on scalars (NaN propagates)."""
    if a >= b or a != a:
        return a
    return b


@nb.njit(**_INLINE)
def _fmin(a, b):
    """``np.minimum`` on scalars (NaN propagates)."""
    if a <= b or a != a:
        return a
    return b


@nb.njit(**_INLINE)
def _sat(x, lo, hi):
    """ROSCO ``saturate``: ``min(max(x, lo), hi)`` (``hi`` wins if the limits cross)."""
    return _fmin(_fmax(x, lo), hi)


@nb.njit(**_INLINE)
def _bracket(T, r, lo, hi, x):
    """Largest ``j`` in ``[lo, hi)`` with ``T[r, j] <= x``, given ``T[r, lo] <= x < T[r, hi]``."""
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if T[r, mid] <= x:
            lo = mid
        else:
            hi = mid
    return lo


@nb.njit(**_INLINE)
def _guessed_cell(T, r, n, x, S, i, slot):
    """Cell of ``T[r, 0] <= x < T[r, n - 1]``: the member's last cell ``S[i, slot]`` or a
    neighbour when they hold ``x`` (the usual case), else a bisection; the cell is stored back.

    ``slot < 0``: no guess. The cell is unique (strictly increasing axis), so the guess
    changes only the cost, never the result.
    """
    if slot >= 0:
        g = int(S[i, slot])
        if 0 <= g < n - 1 and T[r, g] <= x:
            if x < T[r, g + 1]:
                return g
            if g + 2 < n and x < T[r, g + 2]:
                S[i, slot] = g + 1
                return g + 1
        elif 1 <= g < n and T[r, g - 1] <= x < T[r, g]:
            S[i, slot] = g - 1
            return g - 1
    j = _bracket(T, r, 0, n - 1, x)
    if slot >= 0:
        S[i, slot] = j
    return j


@nb.njit(**_INLINE)
def _interp_cell(x, T, rx, n, S, i, slot):
    """Cell of ``np.interp`` for ``x`` in the abscissae ``T[rx, :n]``: ``-1`` left of the table,
    else the largest ``j`` with ``T[rx, j] <= x`` (``n - 1`` right of it); 0 for NaN."""
    if x < T[rx, 0]:
        return -1
    if x >= T[rx, n - 1]:
        return n - 1
    if x != x:
        return 0
    return _guessed_cell(T, rx, n, x, S, i, slot)


@nb.njit(**_INLINE)
def _interp_at(x, j, T, rx, ry, n):
    """``np.interp(x, T[rx, :n], T[ry, :n])`` given the cell ``j`` of :func:`_interp_cell`
    (NaN gives NaN)."""
    if x != x:
        return x
    if j < 0:
        return T[ry, 0]
    if j >= n - 1 or T[rx, j] == x:
        return T[ry, j]
    slope = (T[ry, j + 1] - T[ry, j]) / (T[rx, j + 1] - T[rx, j])
    res = slope * (x - T[rx, j]) + T[ry, j]
    if res != res:
        res = slope * (x - T[rx, j + 1]) + T[ry, j + 1]
        if res != res and T[ry, j] == T[ry, j + 1]:
            res = T[ry, j]
    return res


@nb.njit(**_INLINE)
def _interp(x, T, rx, ry, n, S, i, slot):
    """``np.interp(x, T[rx, :n], T[ry, :n])`` for a scalar ``x`` (same arithmetic, same result)."""
    if n == 1:
        return T[ry, 0]
    return _interp_at(x, _interp_cell(x, T, rx, n, S, i, slot), T, rx, ry, n)


@nb.njit(**_JIT)
def interp_array(x, T, out):
    """``out[:] = np.interp(x, T[0], T[1])`` (1-D ``x``)."""
    for i in range(x.shape[0]):
        out[i] = _interp(x[i], T, 0, 1, T.shape[1], T, 0, -1)  # no cell guess


@nb.njit(**_INLINE)
def _cell(T, r, n, v, S, i, slot):
    """Cell of the clamped ``v`` on the table axis ``T[r, :n]``: ``T[r, j] <= v``, ``j <= n - 2``."""
    if v >= T[r, n - 1] or v != v:
        return n - 2
    return _guessed_cell(T, r, n, v, S, i, slot)


@nb.njit(**_INLINE)
def _cp_pitch(pitch, TB, MI, S, i):
    """Pitch cell ``(j, weight)`` of the clamped bilinear ``Cp`` lookup."""
    r = MI[M_CPP]
    n_p = MI[M_CPP_N]
    xq = _fmin(_fmax(pitch, TB[r, 0]), TB[r, n_p - 1])
    j = _cell(TB, r, n_p, xq, S, i, S_G_CPP)
    x0 = TB[r, j]
    return j, (xq - x0) / (TB[r, j + 1] - x0)


@nb.njit(**_INLINE)
def _cp_at(j, wx, tsr, TB, MI, S, i, slot):
    """``Cp(tsr, pitch)`` (ROSCO ``interp2d``, clamped bilinear) given the pitch cell ``j, wx``.

    The table is ``TB[MI[M_CPF]]`` (values, flattened ``(n_tsr, n_pitch)``) with
    ``TB[MI[M_CPD]]`` (their differences along pitch).
    """
    n_p = MI[M_CPP_N]
    r = MI[M_CPT]
    n_t = MI[M_CPT_N]
    yq = _fmin(_fmax(tsr, TB[r, 0]), TB[r, n_t - 1])
    m = _cell(TB, r, n_t, yq, S, i, slot)
    y0 = TB[r, m]
    wy = (yq - y0) / (TB[r, m + 1] - y0)
    f = MI[M_CPF]
    d = MI[M_CPD]
    k = m * n_p + j
    lo = TB[f, k] + wx * TB[d, k]
    k = k + n_p
    hi = TB[f, k] + wx * TB[d, k]
    return lo + wy * (hi - lo)


# ----------------------------------------------------------------------------- blocks (Tustin)
# State of filter f of member i: S[i, 4 f : 4 f + 4] = (x1, x2, y1, y2); coefficients C[r].
@nb.njit(**_INLINE)
def _lpf1(S, i, o, C, r, u, first):
    """1st-order low-pass ``w/(s + w)``; coefficients ``(1/(2 + wT), wT - 2, wT)``."""
    if first:
        S[i, o] = u
        S[i, o + 2] = u
    y = C[r, 0] * (-C[r, 1] * S[i, o + 2] + C[r, 2] * u + C[r, 2] * S[i, o])
    S[i, o] = u
    S[i, o + 2] = y
    return y


@nb.njit(**_INLINE)
def _lpf2(S, i, o, C, r, u, first):
    """2nd-order low-pass; coefficients ``(1/a2, a1, a0, b2, b1, b0)``."""
    if first:
        S[i, o] = u
        S[i, o + 1] = u
        S[i, o + 2] = u
        S[i, o + 3] = u
    y = C[r, 0] * (C[r, 3] * u + C[r, 4] * S[i, o] + C[r, 5] * S[i, o + 1] - C[r, 1] * S[i, o + 2]
                   - C[r, 2] * S[i, o + 3])
    S[i, o + 1] = S[i, o]
    S[i, o] = u
    S[i, o + 3] = S[i, o + 2]
    S[i, o + 2] = y
    return y


@nb.njit(**_INLINE)
def _lpf(S, i, o, C, r, u, first, order):
    if order == 1:
        return _lpf1(S, i, o, C, r, u, first)
    return _lpf2(S, i, o, C, r, u, first)


@nb.njit(**_INLINE)
def _hpf(S, i, o, C, r, u, first):
    """1st-order high-pass ``s/(s + w)``; coefficients ``(K/(w + K), (w - K)/(w + K))``."""
    if first:
        S[i, o] = u
        S[i, o + 2] = u
    y = C[r, 0] * u - C[r, 0] * S[i, o] - C[r, 1] * S[i, o + 2]
    S[i, o] = u
    S[i, o + 2] = y
    return y


@nb.njit(**_INLINE)
def _notch(S, i, o, C, r, u, first):
    """Notch; state ``S[i, o : o + 4] = (x1, x2, y1, y2)``, coefficients ``C[r] = (b2, b1, b0, a1, a0)``."""
    if first:
        for a in range(4):
            S[i, o + a] = u
    y = C[r, 0] * u + C[r, 1] * S[i, o] + C[r, 2] * S[i, o + 1] - C[r, 3] * S[i, o + 2] - C[r, 4] * S[i, o + 3]
    S[i, o + 1] = S[i, o]
    S[i, o] = u
    S[i, o + 3] = S[i, o + 2]
    S[i, o + 2] = y
    return y


@nb.njit(**_INLINE)
def _pi(S, i, o, dt, err, kp, ki, lo, hi, i0, first):
    """PI with integrator and output clamped to ``[lo, hi]``; the first call returns ``i0``."""
    if first:
        S[i, o] = i0
        return i0
    v = _sat(S[i, o] + dt * ki * err, lo, hi)
    S[i, o] = v
    return _sat(kp * err + v, lo, hi)


@nb.njit(**_INLINE)
def _ratelimit(S, i, o, dt, u, lo, hi, first, reset):
    """Rate limiter; an unsaturated input passes exactly; the first call returns ``reset``."""
    if first:
        S[i, o] = reset
        return reset
    last = S[i, o]
    rate = (u - last) / dt
    r = _sat(rate, lo, hi)
    y = u if r == rate else last + r * dt
    S[i, o] = y
    return y


@nb.njit(**_INLINE)
def _aero_torque(vw, rot_speed, cp, rho, radius):
    """ROSCO ``AeroDynTorque`` with wind estimate ``vw`` [N m]."""
    tq = 0.5 * (rho * (_PI * radius**2)) * (vw * vw * vw / rot_speed) * cp
    return _fmax(tq, 0.0)


# ----------------------------------------------------------------------------- wind estimators
@nb.njit(**_INLINE)
def _ekf(S, i, restart, active, inp_speed, inp_pitch, inp_torque, hub_f, hub_wind, P, MI, TB):
    """ROSCO's extended Kalman filter (rotor speed, turbulent and mean wind); sets ``WE_Vw``."""
    if active and restart:
        i_vm = _fmax(hub_f, 3.0)
        S[i, S_OM_R] = inp_speed
        S[i, S_V_T] = 0.0
        S[i, S_V_M] = i_vm
        S[i, S_V_H] = i_vm
        S[i, S_XH] = inp_speed
        S[i, S_XH + 1] = 0.0
        S[i, S_XH + 2] = i_vm
        for a in range(9):
            S[i, S_P + a] = 0.0
        S[i, S_P + 0] = 0.01
        S[i, S_P + 4] = 0.01
        S[i, S_P + 8] = 1.0
        for a in range(3):
            S[i, S_K + a] = 0.0
    elif active:
        dt = P[P_DT]
        R = P[P_WE_R]
        L = 6.0 * R
        r_m = 0.02
        om0 = S[i, S_OM_R]
        vt0 = S[i, S_V_T]
        vm0 = S[i, S_V_M]
        vh0 = S[i, S_V_H]
        vw = S[i, S_WE_VW]
        a_op = _interp(vh0, TB, MI[M_FOP0], MI[M_FOP0] + 1, MI[M_FOP_N], S, i, S_G_FOP)
        lam0 = _fmax(inp_speed, _EPS) * R / vh0
        lam1 = inp_speed * R / _fmax(vw, _EPS)
        jp, wp = _cp_pitch(inp_pitch, TB, MI, S, i)
        cp_op = _fmax(0.0, _cp_at(jp, wp, lam0, TB, MI, S, i, S_G_CPT0))
        tau_r = _aero_torque(vw, inp_speed, _cp_at(jp, wp, lam1, TB, MI, S, i, S_G_CPT1), P[P_WE_RHO], R)
        jtot = P[P_WE_JTOT]
        f12 = 1.0 / (2.0 * jtot) * P[P_WE_RHO] * _PI * R**2 * (1.0 / om0) * 3.0 * cp_op * vh0**2
        f22 = -_PI * vm0 / (2.0 * L)
        f23 = -_PI * vt0 / (2.0 * L)
        # F P with F = [[a_op, f12, f12], [0, f22, f23], [0, 0, 0]] into the scratch slots
        fp = S_TMP
        pn = S_TMP + 9
        for b in range(3):
            S[i, fp + b] = a_op * S[i, S_P + b] + f12 * S[i, S_P + 3 + b] + f12 * S[i, S_P + 6 + b]
            S[i, fp + 3 + b] = f22 * S[i, S_P + 3 + b] + f23 * S[i, S_P + 6 + b]
            S[i, fp + 6 + b] = 0.0
        # P + dt (F P + (F P)^T + Q - K r_m K^T)
        for a in range(3):
            for b in range(3):
                m = S[i, fp + 3 * a + b] + S[i, fp + 3 * b + a]
                if a == b:
                    if a == 0:
                        m += 0.00001
                    elif a == 1:
                        m += (_PI * (vm0 * vm0 * vm0) * _C018) / L
                    else:
                        m += _Q_VM
                S[i, pn + 3 * a + b] = S[i, S_P + 3 * a + b] + dt * (m - (S[i, S_K + a] * r_m) * S[i, S_K + b])
        xh0 = S[i, S_XH] + dt * (1.0 / jtot * (tau_r - P[P_WE_G] * inp_torque))
        xh1 = S[i, S_XH + 1] + dt * (-(_PI * vm0 / (2.0 * L)) * vt0)
        xh2 = S[i, S_XH + 2]
        # measurement update, H = [1, 0, 0]
        den = S[i, pn] + r_m
        k0 = S[i, pn] / den
        k1 = S[i, pn + 3] / den
        k2 = S[i, pn + 6] / den
        innov = inp_speed - om0
        xh0 = xh0 + k0 * innov
        xh1 = xh1 + k1 * innov
        xh2 = xh2 + k2 * innov
        for b in range(3):
            p0b = S[i, pn + b]
            S[i, S_P + b] = p0b - k0 * p0b
            S[i, S_P + 3 + b] = S[i, pn + 3 + b] - k1 * p0b
            S[i, S_P + 6 + b] = S[i, pn + 6 + b] - k2 * p0b
        S[i, S_K] = k0
        S[i, S_K + 1] = k1
        S[i, S_K + 2] = k2
        S[i, S_XH] = xh0
        S[i, S_XH + 1] = xh1
        S[i, S_XH + 2] = xh2
        om_r = _fmax(xh0, _EPS)
        v_t = xh1
        v_m = xh2
        v_h = v_t + v_m
        if v_h != v_h:
            om_r = inp_speed
            v_t = 0.0
            v_m = hub_wind
            v_h = hub_wind
        S[i, S_OM_R] = om_r
        S[i, S_V_T] = v_t
        S[i, S_V_M] = v_m
        S[i, S_V_H] = v_h
    S[i, S_WE_VW] = S[i, S_V_M] + S[i, S_V_T] if active else hub_f


@nb.njit(**_INLINE)
def _wind_speed_estimator(S, i, first, rot_f, bl_pitch, last_tq_f, hub_wind, P, MI, FC, TB):
    dt = P[P_DT]
    we_mode = MI[M_WE]
    min_spd = 0.25 * P[P_VS_MINOMSPD] / P[P_WE_G]
    inp_speed = min_spd + _EPS if rot_f < min_spd else rot_f
    inp_pitch = _sat(bl_pitch, P[P_PC_MINPIT], P[P_MAX_OP_PITCH])
    min_tq = 0.0001 * P[P_VS_RTTQ]
    inp_torque = min_tq if last_tq_f < min_tq else last_tq_f
    op_last = S[i, S_WE_OP] != 0.0
    op = not ((inp_pitch != bl_pitch) or (inp_torque != last_tq_f) or (inp_speed != rot_f))
    S[i, S_WE_OP] = 1.0 if op else 0.0
    if first:
        restart = True
    elif we_mode > 0:
        restart = op != op_last
    else:
        restart = False
    # filtered hub wind, re-initialised at the previous estimate on (re)starts
    o = 4 * F_HUB
    if restart:
        S[i, o] = S[i, S_WE_VW]
        S[i, o + 2] = S[i, S_WE_VW]
    hub_f = _lpf1(S, i, o, FC, F_HUB, hub_wind, False)  # cos(NacVaneF) = 1
    if we_mode == 1:
        vw = S[i, S_WE_VW]
        R = P[P_WE_R]
        jp, wp = _cp_pitch(bl_pitch, TB, MI, S, i)
        cp = _cp_at(jp, wp, rot_f * R / _fmax(vw, _EPS), TB, MI, S, i, S_G_CPT0)
        tau_r = _aero_torque(vw, rot_f, cp, P[P_WE_RHO], R)
        vwi_dot = P[P_WE_GAMMA] / P[P_WE_JTOT] * (S[i, S_LAST_TQ] * P[P_WE_G] - tau_r)
        if op:
            vwi = S[i, S_WE_VWI] + vwi_dot * dt
            S[i, S_WE_VWI] = vwi
            S[i, S_WE_VW] = vwi + P[P_WE_GAMMA] * rot_f
        else:
            S[i, S_WE_VW] = hub_f
    elif we_mode == 2:
        _ekf(S, i, restart, op, inp_speed, inp_pitch, inp_torque, hub_f, hub_wind, P, MI, TB)
    else:
        S[i, S_WE_VW] = hub_f


# ----------------------------------------------------------------------------- the control law
@nb.njit(**_JIT)
def rosco_member(first, time, gen_speed, rot_speed, pitch_meas, hub_wind, gen_pwr, tt_acc, nac_racc,
                 P, MI, FC, TB, S, i):
    """One ROSCO 2.10 call (``DISCON.F90`` order) for member ``i``; returns ``(torque, pitch)``.

    ``P`` the parameters (``P_*``), ``MI`` the modes and the layout (``M_*``), ``FC`` the
    filter coefficients (one row per filter, notch and floating low-pass), ``TB`` the tables
    (one per row, lengths in ``MI``; the pitch gain schedule ``(angles, kp, ki)`` and
    ``Fl_Kp`` may have a row per member), ``S[i]`` the member's state (layout ``S_*``,
    filters first, then the notch states and the internal signals :data:`SIGNALS`).
    """
    dt = P[P_DT]
    rf = MI[M_FLC0] + (i if MI[M_FLC_ROWS] > 1 else 0)
    rg = MI[M_GS0] + 3 * (i if MI[M_GS_ROWS] > 1 else 0)
    rk = MI[M_FL0] + 1 + (i if MI[M_FL_ROWS] > 1 else 0)
    ns0 = MI[M_NS0]
    sg = MI[M_SIG0]
    vsm = MI[M_VS]
    # ---- ReadAvrSWAP: pitch feedback is the previous (actuated) command after the first call
    bl_pitch = pitch_meas if first else S[i, S_PIT_ACT]

    # ---- SetParameters (first call)
    if first:
        S[i, S_WE_VW] = hub_wind
        S[i, S_WE_VWI] = hub_wind - P[P_WE_GAMMA] * rot_speed
        S[i, S_WE_OP] = 1.0
        S[i, S_SS_DW] = 0.0
        if gen_speed > 0.98 * P[P_PC_REFSPD]:
            gen_tq0 = P[P_VS_RTTQ]
        else:
            gen_tq0 = _fmin(P[P_VS_RTTQ], P[P_VS_RGN2K] * gen_speed * gen_speed)
        S[i, S_GEN_TQ] = gen_tq0
        S[i, S_LAST_TQ] = gen_tq0
        gen_pwr = gen_tq0 * gen_speed * P[P_VS_GENEFF]
        S[i, S_PC_MINPIT] = 0.0     # ROSCO's zero-initialised LocalVar%PC_MinPit
        S[i, S_LAST_PWR] = 0.0      # LocalVar%VS_LastGenPwr
        S[i, S_GEN_AR] = 0.0
        S[i, S_GEN_BR] = 0.0
        S[i, S_VS_STATE] = 0.0
        for a in range(S_OM_R, N_STATE):  # the estimator's states
            S[i, a] = 0.0

    # ---- PreFilterMeasuredSignals
    order = MI[M_LPF_TYPE]
    gen_f = _lpf(S, i, 4 * F_GEN, FC, F_GEN, gen_speed, first, order)
    rot_f = _lpf(S, i, 4 * F_ROT, FC, F_GEN, rot_speed, first, order)
    n_gen = MI[M_NGEN]
    for j in range(n_gen):
        gen_f = _notch(S, i, ns0 + 4 * j, FC, MI[M_NOTCH0] + j, gen_f, first)
    if first and time == 0.0:  # ROSCO forces the accelerations to 0 at its first call at t = 0
        nac_racc = 0.0
        tt_acc = 0.0
    fl_mode = MI[M_FL]
    fl_acc_f = 0.0
    if fl_mode > 0:
        fl_acc_f = _lpf2(S, i, 4 * F_FL_LP, FC, rf, nac_racc if fl_mode == 2 else tt_acc, first)
        fl_acc_f = _hpf(S, i, 4 * F_FL_HP, FC, F_FL_HP, fl_acc_f, first)
        for j in range(n_gen, n_gen + MI[M_NTWR]):
            fl_acc_f = _notch(S, i, ns0 + 4 * j, FC, MI[M_NOTCH0] + j, fl_acc_f, first)
    fa_hpf = 0.0
    if MI[M_TD] > 0:
        fa_hpf = _hpf(S, i, 4 * F_FA_HP, FC, F_FA_HP, tt_acc, first)
    we_vw_f = _lpf1(S, i, 4 * F_WE, FC, F_WE, S[i, S_WE_VW], first)
    last_tq_f = _lpf2(S, i, 4 * F_TQ, FC, F_TQ, S[i, S_LAST_TQ], first)
    pit_f = _lpf2(S, i, 4 * F_PIT, FC, F_PIT, bl_pitch, first)

    # ---- WindSpeedEstimator
    if MI[M_MEASURED] != 0:
        S[i, S_WE_VW] = hub_wind
    else:
        _wind_speed_estimator(S, i, first, rot_f, bl_pitch, last_tq_f, hub_wind, P, MI, FC, TB)
    we_vw = S[i, S_WE_VW]

    # ---- PowerControlSetpoints / ComputeVariablesSetpoints
    pc_ref = P[P_PC_REFSPD] * P[P_PRC_R_SPEED]
    prc_wse_f = 0.0
    if MI[M_PRC] == 1:
        prc_wse_f = _lpf1(S, i, 4 * F_PRC, FC, F_PRC, we_vw, first)
        pc_ref = _interp(prc_wse_f, TB, MI[M_PRC0], MI[M_PRC0] + 1, MI[M_PRC_N], S, i, S_G_PRC)
    ss_dw = S[i, S_SS_DW]
    if ss_dw < 0:
        pc_ref = pc_ref - ss_dw
    pc_err = pc_ref - gen_f
    if vsm == 2:
        vs_ref_tsr = (P[P_VS_TSROPT] * we_vw / P[P_WE_R]) * P[P_WE_G]
    elif vsm == 3:
        vs_ref_tsr = (_fmax(gen_pwr, 0.0) / P[P_VS_GENEFF] / P[P_VS_RGN2K]) ** (1.0 / 3.0)
    elif vsm == 4:
        vs_ref_tsr = math.sqrt(_fmax(S[i, S_GEN_TQ], 0.0) / P[P_VS_RGN2K])
    else:
        vs_ref_tsr = P[P_VS_REFSPD]
    vs_ref = _lpf1(S, i, 4 * F_VSREF, FC, F_VSREF, vs_ref_tsr, first) if vsm >= 2 else vs_ref_tsr
    vs_ref = _sat(vs_ref, P[P_VS_MINOMSPD], P[P_VS_REFSPD] * P[P_PRC_R_SPEED])
    if MI[M_PRC] == 1:
        vs_ref = _interp(prc_wse_f, TB, MI[M_PRC0], MI[M_PRC0] + 1, MI[M_PRC_N], S, i, S_G_PRC)
    if ss_dw > 0:
        vs_ref = vs_ref - ss_dw
    vs_ref = _fmax(vs_ref, P[P_VS_MINOMSPD])
    vs_err = vs_ref - gen_f
    vs_err_br = P[P_VS_MINOMSPD] - gen_f
    pc_minpit = S[i, S_PC_MINPIT]
    rgn3_pitch = pc_minpit + P[P_PC_SWITCH]

    # ---- StateMachine (torque regions matter for VS_ControlMode 1 only)
    if vsm == 1:
        r3 = 5.0 if MI[M_VS_CONSTPWR] == 1 else 4.0
        if first:
            S[i, S_VS_STATE] = r3 if bl_pitch >= rgn3_pitch else 2.0
        elif bl_pitch >= rgn3_pitch:
            S[i, S_VS_STATE] = r3
        elif S[i, S_GEN_AR] >= P[P_VS_MAXOMTQ] * 1.01:
            S[i, S_VS_STATE] = 3.0
        elif gen_f < P[P_VS_REFSPD] and S[i, S_GEN_BR] >= P[P_VS_MINOMTQ]:
            S[i, S_VS_STATE] = 2.0
        elif S[i, S_GEN_BR] < P[P_VS_MINOMTQ]:
            S[i, S_VS_STATE] = 1.0
        else:
            S[i, S_VS_STATE] = 0.0

    # ---- SetpointSmoother
    if MI[M_SS] == 1:
        r_total = P[P_PRC_R_SPEED] * P[P_PRC_R_TORQUE] * P[P_PRC_R_PITCH]
        del_omega = ((bl_pitch - pc_minpit) / 0.524) * P[P_SS_VSGAIN] \
            - (P[P_VS_RTPWR] * r_total - S[i, S_LAST_PWR]) / P[P_VS_RTPWR] * P[P_SS_PCGAIN]
        S[i, S_SS_DW] = _lpf1(S, i, 4 * F_SS, FC, F_SS, del_omega * P[P_PC_REFSPD], first)

    # ---- VariableSpeedControl
    const_pwr_tq = (P[P_VS_RTPWR] / P[P_VS_GENEFF]) / gen_f * P[P_PRC_R_TORQUE]
    if MI[M_VS_CONSTPWR] == 1:
        vs_max_tq = _fmin(const_pwr_tq, P[P_VS_MAXTQ])
    else:
        vs_max_tq = P[P_VS_RTTQ] * P[P_PRC_R_TORQUE]
    if vsm >= 2:
        gen_tq = _pi(S, i, S_PI_VS, dt, vs_err, P[P_VS_KP], P[P_VS_KI], P[P_VS_MINTQ], vs_max_tq, S[i, S_LAST_TQ],
                     first)
    elif vsm == 1:
        gen_ar = _pi(S, i, S_PI_VS, dt, vs_err, P[P_VS_KP], P[P_VS_KI], P[P_VS_MAXOMTQ], P[P_VS_ARSATTQ],
                     P[P_VS_MAXOMTQ], first)
        gen_br = _pi(S, i, S_PI_VS_BR, dt, vs_err_br, P[P_VS_KP], P[P_VS_KI], P[P_VS_MINTQ], P[P_VS_MINOMTQ],
                     P[P_VS_MINOMTQ], first)
        S[i, S_GEN_AR] = gen_ar
        S[i, S_GEN_BR] = gen_br
        st = S[i, S_VS_STATE]
        if st == 1.0:
            gen_tq = gen_br
        elif st == 2.0:
            gen_tq = P[P_VS_RGN2K] * gen_f * gen_f
        elif st == 3.0:
            gen_tq = gen_ar
        elif st == 4.0:
            gen_tq = P[P_VS_RTTQ]
        elif st == 5.0:
            gen_tq = const_pwr_tq
        else:
            gen_tq = S[i, S_GEN_TQ]
    else:
        gen_tq = 0.0
    gen_tq = _sat(gen_tq, P[P_VS_MINTQ], _fmin(P[P_VS_MAXTQ], vs_max_tq))
    gen_tq = _ratelimit(S, i, S_RL_TQ, dt, gen_tq, -P[P_VS_MAXRAT], P[P_VS_MAXRAT], first, gen_tq)
    S[i, S_GEN_TQ] = gen_tq
    S[i, S_LAST_TQ] = gen_tq
    S[i, S_LAST_PWR] = gen_pwr
    torque_cmd = _fmax(0.0, gen_tq)

    # ---- PitchControl
    fl_pit = 0.0
    if MI[M_PC] > 0:
        n_gs = MI[M_GS_N]
        if n_gs == 1:
            kp = TB[rg + 1, 0]
            ki = TB[rg + 2, 0]
        else:
            j = _interp_cell(pit_f, TB, rg, n_gs, S, i, S_G_GS)
            kp = _interp_at(pit_f, j, TB, rg, rg + 1, n_gs)
            ki = _interp_at(pit_f, j, TB, rg, rg + 2, n_gs)
        pit_pi = _pi(S, i, S_PI_PC, dt, pc_err, kp, ki, pc_minpit, P[P_PC_MAXPIT], bl_pitch, first)
        fa_pit = 0.0
        if MI[M_TD] > 0:
            fa_pit = _pi(S, i, S_PI_FA, dt, fa_hpf, 0.0, P[P_FA_KI], -P[P_FA_INTSAT], P[P_FA_INTSAT], 0.0, first)
        if MI[M_PS] > 0:
            ps_min = _interp(we_vw_f, TB, MI[M_PS0], MI[M_PS0] + 1, MI[M_PS_N], S, i, S_G_PS)
            min_pit = _fmax(_fmax(ps_min, P[P_PRC_MIN_PITCH]), P[P_PC_FINEPIT])
        else:
            min_pit = P[P_PC_FINEPIT]
        S[i, S_PC_MINPIT] = min_pit
        pit_t = pit_pi
        if fl_mode > 0:
            kp_fl = _interp(we_vw_f, TB, MI[M_FL0], rk, MI[M_FL_N], S, i, S_G_FL) if MI[M_FL_SCHED] != 0 \
                else TB[rk, 0]
            vel = _pi(S, i, S_PI_FL, dt, fl_acc_f, 0.0, 1.0, -100.0, 100.0, 0.0, first)
            fl_pit = (0.0 - vel) * kp_fl
            pit_t = pit_t + fl_pit
        pit_t = _sat(pit_t, min_pit, P[P_PC_MAXPIT])
        pit_t = _ratelimit(S, i, S_RL_PCT, dt, pit_t, P[P_PC_MINRAT], P[P_PC_MAXRAT], first, bl_pitch)
        pit_com = _sat(pit_t + fa_pit, min_pit, P[P_PC_MAXPIT])
        pit_com = _ratelimit(S, i, S_RL_PIT, dt, pit_com, P[P_PC_MINRAT], P[P_PC_MAXRAT], first, bl_pitch)
        pa = MI[M_PA]
        pit_act = _lpf(S, i, 4 * F_PA, FC, F_PA, pit_com, first, pa) if pa > 0 else pit_com
        pit_act = _sat(pit_act, P[P_PC_MINPIT], P[P_PC_MAXPIT])
        pit_act = _ratelimit(S, i, S_RL_ACT, dt, pit_act, P[P_PC_MINRAT], P[P_PC_MAXRAT], first, bl_pitch)
    else:
        kp = 0.0
        ki = 0.0
        pit_pi = 0.0
        min_pit = P[P_PC_FINEPIT]
        pit_act = P[P_PC_FINEPIT]
    S[i, S_PIT_ACT] = pit_act

    S[i, sg] = gen_f
    S[i, sg + 1] = pit_f
    S[i, sg + 2] = kp
    S[i, sg + 3] = ki
    S[i, sg + 4] = pc_ref
    S[i, sg + 5] = vs_ref
    S[i, sg + 6] = S[i, S_SS_DW]
    S[i, sg + 7] = we_vw
    S[i, sg + 8] = we_vw_f
    S[i, sg + 9] = min_pit
    S[i, sg + 10] = fl_pit
    S[i, sg + 11] = pit_pi
    S[i, sg + 12] = gen_tq
    S[i, sg + 13] = S[i, S_VS_STATE]
    return torque_cmd, pit_act


@nb.njit(**_INLINE)
def _rows(n_rows, i):
    """Row of member ``i`` in an array with one row for all members or one per member."""
    return i if n_rows > 1 else 0


@nb.njit(**_JIT)
def rosco_step(first, vals, P, MI, FC, TB, S, out):
    """One call of every member: ``vals`` rows :data:`MEAS_ROWS`, ``out[0]`` torque, ``out[1]`` pitch."""
    for i in range(vals.shape[1]):
        tq, pt = rosco_member(first, vals[0, i], vals[1, i], vals[2, i], vals[3, i], vals[4, i], vals[5, i],
                              vals[6, i], vals[7, i], P, MI, FC, TB, S, i)
        out[0, i] = tq
        out[1, i] = pt


# ----------------------------------------------------------------------------- DFSM plant
#: kinds of plant signals (DFSMPlant output table): model output row, state row, the wind
#: the plant is driven with, wave, applied torque, applied pitch, rotor speed (generator
#: speed / gearbox ratio)
K_Y, K_X, K_WIND, K_WAVE, K_TQ, K_PT, K_ROT = range(7)
#: codes of the plant failure check
OK, NOT_FINITE, OVERSPEED = 0, 1, 2


@nb.njit(**_INLINE)
def _nearest(s, g0, h, ng):
    """Nearest scheduling-grid point (``rint``, clamped); NaN gives the first."""
    if ng == 1:
        return 0
    v = np.rint((s - g0) / h)
    if v != v or v < 0.0:
        return 0
    if v > ng - 1:
        return ng - 1
    return int(v)


@nb.njit(**_INLINE)
def _fill_z(z, X, i, wind, wave, tq, pt, usrc):
    """``z = [x; u; 1]`` with ``x = X[i]``, ``u = [wind, inputs[1:]]`` (``usrc``: 0 torque, 1 pitch, 2 wave)."""
    nx = X.shape[1]
    for r in range(nx):
        z[r] = X[i, r]
    z[nx] = wind
    for j in range(usrc.shape[0]):
        c = usrc[j]
        z[nx + 1 + j] = tq if c == 0 else (pt if c == 1 else wave)
    z[z.shape[0] - 1] = 1.0


@nb.njit(**_INLINE)
def _matvec(MT, g, z, OUT, i):
    """``OUT[i] = M_g z`` with ``MT[g] = M_g^T`` (``(n_z, n_out)``: vectorized over the rows).

    Four columns per pass: a pass over the rows costs more than its few multiply-adds.
    """
    m = OUT.shape[1]
    nz = z.shape[0]
    z0 = z[0]
    for r in range(m):
        OUT[i, r] = MT[g, 0, r] * z0
    c = 1
    while c + 3 < nz:
        z0 = z[c]
        z1 = z[c + 1]
        z2 = z[c + 2]
        z3 = z[c + 3]
        for r in range(m):
            OUT[i, r] += MT[g, c, r] * z0 + MT[g, c + 1, r] * z1 + MT[g, c + 2, r] * z2 + MT[g, c + 3, r] * z3
        c += 4
    while c < nz:
        z0 = z[c]
        for r in range(m):
            OUT[i, r] += MT[g, c, r] * z0
        c += 1


@nb.njit(**_INLINE)
def _dfsm_advance(X, i, XN, j, z, s, wind, wave, tq, pt, MT, g0, h, usrc):
    """``XN[j] = Ad x + Bd u + cd`` (``x = X[i]``) on the grid point nearest the scheduling wind ``s``."""
    _fill_z(z, X, i, wind, wave, tq, pt, usrc)
    _matvec(MT, _nearest(s, g0, h, MT.shape[0]), z, XN, j)


@nb.njit(**_INLINE)
def _dfsm_check(X, i, gs_row, gs_limit):
    """Failure code of state ``X[i]``: :data:`NOT_FINITE`, :data:`OVERSPEED` or :data:`OK`."""
    tot = 0.0
    for r in range(X.shape[1]):
        tot += X[i, r]
    if not math.isfinite(tot):
        return NOT_FINITE
    if gs_row >= 0:
        gs = abs(X[i, gs_row])
        if math.isfinite(gs) and gs > gs_limit:
            return OVERSPEED
    return OK


@nb.njit(**_INLINE)
def _dfsm_outputs(X, i, Y, j, z, s, wind, wave, tq, pt, CT, g0, h, usrc):
    """``Y[j] = C x + D u + y0`` (``x = X[i]``) on the grid point nearest ``s``."""
    _fill_z(z, X, i, wind, wave, tq, pt, usrc)
    _matvec(CT, _nearest(s, g0, h, CT.shape[0]), z, Y, j)


@nb.njit(**_JIT)
def dfsm_advance(x, x_new, s, s_new, wind, wave, tq, pt, MT, g0, h, a, usrc, failed, gs_row, gs_limit, codes, z):
    """Advance every member (failed ones stay frozen), the scheduling low-pass and the check.

    ``codes[i]`` receives the failure code of a member that fails at this step (0 otherwise);
    ``z`` is scratch (``n_x + n_u + 1``). Returns the number of members that failed at this step.
    """
    n = x.shape[0]
    newly = 0
    for i in range(n):
        if failed[i]:
            for r in range(x.shape[1]):
                x_new[i, r] = x[i, r]
        else:
            _dfsm_advance(x, i, x_new, i, z, s[i], wind[i], wave[i], tq[i], pt[i], MT, g0, h, usrc)
        s_new[i] = a * s[i] + (1 - a) * wind[i]
        codes[i] = OK
        if not failed[i]:
            c = _dfsm_check(x_new, i, gs_row, gs_limit)
            if c != OK:
                codes[i] = c
                failed[i] = True
                newly += 1
    return newly


@nb.njit(**_JIT)
def dfsm_outputs(x, y, s, wind, wave, tq, pt, CT, g0, h, usrc, z):
    """Model outputs of every member (``z``: scratch)."""
    for i in range(x.shape[0]):
        _dfsm_outputs(x, i, y, i, z, s[i], wind[i], wave[i], tq[i], pt[i], CT, g0, h, usrc)


@nb.njit(**_INLINE)
def _signal(kind, idx, X, i, Y, wind, wave, tq, pt, gs, gearbox):
    """Value of one plant signal (DFSMPlant output table entry) of member ``i`` (``Y[0]`` its outputs)."""
    if kind == K_Y:
        return Y[0, idx]
    if kind == K_X:
        return X[i, idx]
    if kind == K_WIND:
        return wind
    if kind == K_WAVE:
        return wave
    if kind == K_TQ:
        return tq
    if kind == K_PT:
        return pt
    return gs / gearbox  # K_ROT


# ----------------------------------------------------------------------------- fused loops
#: measured signals the fused loops read from the plant (indices into the plant's output
#: table, -1 when the plant lacks it): the columns of ``MSIG``
MEAS_SIGNALS = ("gen_speed", "rot_speed", "gen_torque", "pitch", "gen_power", "tt_acc", "nac_rot_acc")


@nb.njit(**_INLINE)
def _plant_step(i, k, X, z, Y, S_plant, CMD, pw, wave, MT, CT, g0, h, a, usrc, gs_row, gs_limit,
                kinds, idxs, gs_kind, gs_idx, gearbox, rec_sig, rec, meas_sig, MSIG, failed, fail_k, codes):
    """Plant part of step ``k -> k + 1`` of member ``i``: advance, check, outputs, recording.

    ``CMD[i, 0:2]`` are the controller's last commands, applied over this step (and copied
    to ``CMD[i, 2:4]``, what the plant holds). ``MSIG[i]`` (the measured signals, kept at
    their last good values once the member failed) is updated for a live member; ``Y``
    (one row) and ``z`` are scratch.
    """
    w = pw[_rows(pw.shape[0], i), k]
    wv = wave[_rows(wave.shape[0], i), k]
    tq = CMD[i, 0]
    pt = CMD[i, 1]
    CMD[i, 2] = tq
    CMD[i, 3] = pt
    if not failed[i]:  # as _dfsm_advance, in place: z holds the old state
        _fill_z(z, X, i, w, wv, tq, pt, usrc)
        _matvec(MT, _nearest(S_plant[i], g0, h, MT.shape[0]), z, X, i)
    S_plant[i] = a * S_plant[i] + (1 - a) * w
    if not failed[i]:
        c = _dfsm_check(X, i, gs_row, gs_limit)
        if c != OK:
            failed[i] = True
            fail_k[i] = k + 1
            codes[i] = c
    if failed[i]:
        for j in range(rec_sig.shape[0]):
            rec[j, i, k + 1] = np.nan
        return
    for r in range(X.shape[1]):  # as _dfsm_outputs: z = [x; u; 1] with the new state
        z[r] = X[i, r]
    _matvec(CT, _nearest(S_plant[i], g0, h, CT.shape[0]), z, Y, 0)
    gs = Y[0, gs_idx] if gs_kind == K_Y else X[i, gs_idx]
    for j in range(rec_sig.shape[0]):
        q = rec_sig[j]
        rec[j, i, k + 1] = _signal(kinds[q], idxs[q], X, i, Y, w, wv, tq, pt, gs, gearbox)
    for j in range(meas_sig.shape[0]):
        q = meas_sig[j]
        if q >= 0:
            MSIG[i, j] = _signal(kinds[q], idxs[q], X, i, Y, w, wv, tq, pt, gs, gearbox)


@nb.njit(**_INLINE)
def _measured(MSIG, i, meas_sig):
    """``(gen_speed, rot_speed, gen_torque, pitch, gen_power, tt_acc, nac_rot_acc)`` as measured."""
    gsp = MSIG[i, 0]
    tq = MSIG[i, 2]
    gp = MSIG[i, 4] if meas_sig[4] >= 0 else tq * gsp
    tt = MSIG[i, 5] if meas_sig[5] >= 0 else 0.0
    na = MSIG[i, 6] if meas_sig[6] >= 0 else 0.0
    return gsp, MSIG[i, 1], tq, MSIG[i, 3], gp, tt, na


@nb.njit(**_JIT)
def run_dfsm_fast(k0, k1, time, pw, wave, hw,
                  X, S_plant, CMD, MSIG, failed, fail_k, codes, err,
                  MT, CT, g0, h, a, usrc, gs_row, gs_limit, kinds, idxs, gs_kind, gs_idx, gearbox,
                  rec_sig, meas_sig, rec, z, Y, P, MI, FC, TB, S):
    """Steps ``k0 .. k1 - 1`` of DFSM plant + FastRosco, member by member.

    Per member and step: advance the plant with the held commands, check it, compute and
    record its outputs (``rec[j, i, k + 1]``, NaN once failed), then call the controller on
    the measurements (the last good ones once the member failed, as the generic engine
    does). ``err[i]`` is set to ``k + 1`` when a measurement is not finite (the generic
    controller raises there); that member then stops. ``z``, ``Y``: scratch.
    """
    n = X.shape[0]
    for i in range(n):
        if err[i] >= 0:
            continue
        rh = _rows(hw.shape[0], i)
        for k in range(k0, k1):
            _plant_step(i, k, X, z, Y, S_plant, CMD, pw, wave, MT, CT, g0, h, a, usrc, gs_row, gs_limit,
                        kinds, idxs, gs_kind, gs_idx, gearbox, rec_sig, rec, meas_sig, MSIG, failed, fail_k, codes)
            gsp, rsp, _tq, pit, gp, tt, na = _measured(MSIG, i, meas_sig)
            t = time[k + 1]
            wh = hw[rh, k + 1]
            if not (math.isfinite(t) and math.isfinite(gsp) and math.isfinite(rsp) and math.isfinite(pit)
                    and math.isfinite(wh) and math.isfinite(gp) and math.isfinite(tt) and math.isfinite(na)):
                err[i] = k + 1
                break
            tq_c, pt_c = rosco_member(k < 0, t, gsp, rsp, pit, wh, gp, tt, na, P, MI, FC, TB, S, i)
            CMD[i, 0] = tq_c
            CMD[i, 1] = pt_c


#: ``DISCON(avrSWAP, aviFAIL, accINFILE, avcOUTNAME, avcMSG)``: five pointers, passed as
#: unsigned integers of pointer size (the same registers in the C calling convention)
DISCON_SIGNATURE = _nbt.void(_nbt.uintp, _nbt.uintp, _nbt.uintp, _nbt.uintp, _nbt.uintp)


class DisconFunction(_nbt.WrapperAddressProtocol):
    """A loaded library's ``DISCON`` entry point as a first-class function of compiled code."""

    def __init__(self, address: int) -> None:
        self._address = int(address)

    def __wrapper_address__(self) -> int:
        return self._address

    def signature(self):
        return DISCON_SIGNATURE


# avrSWAP (0-based) records written by the DISCON loop, see dfsm_core.control.rosco
_SW_STATUS, _SW_TIME = 0, 1
_SW_PITCH1, _SW_PITCH2, _SW_PITCH3 = 3, 32, 33
_SW_MECH_PWR, _SW_ELEC_PWR = 13, 14
_SW_GEN_SPEED, _SW_ROT_SPEED, _SW_GEN_TQ = 19, 20, 22
_SW_WIND, _SW_TT_ACC, _SW_AZIMUTH, _SW_NAC_RACC = 26, 52, 59, 82
_SW_OUT_PITCH, _SW_OUT_TQ = 44, 46


@nb.njit(**_JIT)
def run_dfsm_discon(discon, addr, i, k0, k1, time, dt, pw, wave, hw,
                    X, S_plant, CMD, MSIG, failed, fail_k, codes, err, azimuth, swap, fail, counts,
                    MT, CT, g0, h, a, usrc, gs_row, gs_limit, kinds, idxs, gs_kind, gs_idx, gearbox,
                    rec_sig, meas_sig, rec, z, Y):
    """Steps ``k0 .. k1 - 1`` of DFSM plant + compiled ROSCO for member ``i``.

    ``discon`` is the member's ``DISCON`` entry point (a :class:`DisconFunction`), ``addr``
    its five arguments (swap row, ``aviFAIL``, parameter file, root name, message). The swap
    row ``swap[i]`` is filled in place as ``RoscoController`` fills it (status 1) and the
    commands are read back from it. ``err[i]`` is set to ``k + 1`` when a measurement is not
    finite (the loop stops there); ``counts[0]`` counts the DISCON calls, ``counts[1]`` the
    warnings (``aviFAIL > 0``), and ``counts[2]`` is set to ``k + 1`` on an error
    (``aviFAIL < 0``; the loop stops there). ``z``, ``Y``: scratch.
    """
    rh = _rows(hw.shape[0], i)
    for k in range(k0, k1):
        _plant_step(i, k, X, z, Y, S_plant, CMD, pw, wave, MT, CT, g0, h, a, usrc, gs_row, gs_limit,
                    kinds, idxs, gs_kind, gs_idx, gearbox, rec_sig, rec, meas_sig, MSIG, failed, fail_k, codes)
        gsp, rsp, tq_m, pit, gp, tt, na = _measured(MSIG, i, meas_sig)
        t = time[k + 1]
        wh = hw[rh, k + 1]
        mech = tq_m * gsp
        az = (rsp * dt + azimuth[i]) % _TWO_PI
        if not (math.isfinite(t) and math.isfinite(gsp) and math.isfinite(rsp) and math.isfinite(pit)
                and math.isfinite(wh) and math.isfinite(gp) and math.isfinite(tt) and math.isfinite(na)
                and math.isfinite(mech) and math.isfinite(tq_m) and math.isfinite(az)):
            err[i] = k + 1
            return
        azimuth[i] = az
        swap[i, _SW_TIME] = t
        swap[i, _SW_PITCH1] = pit
        swap[i, _SW_PITCH2] = pit
        swap[i, _SW_PITCH3] = pit
        swap[i, _SW_MECH_PWR] = mech
        swap[i, _SW_ELEC_PWR] = gp
        swap[i, _SW_GEN_SPEED] = gsp
        swap[i, _SW_ROT_SPEED] = rsp
        swap[i, _SW_GEN_TQ] = tq_m
        swap[i, _SW_WIND] = wh
        swap[i, _SW_TT_ACC] = tt
        swap[i, _SW_AZIMUTH] = az
        swap[i, _SW_NAC_RACC] = na
        swap[i, _SW_STATUS] = 1.0
        fail[i] = 0
        discon(addr[0], addr[1], addr[2], addr[3], addr[4])
        counts[0] += 1
        f = fail[i]
        if f < 0:
            counts[2] = k + 1
            return
        if f > 0:
            counts[1] += 1
        CMD[i, 0] = np.float64(swap[i, _SW_OUT_TQ])
        CMD[i, 1] = np.float64(swap[i, _SW_OUT_PITCH])
