"""Reference plant: a nonlinear reduced-order model of the IEA-15-240-RWT on the VolturnUS-S.

.. important::
   This is the library's built-in **high-fidelity stand-in** for users without OpenFAST. It is
   *not* OpenFAST: it is a five-degree-of-freedom model written for this library, with its
   parameters taken from the OpenFAST deck of the same system (ElastoDyn, HydroDyn/WAMIT,
   MoorDyn files) and checked against real OpenFAST runs and linearizations. Use it to develop
   and test controllers and DFSM workflows; use OpenFAST for design-grade results.

Degrees of freedom (per simulation of a batch of ``n``)
-------------------------------------------------------
platform surge ``x`` [m], heave ``z`` [m], pitch ``theta`` [rad] (about the platform reference
point at the still-water line, positive nose-down: the tower top moves downwind), first tower
fore-aft mode ``q`` [m] (tower-top displacement relative to the platform, mode shape ``phi`` of
ElastoDyn's TwFAM1Sh), rotor speed ``Omega`` [rad/s] (rigid direct-drive shaft). Three filter
states complete the state vector: the rotor-averaged wind ``V_r`` and the second-order
wave-filter states ``eta_f``, ``eta_f'``.

Model equations
---------------
Structure (small-angle kinematics of lumped bodies: platform, 40 tower segments, rotor,
nacelle, yaw bearing; constant mass matrix ``M`` at the undeflected position)::

    M [x, z, theta, q]'' = Q_aero + Q_grav + Q_hydrostatic + Q_mooring + Q_wave + Q_damping
    J Omega' = Q_rot - N tau_g

- Rotor-averaged wind (OpenFAST's disk average): a first-order low-pass of the hub-height wind
  ``V`` (fixed point, Wind1VelX), ``V_r' = (V - V_r) / tau`` with ``tau = c_avg R / V_r`` and
  ``c_avg = 2`` (:attr:`ReferencePlantParams.rotor_avg_tau_factor`); with ``c_avg = 2`` the
  standard deviation ratio of disk-averaged to point wind is about 0.5, as in the real TurbSim
  runs of this system (0.5-0.6).
- Relative wind ``v_rel = V_r - (x' + z_hub theta' + phi_hub q')`` (hub fore-aft velocity);
  rotor-normal wind used with the table ``V_n = v_rel cos(alpha + theta) / cos(alpha)``
  (``alpha`` = 6 deg shaft tilt, already included in the table); tip-speed ratio
  ``lambda = Omega R / V_n``; thrust ``T = 0.5 rho A Ct(lambda, beta) V_n |V_n|`` along the
  shaft, torque ``Q_rot = 0.5 rho A R Cq(lambda, beta) V_n |V_n|``. ``wind_rotor`` is
  ``v_rel cos(alpha + theta)`` (the hub-axis component, like OpenFAST's RtVAvgxh).
- Gravity: exact ``sin/cos(theta)`` of every body's weight, including the tower-mode coupling
  ``g sum(m phi) sin(theta)``, the bending of the tower by the weight of the upwind-offset RNA
  (tower-top rotation ``phi'(L) q``) and the axial-load (P-delta) softening of the tower mode.
- Hydrostatics: heave ``rho g A_wp z``; pitch ``rho g (I_wp + V z_B) theta`` (WAMIT .hst) with
  the waterplane inertia of the outer columns ``1.5 A_col s^2`` following the column spacing
  ``s``.
- Added mass: WAMIT added mass at the natural frequencies (surge, heave, pitch, surge-pitch).
- Damping: linear radiation damping at the natural frequencies (WAMIT .1, small), HydroDyn's
  quadratic drag ``AddBQuad`` (``F = -B_q (v |v|)``), 1 % structural damping of the tower mode.
- Wave excitation (first order): ``F_i = rho g (a_i eta_f + b_i eta_f' + c_i eta_f'')``, where
  ``eta_f`` is ``eta`` through a second-order low-pass (0.9 rad/s, damping 0.5). ``a, b, c`` were
  fitted offline to the WAMIT excitation (.3, heading 0) over 0.2-2 rad/s weighted by a JONSWAP
  spectrum (Hs 2 m, Tp 9 s): surge and pitch to the complex transfer (relative phase kept) up
  to a common wave-reference shift of 15 m (factor ``exp(i omega^2 x / g)``: the true excitation
  is non-causal with respect to the elevation at the platform centre), heave to the magnitude.
  Weighted rms magnitude errors 18 % (surge), 18 % (heave), 26 % (pitch). Checked against the
  real OpenFAST run U12_S12001 driven by its own Wave1Elev (steady 12 m/s here, constant
  commands): wave-band (0.05-0.25 Hz) standard deviations of surge, heave, pitch, TwrBsMyt,
  TTDspFA and the nacelle accelerations agree within about 25 %.
- Mooring: a quasi-static elastic catenary of the three MoorDyn lines (850 m, 685 kg/m,
  EA 3.27e9 N, 200 m depth), solved offline and fitted by polynomials in surge:
  ``F_x = -(k1 x + k2 x^2 + k3 x^3) - k_xt theta``, ``M_y = -(m1 x + m2 x^2 + m3 x^3) - k_tt
  theta``, ``F_z = -(V0 + v1 x + v2 x^2) - k_zz z``. It reproduces the steady offsets of the
  OpenFAST linearizations (17.8 m at 1.70 MN, 14.6 m at 1.24 MN) within 3 %.

Column spacing (the control co-design variable)
----------------------------------------------
``column_spacing`` ``s`` (centre-to-outer-column, nominal 51.75 m) changes: the pontoon
length and thus the displaced volume ``V = V0 + 3 * 12.5 m * 7 m * (s - s0)``; the platform
mass by ``rho dV`` (ballast added at pontoon depth keeps the draft), which moves the platform CM
and raises the pitch inertia (horizontal part scaled by ``(s/s0)^2``); the waterplane
inertia (pitch stiffness ``rho g 1.5 A_col (s^2 - s0^2)``); added mass, drag and wave
excitation (scaled with displaced volume and spacing, see :class:`ReferencePlantParams`).
The mooring and the turbine are unchanged.

Outputs: canonical SI signals (:attr:`ReferencePlant.output_names`); ``twr_bs_my`` is the
tower-base fore-aft moment from thrust, gravity and the d'Alembert forces of tower and RNA;
``rot_thrust`` is OpenFAST's RotThrust (aerodynamic thrust plus the rotor-weight component along
the tilted shaft, minus rotor inertia); ``tt_acc`` the tower-top fore-aft acceleration and
``nac_rot_acc`` the nacelle pitch acceleration (platform pitch + tower-top slope), both without
gravity as in ElastoDyn's IMU outputs.

Checks (tests/unit/test_reference_plant.py): free-decay periods surge 137 s, heave 20.4 s,
pitch 28.6 s, tower fore-aft 0.48 Hz; rated (15 MW, 7.56 rpm) at 10.75 m/s, as the ROSCO
schedule of DISCON.IN (10.74 m/s); steady values at 12/14/16 m/s within 20 % of the means of
the real OpenFAST runs (platform pitch, surge, RotThrust, TwrBsMyt, blade pitch).

Integration: fixed-step classical Runge-Kutta (RK4) with ``ceil(dt / dt_internal)`` substeps
per :meth:`ReferencePlant.advance` (``dt_internal`` = 0.025 s by default; the tower mode is
0.48 Hz), vectorized over the batch. Within a substep the rotor coefficients of stages 2-4 are
evaluated on the TSR cell of stage 1 (exact unless the TSR crosses a 0.05 grid node inside the
substep; measured effect below 1e-6 relative), and the first stage reuses the features that
:meth:`ReferencePlant.outputs` computed at the same state (bitwise identical results). The cost
is per-step numpy overhead, nearly flat in the batch size: about 60 us per ``advance`` plus
30 us per ``outputs`` on this project's (shared, 2-core) machines, i.e. about 7 s for 700 s at a
0.01 s step for a batch of 1 to 10 (10 s for 100).

Limitations: no blade, drivetrain or side-side flexibility (OpenFAST's coupled tower mode with
flexible blades is 0.448 Hz), no sway/roll/yaw, no dynamic inflow or dynamic stall, no tower
shadow/3P or shear, no second-order (slow-drift) wave forces, no radiation memory (added mass
and damping at the natural frequencies), quasi-static mooring, no actuator dynamics; the
steady schedule has no peak shaving (the real controller's mean pitch near rated is higher).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from .. import channels
from .._validation import DataError, DimensionError
from ..turbine import RotorPerformance, TurbineParams, read_rotor_performance

__all__ = [
    "ReferencePlant",
    "ReferencePlantParams",
    "default_rotor_performance",
    "STATE_NAMES",
]

#: Names of the entries of the state vector (see :meth:`ReferencePlant.state`).
STATE_NAMES: tuple[str, ...] = (
    "surge", "heave", "ptfm_pitch", "tt_disp",
    "surge_vel", "heave_vel", "ptfm_pitch_vel", "tt_vel",
    "rot_speed", "wind_rotor_avg", "wave_filt", "wave_filt_rate",
)
_IX = {name: i for i, name in enumerate(STATE_NAMES)}

# Layout of the (augmented) state array Y, shape (_NY, n): the 12 states of STATE_NAMES, a
# constant 1 and the inputs held over a step (hub wind, wave elevation, generator torque); the
# derivative rows of the last four are zero, so RK4 keeps them constant.
_NS = len(STATE_NAMES)
_I_TH, _I_OM, _I_VR, _I_EF, _I_EFD = 2, 8, 9, 10, 11
_I_ONE, _I_VH, _I_ETA, _I_TAU = 12, 13, 14, 15
_NY = 16
# Nonlinear features Phi (rows): cos(a+th), sin(a+th), sin th, cos th, thrust T, rotor torque,
# T cos(a+th), T sin(a+th), T q, q cos th, x^2, x^3, |x'|x', |z'|z', |th'|th', wind-filter term.
_F_CA, _F_SA, _F_S, _F_C, _F_T, _F_Q = 0, 1, 2, 3, 4, 5
_F_TC, _F_TS, _F_TQ, _F_QC = 6, 7, 8, 9
_F_X2, _F_X3, _F_D, _F_W = 10, 11, 12, 15
_NF = 16
# Rows of the output work array Z: Y, accelerations (x, z, theta, q), Phi, a0x, a0z, a0z q,
# tau_g Omega, V_n.
_Z_D = _NY
_Z_PHI = _Z_D + 4
_Z_A0X, _Z_A0Z, _Z_A0ZQ, _Z_PW, _Z_VN = (_Z_PHI + _NF + k for k in range(5))
_NZ = _Z_PHI + _NF + 5

_OUTPUT_NAMES: tuple[str, ...] = (
    "wind", "wind_rotor", "wave", "surge", "heave", "ptfm_pitch", "tt_disp", "gen_speed",
    "rot_speed", "gen_torque", "pitch", "gen_power", "twr_bs_my", "tt_acc", "nac_rot_acc",
    "rot_thrust",
)

# ElastoDyn tower file (IEA-15-240-RWT-UMaineSemi_ElastoDyn_tower.dat): HtFract [-], TMassDen
# [kg/m], TwFAStif [N m^2].
_TOWER_HTFRACT = (0.0, 0.1114034260838268, 0.2228068521676536, 0.3342102782514804,
                  0.4456137043353072, 0.557017130419134, 0.6684205565029608,
                  0.7798239825867876, 0.8912274086706145, 1.0)
_TOWER_MASSDEN = (23006.42131074250, 20389.26791017103, 17746.01273898164, 15062.80308193614,
                  12342.40777801470, 9633.099266285813, 7026.968999232271, 4645.483574127345,
                  2596.093483450980, 1715.031343116859)
_TOWER_FASTIF = (6.770513741893661e12, 6.012509438660999e12, 5.243768263364071e12,
                 4.460141520157670e12, 3.662296012994249e12, 2.864340844739592e12,
                 2.093608918221600e12, 1.386599057692824e12, 7.761060822822759e11,
                 3.489844253733395e11)
# ElastoDyn tower file: TwFAM1Sh(2..6), coefficients of x^2..x^6 of the first FA mode shape.
_TOWER_FAM1 = (0.9406819250212723, 0.34207610930975174, -1.0583487212516332,
               1.2944077878307354, -0.5188171009101261)


@dataclass(frozen=True)
class ReferencePlantParams:
    """Parameters of :class:`ReferencePlant` (SI units; each value's source in the comment).

    "ED" is the ElastoDyn input file of the OpenFAST deck (IEA-15-240-RWT-UMaineSemi),
    "HD" HydroDyn, "WAMIT" the HydroData files (.1 added mass/damping, .3 excitation, .hst
    hydrostatics), "MD" MoorDyn, "report" the VolturnUS-S definition report
    (Allen et al. 2020, NREL/TP-5000-76773).

    Hydrodynamic values refer to ``column_spacing_nominal``. For another ``column_spacing``
    ``s`` (ratio ``r = s / s0``, volume ratio ``v = V(s) / V0``): added mass and linear damping
    scale with ``v`` (pitch terms also with ``r^2``), quadratic drag with ``v`` (surge-pitch term
    ``v r``, pitch ``v r^3``), wave excitation of surge with ``v`` and of pitch with ``r``.
    """

    turbine: TurbineParams = field(default_factory=TurbineParams)  #: rotor radius, rated values, inertia, air density
    #: [m] platform centre to outer-column centre (report; MD fairlead radius 58 m - 6.25 m)
    column_spacing: float = 51.75
    column_spacing_nominal: float = 51.75  #: [m] spacing the hydrodynamic data refer to (report)
    gravity: float = 9.81                  #: [m/s^2] (.fst Gravity)
    water_density: float = 1025.0          #: [kg/m^3] (.fst WtrDens)

    # --- platform (ED) ---
    platform_mass: float = 1.7838e7        #: [kg] (ED PtfmMass)
    platform_cm_z: float = -14.4           #: [m] platform CM below SWL (ED PtfmCMzt)
    platform_pitch_inertia: float = 1.2507e10  #: [kg m^2] about the platform CM (ED PtfmPIner)
    #: [-] share of PtfmPIner due to the horizontal mass distribution, scaled by (s/s0)^2 (assumption)
    platform_inertia_horizontal_fraction: float = 0.8

    # --- tower (ED tower file) ---
    tower_base_height: float = 15.0        #: [m] above SWL (ED TowerBsHt)
    tower_top_height: float = 144.386      #: [m] above SWL (ED TowerHt)
    tower_htfract: tuple[float, ...] = _TOWER_HTFRACT  #: [-] (ED tower HtFract)
    tower_mass_density: tuple[float, ...] = _TOWER_MASSDEN  #: [kg/m] (ED tower TMassDen)
    tower_fa_stiffness: tuple[float, ...] = _TOWER_FASTIF  #: [N m^2] (ED tower TwFAStif)
    tower_mode_shape: tuple[float, ...] = _TOWER_FAM1  #: [-] coefficients of x^2..x^6 (ED TwFAM1Sh)
    tower_damping_ratio: float = 0.01      #: [-] (ED tower TwrFADmp(1) = 1 %)
    #: [-] ED FAStTunr(1) is 1.0; 0.88 calibrates this one-mode, rigid-blade model to the static
    #: tower-top compliance of the OpenFAST linearizations (d TTDspFA / d thrust) and puts the FA
    #: mode at 0.48 Hz (OpenFAST, with flexible blades: 0.448 Hz)
    tower_stiffness_tuner: float = 0.88
    tower_segments: int = 40               #: [-] lumped tower segments (model resolution)

    # --- rotor-nacelle assembly (ED, ED blade file) ---
    hub_mass: float = 69131.0              #: [kg] (ED HubMass)
    blade_mass: float = 68516.0            #: [kg] one blade, integral of BMassDen (ED blade file)
    blade_cm_radius: float = 31.50         #: [m] blade CM from the rotor apex (ED blade file)
    nacelle_mass: float = 644857.0         #: [kg] (ED NacMass)
    yaw_bearing_mass: float = 28249.0      #: [kg] (ED YawBrMass)
    nacelle_cm_x: float = -5.125           #: [m] downwind of the tower top (ED NacCMxn)
    nacelle_cm_z: float = 4.315            #: [m] above the tower top (ED NacCMzn)
    overhang: float = -12.098              #: [m] yaw axis to rotor apex along the shaft (ED OverHang)
    twr2shft: float = 4.3495               #: [m] tower top to shaft (ED Twr2Shft)
    shaft_tilt: float = math.radians(6.0)  #: [rad] shaft tilt, rotor end up (ED ShftTilt = -6 deg)
    precone: float = math.radians(4.0)     #: [rad] upwind cone (ED PreCone = -4 deg)
    #: [kg m^2] RNA about its CM, pitch axis: half the rotor polar inertia (ED HubIner + blades,
    #: 3.52e8 / 2) + nacelle (ED NacYIner 3.29e7)
    rna_pitch_inertia: float = 2.09e8

    # --- hydrostatics (WAMIT .hst, HD) ---
    displaced_volume: float = 20206.34889  #: [m^3] (HD PtfmVol0)
    waterplane_area: float = 443.0486      #: [m^2] (WAMIT .hst C33 / (rho g))
    hydrostatic_pitch: float = 2.182166e5  #: [m^4] I_wp + V z_B (WAMIT .hst C55 / (rho g))
    outer_column_diameter: float = 12.5    #: [m] (report)
    pontoon_width: float = 12.5            #: [m] (report)
    pontoon_height: float = 7.0            #: [m] (report)
    pontoon_depth: float = -16.5           #: [m] pontoon centroid, bottom at -20 m, top -13 m (report)

    # --- added mass (WAMIT .1 at the natural frequencies) ---
    added_mass_surge: float = 1.2655e7     #: [kg] A11 at 0.045 rad/s
    added_mass_heave: float = 2.7589e7     #: [kg] A33 at 0.31 rad/s
    added_mass_pitch: float = 1.2557e10    #: [kg m^2] A55 at 0.23 rad/s
    added_mass_surge_pitch: float = -1.2031e8  #: [kg m] A15 at 0.045 rad/s

    # --- damping ---
    lin_damping_surge: float = 41.0        #: [N s/m] radiation B11 at 0.045 rad/s (WAMIT .1)
    lin_damping_heave: float = 5.26e3      #: [N s/m] radiation B33 at 0.31 rad/s (WAMIT .1)
    lin_damping_pitch: float = 3.49e4      #: [N m s/rad] radiation B55 at 0.23 rad/s (WAMIT .1)
    quad_drag_surge: float = 9.23e5        #: [N/(m/s)^2] (HD AddBQuad(1,1))
    quad_drag_heave: float = 2.30e6        #: [N/(m/s)^2] (HD AddBQuad(3,3))
    quad_drag_pitch: float = 1.68e10       #: [N m/(rad/s)^2] (HD AddBQuad(5,5))
    quad_drag_surge_pitch: float = -8.92e6  #: [N/(rad/s)^2] (HD AddBQuad(1,5) = (5,1))

    # --- first-order wave excitation (fit to WAMIT .3, heading 0; coefficients times rho g) ---
    wave_filter_freq: float = 0.9          #: [rad/s] second-order low-pass on eta (fit choice)
    wave_filter_damping: float = 0.5       #: [-] (fit choice)
    wave_surge: tuple[float, float, float] = (-358.0, 378.1, -112.1)   #: [m^2, m^2 s, m^2 s^2] a, b, c (complex fit)
    wave_heave: tuple[float, float, float] = (469.9, 0.0, 180.7)       #: [m^2, m^2 s, m^2 s^2] (magnitude fit)
    wave_pitch: tuple[float, float, float] = (12039.5, 1052.2, 5420.3)  #: [m^3, m^3 s, m^3 s^2] (complex fit)

    # --- mooring (quasi-static catenary of the MD lines, fitted over surge -15..30 m) ---
    moor_fx: tuple[float, float, float] = (6.9073e4, 653.86, 37.116)    #: [N/m, N/m^2, N/m^3] k1, k2, k3
    moor_fx_pitch: float = 1.1447e6        #: [N/rad] d(-F_x)/d(theta) at rest
    moor_my: tuple[float, float, float] = (1.1550e6, 6070.7, -20.395)   #: [N, N/m, N/m^2] m1, m2, m3 (moment per surge)
    moor_my_pitch: float = 2.5859e8        #: [N m/rad] d(-M_y)/d(theta) at rest
    moor_fz: tuple[float, float, float] = (6.0694e6, 420.74, 723.44)    #: [N, N/m, N/m^2] V0, v1, v2 (downward)
    moor_fz_heave: float = 6.074e4         #: [N/m] d(-F_z)/dz at rest

    # --- wind, schedule, numerics ---
    #: [-] rotor-averaging time constant tau = factor * R / V (fit to the real TurbSim runs)
    rotor_avg_tau_factor: float = 2.0
    rotor_avg_min_wind: float = 3.0        #: [m/s] wind floor in tau
    fine_pitch: float = 0.0                #: [rad] below-rated pitch (DISCON PC_FinePit)
    #: [-] region-2 tip-speed ratio (DISCON VS_TSRopt); None: argmax Cp at fine pitch
    tsr_opt: float | None = 9.0
    parked_pitch: float = math.radians(90.0)  #: [rad] pitch when parked (below cut-in/above cut-out)
    dt_internal: float = 0.025             #: [s] largest RK4 substep
    rotor_locked: bool = False             #: hold the rotor speed constant (shaft brake; for free-decay studies)

    def __post_init__(self) -> None:
        for name in ("column_spacing", "column_spacing_nominal", "dt_internal", "platform_mass",
                     "displaced_volume", "rotor_avg_tau_factor", "gravity", "water_density"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ReferencePlantParams.{name} must be a positive finite number; got {v!r}")
        if self.column_spacing <= 0.5 * (self.outer_column_diameter + 10.0):
            raise ValueError(
                f"ReferencePlantParams.column_spacing must exceed the column radii "
                f"({0.5 * (self.outer_column_diameter + 10.0):g} m); got {self.column_spacing!r}"
            )
        if int(self.tower_segments) < 4:
            raise ValueError(f"ReferencePlantParams.tower_segments must be >= 4; got {self.tower_segments!r}")


class _Work:
    """Buffers of the RK4 loop (one per batch size)."""


def default_rotor_performance() -> RotorPerformance:
    """The IEA-15 rotor performance table shipped with the package (``dfsm_core/data/``).

    Pass ``rotor=read_rotor_performance(path)`` to :class:`ReferencePlant` for another table.
    """
    from ..turbine import default_rotor_table_path

    return read_rotor_performance(default_rotor_table_path())


class _Model:
    """Derived constant matrices of the model (built once from the parameters)."""

    def __init__(self, p: ReferencePlantParams, rotor: RotorPerformance) -> None:
        tp = p.turbine
        g, rho = p.gravity, p.water_density
        self.g = g
        s, s0 = p.column_spacing, p.column_spacing_nominal
        r_s = s / s0
        # ---- column-spacing scaling of the platform ----
        dV = 3.0 * p.pontoon_width * p.pontoon_height * (s - s0)   # pontoon volume change [m^3]
        V = p.displaced_volume + dV
        self.volume = V
        vr = V / p.displaced_volume
        dm = rho * dV                                              # ballast/steel keeping the draft
        m_p = p.platform_mass + dm
        if m_p <= 0 or V <= 0:
            raise ValueError(f"ReferencePlantParams.column_spacing {s!r} m leaves no platform (volume {V:.4g} m^3)")
        z_p = (p.platform_mass * p.platform_cm_z + dm * p.pontoon_depth) / m_p
        # pitch inertia about the new CM: horizontal part scales with mass and spacing^2
        f_h = p.platform_inertia_horizontal_fraction
        I_p0 = p.platform_pitch_inertia
        I_p = I_p0 * ((1 - f_h) * (m_p / p.platform_mass) + f_h * (m_p / p.platform_mass) * r_s**2)
        I_p += p.platform_mass * (p.platform_cm_z - z_p) ** 2 + dm * (p.pontoon_depth - z_p) ** 2
        self.platform_mass, self.platform_cm_z, self.platform_inertia = m_p, z_p, I_p
        A_col = math.pi * p.outer_column_diameter**2 / 4.0
        C55_h = rho * g * (p.hydrostatic_pitch + 1.5 * A_col * (s**2 - s0**2) + dV * p.pontoon_depth)
        C33 = rho * g * p.waterplane_area

        # ---- lumped bodies: (mass, x_b, z_b, phi, dphi, I_y) in the platform frame ----
        Hb, Ht = p.tower_base_height, p.tower_top_height
        L = Ht - Hb
        c = np.asarray(p.tower_mode_shape, float)
        pw = np.arange(2, 2 + c.size)
        phi_f = lambda e: (c * np.power.outer(e, pw)).sum(-1)
        dphi_f = lambda e: (c * pw * np.power.outer(e, pw - 1)).sum(-1) / L
        ddphi_f = lambda e: (c * pw * (pw - 1) * np.power.outer(e, pw - 2)).sum(-1) / L**2
        norm = phi_f(np.array([1.0]))[0]
        htf = np.asarray(p.tower_htfract, float)
        # tower integrals on a fine grid
        ef = np.linspace(0.0, 1.0, 801)
        hf = Hb + ef * L
        mden = np.interp(ef, htf, np.asarray(p.tower_mass_density, float))
        EI = np.interp(ef, htf, np.asarray(p.tower_fa_stiffness, float))
        phi_fine = phi_f(ef) / norm
        dphi_fine = dphi_f(ef) / norm
        ddphi_fine = ddphi_f(ef) / norm
        # lumped tower segments (midpoint masses)
        nseg = int(p.tower_segments)
        edges = np.linspace(0.0, 1.0, nseg + 1)
        mids = 0.5 * (edges[1:] + edges[:-1])
        seg_m = np.array([np.trapezoid(mden[(ef >= a) & (ef <= b)], hf[(ef >= a) & (ef <= b)])
                          for a, b in zip(edges[:-1], edges[1:])])
        tower_m = float(seg_m.sum())
        dphi_top = float(dphi_f(np.array([1.0]))[0] / norm)
        # RNA bodies relative to the tower top
        ca, sa = math.cos(p.shaft_tilt), math.sin(p.shaft_tilt)
        apex_dx = p.overhang * ca
        apex_dz = p.twr2shft - p.overhang * sa
        m_rot = p.hub_mass + 3.0 * p.blade_mass
        rot_dx = apex_dx - 3.0 * p.blade_mass * p.blade_cm_radius * math.sin(p.precone) * ca / m_rot
        rot_dz = apex_dz
        rna = [  # (mass, dx, dz) relative to the tower top
            (m_rot, rot_dx, rot_dz),
            (p.nacelle_mass, p.nacelle_cm_x, p.nacelle_cm_z),
            (p.yaw_bearing_mass, 0.0, 0.0),
        ]
        m_rna = sum(b[0] for b in rna)
        # each body: mass, body-frame position (x_b, z_b), d(x_b)/dq = phi, d(z_b)/dq = psi
        # (RNA points move with the tower-top translation q and rotation dphi_top * q), pitch
        # inertia I about its own CM and the rotation rate d(rotation)/dq = dphi
        bodies = []  # (m, x_b, z_b, phi, dphi, I, psi)
        bodies.append((m_p, 0.0, z_p, 0.0, 0.0, I_p, 0.0))
        for mi, ei in zip(seg_m, mids):
            bodies.append((mi, 0.0, Hb + ei * L, float(phi_f(np.array([ei]))[0] / norm),
                           float(dphi_f(np.array([ei]))[0] / norm), 0.0, 0.0))
        for k, (mi, dx, dz) in enumerate(rna):
            bodies.append((mi, dx, Ht + dz, 1.0 + dphi_top * dz, dphi_top,
                           p.rna_pitch_inertia if k == 0 else 0.0, -dphi_top * dx))
        B = np.array(bodies)
        m, xb, zb, ph, dph, Iy, psi = B.T
        self.bodies = B
        self.total_mass = float(m.sum())
        self.tower_mass, self.rna_mass, self.rotor_mass = tower_m, m_rna, m_rot
        self.cm_z = float((m * zb).sum() / m.sum())

        # ---- mass matrix [x, z, theta, q] ----
        M = np.zeros((4, 4))
        M[0, 0] = m.sum() + p.added_mass_surge * vr
        M[1, 1] = m.sum() + p.added_mass_heave * vr
        M[0, 2] = M[2, 0] = (m * zb).sum() + p.added_mass_surge_pitch * vr
        M[0, 3] = M[3, 0] = (m * ph).sum()
        M[1, 2] = M[2, 1] = -(m * xb).sum()
        M[1, 3] = M[3, 1] = (m * psi).sum()
        M[2, 2] = (m * (zb**2 + xb**2)).sum() + Iy.sum() + p.added_mass_pitch * vr * r_s**2
        M[2, 3] = M[3, 2] = (m * (zb * ph - xb * psi)).sum() + (Iy * dph).sum()
        M[3, 3] = (m * (ph**2 + psi**2)).sum() + (Iy * dph**2).sum()
        self.M = M
        Minv = np.linalg.inv(M)
        self.pitch_inertia_prp = float((m * (zb**2 + xb**2)).sum() + Iy.sum())

        # ---- tower modal stiffness: bending minus axial-load softening ----
        above = np.array([np.trapezoid(mden[i:], hf[i:]) for i in range(ef.size)]) + m_rna
        k_el = p.tower_stiffness_tuner * np.trapezoid(EI * ddphi_fine**2, hf)
        k_geo = g * np.trapezoid(above * dphi_fine**2, hf)
        k_q = k_el - k_geo
        c_q = 2.0 * p.tower_damping_ratio * math.sqrt(k_q * M[3, 3])
        self.k_q, self.c_q = k_q, c_q

        # ---- static sums for gravity ----
        S_z = float((m * zb).sum())
        S_x = float((m * xb).sum())
        S_phi = float((m * ph).sum())
        # aero application point (rotor apex = hub)
        hub_dz = apex_dz
        self.hub_x, self.hub_z = apex_dx, Ht + hub_dz
        phi_hub = 1.0 + dphi_top * hub_dz
        psi_hub = -dphi_top * apex_dx
        self.phi_hub, self.psi_hub, self.dphi_top = phi_hub, psi_hub, dphi_top
        S_psi = float((m * psi).sum())
        self.ca, self.sa = ca, sa

        # ---- wave filter and excitation (scaled with spacing) ----
        wf, zf = p.wave_filter_freq, p.wave_filter_damping
        Wx = rho * g * np.asarray(p.wave_surge, float) * vr
        Wz = rho * g * np.asarray(p.wave_heave, float)
        Wt = rho * g * np.asarray(p.wave_pitch, float) * r_s
        W = np.vstack([Wx, Wz, Wt, np.zeros(3)])  # generalized force per [eta_f, eta_f', eta_f'']

        # ---- generalized forces Q = Qlin @ Y + Gq @ Phi (Y augmented, see _NY) ----
        K = np.zeros((4, 4))
        k1, k2, k3 = p.moor_fx
        m1, m2, m3 = p.moor_my
        V0m, v1, v2 = p.moor_fz
        K[0, 0] = k1
        K[0, 2] = p.moor_fx_pitch
        K[1, 0] = v1
        K[1, 1] = C33 + p.moor_fz_heave
        K[2, 0] = m1
        K[2, 2] = C55_h + p.moor_my_pitch
        K[3, 3] = k_q
        Bl = np.diag([p.lin_damping_surge * vr, p.lin_damping_heave * vr,
                      p.lin_damping_pitch * vr * r_s**2, c_q])
        self.Kq, self.Bq = K, Bl
        Gq = np.zeros((4, _NF))
        Gq[0, _F_TC] = 1.0
        Gq[1, _F_TS] = -1.0
        Gq[2, _F_T] = self.hub_z * ca + self.hub_x * sa
        Gq[2, _F_TQ] = sa * phi_hub + ca * psi_hub
        Gq[3, _F_T] = phi_hub * ca - psi_hub * sa
        Gq[2, _F_S] = g * S_z
        Gq[3, _F_S] = g * S_phi
        Gq[2, _F_C] = g * S_x
        Gq[3, _F_C] = -g * S_psi  # weight of the offset RNA bends the tower (tower-top rotation)
        Gq[2, _F_QC] = g * S_phi
        Gq[0, _F_X2], Gq[0, _F_X3] = -k2, -k3
        Gq[2, _F_X2], Gq[2, _F_X3] = -m2, -m3
        Gq[1, _F_X2] = -v2
        bq = np.array([[p.quad_drag_surge * vr, 0.0, p.quad_drag_surge_pitch * vr * r_s],
                       [0.0, p.quad_drag_heave * vr, 0.0],
                       [p.quad_drag_surge_pitch * vr * r_s, 0.0, p.quad_drag_pitch * vr * r_s**3]])
        Gq[0:3, _F_D:_F_D + 3] = -bq
        q0 = np.array([0.0, rho * g * V - g * self.total_mass - V0m, 0.0, 0.0])
        self.Gq_forces = Gq
        # wave filter: eta_f'' = wf^2 (eta - eta_f) - 2 zf wf eta_f'
        a_eta = np.zeros(_NY)
        a_eta[_I_EF] = -wf**2
        a_eta[_I_EFD] = -2 * zf * wf
        a_eta[_I_ETA] = wf**2
        Qlin = np.zeros((4, _NY))
        Qlin[:, 0:4] = -K
        Qlin[:, 4:8] = -Bl
        Qlin[:, _I_EF] += W[:, 0]
        Qlin[:, _I_EFD] += W[:, 1]
        Qlin += np.outer(W[:, 2], a_eta)
        Qlin[:, _I_ONE] += q0
        self.Qlin = Qlin

        # ---- full system dY = A Y + G Phi (rows of the constant entries stay zero) ----
        A = np.zeros((_NY, _NY))
        A[0:4, 4:8] = np.eye(4)
        A[_I_EF, _I_EFD] = 1.0
        A[_I_EFD] = a_eta
        A[4:8] = Minv @ Qlin
        J = tp.drivetrain_inertia
        N = tp.gearbox_ratio
        A[_I_OM, _I_TAU] = -N / J
        G = np.zeros((_NY, _NF))
        G[4:8] = Minv @ Gq
        G[_I_OM, _F_Q] = 1.0 / J
        if p.rotor_locked:
            A[_I_OM] = 0.0
            G[_I_OM] = 0.0
        G[_I_VR, _F_W] = 1.0 / (p.rotor_avg_tau_factor * tp.rotor_radius)
        self.A, self.G, self.Minv = A, G, Minv
        self.AG = np.hstack([A, G])

        # ---- aerodynamics: table on a uniform TSR grid ----
        R = tp.rotor_radius
        area = math.pi * R**2
        self.R = R
        self.kT = 0.5 * tp.air_density * area
        self.kQ = 0.5 * tp.air_density * area * R
        tsr = np.asarray(rotor.tsr, float)
        dtsr = 0.05
        n_f = int(round((tsr[-1] - tsr[0]) / dtsr)) + 1
        self.tsr_f = np.linspace(tsr[0], tsr[-1], n_f)
        self.tsr0 = float(self.tsr_f[0])
        self.inv_dtsr = 1.0 / (self.tsr_f[1] - self.tsr_f[0])
        self.ntsr_max = n_f - 1.000001
        pitch = np.asarray(rotor.pitch, float)
        ct = np.array([np.interp(self.tsr_f, tsr, rotor.ct[:, j]) for j in range(pitch.size)]).T * self.kT
        cq = np.array([np.interp(self.tsr_f, tsr, rotor.cq[:, j]) for j in range(pitch.size)]).T * self.kQ
        # uniform pitch grid (exact for a uniform table such as the IEA-15 one)
        dpitch = float(np.min(np.diff(pitch)))
        n_p = int(round((pitch[-1] - pitch[0]) / dpitch)) + 1
        pitch_u = np.linspace(pitch[0], pitch[-1], n_p)
        ct = np.array([np.interp(pitch_u, pitch, row) for row in ct])
        cq = np.array([np.interp(pitch_u, pitch, row) for row in cq])
        pitch = pitch_u
        self.pitch_grid = pitch
        self.inv_dpitch = 1.0 / (pitch[1] - pitch[0])
        self.pitch_off = pitch[0] * self.inv_dpitch
        self.npitch_max = n_p - 1.000001
        self.base_off = np.array([[0], [n_f]])
        # per TSR cell: value and increment of kT*Ct, kQ*Cq -> (n_tsr_f, n_pitch, 4)
        val = np.stack([ct, cq], axis=-1)
        inc = np.zeros_like(val)
        inc[:-1] = val[1:] - val[:-1]
        # flat (4, n_pitch * n_tsr_f): column p * n_tsr_f + i is pitch node p, TSR node i
        self.tab_flat = np.ascontiguousarray(
            np.transpose(np.concatenate([val, inc], axis=-1), (2, 1, 0))).reshape(4, -1)

        # ---- linear combinations evaluated once per RHS: Lc = Cm @ Y ----
        Cm = np.zeros((7, _NY))
        Cm[0, _I_TH], Cm[0, _I_ONE] = 1.0, p.shaft_tilt               # cos -> cos(alpha + theta)
        Cm[1, _I_TH], Cm[1, _I_ONE] = 1.0, p.shaft_tilt - math.pi / 2  # cos -> sin(alpha + theta)
        Cm[2, _I_TH], Cm[2, _I_ONE] = 1.0, -math.pi / 2                # cos -> sin(theta)
        Cm[3, _I_TH] = 1.0                                             # cos -> cos(theta)
        Cm[4, _I_VR] = 1.0 / ca                                        # (V_r - v_hub) / cos(alpha)
        Cm[4, 4], Cm[4, 6], Cm[4, 7] = -1.0 / ca, -self.hub_z / ca, -phi_hub / ca
        Cm[5, _I_OM] = R * self.inv_dtsr                               # Omega R / dtsr
        Cm[6, _I_VH], Cm[6, _I_VR] = 1.0, -1.0                         # V_hub - V_r
        self.Cm = Cm
        self.tsr_off = self.tsr0 * self.inv_dtsr

        # ---- tower-base moment sums (bodies above the base: tower + RNA) ----
        sel = np.arange(B.shape[0]) >= 1
        mt, xt, zt, pt, dpt, It, _ = B[sel].T
        rz = zt - Hb
        self.tb = dict(R1=float((mt * rz).sum()), R2=float((mt * rz * zt).sum()),
                       R3=float((mt * rz * pt).sum()), Rx0=float((mt * xt).sum()),
                       Rxq=float((mt * pt).sum()), Rxx=float((mt * xt * xt).sum()),
                       I=float(It.sum()), Idp=float((It * dpt).sum()),
                       arm_T=(self.hub_z - Hb) * ca + self.hub_x * sa)
        self.Ht, self.Hb = Ht, Hb
        self.S_z, self.S_x, self.S_phi, self.S_psi = S_z, S_x, S_phi, S_psi

        # ---- outputs O = Mo @ Z, Z = [Y; accelerations; Phi; a0x; a0z; a0z q; tau Omega; V_n] ----
        tbd = self.tb
        Mo = np.zeros((len(_OUTPUT_NAMES), _NZ))
        row = {k: i for i, k in enumerate(_OUTPUT_NAMES)}
        Mo[row["wind"], _I_VH] = 1.0
        Mo[row["wind_rotor"], _Z_VN] = ca
        Mo[row["wave"], _I_ETA] = 1.0
        for k, i in (("surge", 0), ("heave", 1), ("ptfm_pitch", 2), ("tt_disp", 3)):
            Mo[row[k], i] = 1.0
        Mo[row["gen_speed"], _I_OM] = N
        Mo[row["rot_speed"], _I_OM] = 1.0
        Mo[row["gen_torque"], _I_TAU] = 1.0
        Mo[row["gen_power"], _Z_PW] = N * tp.generator_efficiency
        tdd, qdd = _Z_D + 2, _Z_D + 3
        r = row["twr_bs_my"]
        Mo[r, _Z_PHI + _F_T] = tbd["arm_T"]
        Mo[r, _Z_PHI + _F_TQ] = sa * phi_hub
        Mo[r, _Z_PHI + _F_S] = g * tbd["R1"]
        Mo[r, _Z_A0X] = -tbd["R1"]
        Mo[r, tdd] = -(tbd["R2"] + tbd["Rxx"] + tbd["I"])
        Mo[r, qdd] = -(tbd["R3"] + tbd["Idp"])
        Mo[r, _Z_PHI + _F_C] = g * tbd["Rx0"]
        Mo[r, _Z_PHI + _F_QC] = g * tbd["Rxq"]
        Mo[r, _Z_A0Z] = tbd["Rx0"]
        Mo[r, _Z_A0ZQ] = tbd["Rxq"]
        r = row["tt_acc"]
        Mo[r, _Z_A0X], Mo[r, tdd], Mo[r, qdd] = 1.0, Ht, 1.0
        r = row["nac_rot_acc"]
        Mo[r, tdd], Mo[r, qdd] = 1.0, dphi_top
        r = row["rot_thrust"]
        Mo[r, _Z_PHI + _F_T] = 1.0
        Mo[r, _Z_PHI + _F_SA] = m_rot * g
        Mo[r, _Z_A0X] = -m_rot * ca
        Mo[r, tdd] = -m_rot * ca * self.hub_z
        Mo[r, qdd] = -m_rot * ca * phi_hub
        self.Mo = Mo


class ReferencePlant:
    """Nonlinear reduced-order IEA-15-240-RWT / VolturnUS-S plant for a batch of simulations.

    A high-fidelity *stand-in* for OpenFAST (see the module docstring for the equations);
    implements :class:`dfsm_core.plants.base.Plant`.

    Parameters
    ----------
    params : ReferencePlantParams, optional
        Model parameters (default: the nominal IEA-15 / VolturnUS-S).
    rotor : RotorPerformance, optional
        Cp/Ct/Cq table; default :func:`default_rotor_performance`.

    Notes
    -----
    Inputs of :meth:`advance`: hub-height wind ``wind`` [m/s] (fixed point, like Wind1VelX),
    wave elevation ``wave`` [m] at the platform, generator torque ``gen_torque`` [N m] (HSS) and
    collective blade pitch ``pitch`` [rad], all shape ``(n,)`` and held over the step. The
    commands act directly (no actuator model), as ServoDyn does with a DLL controller.

    Examples
    --------
    >>> plant = ReferencePlant()
    >>> plant.reset(np.array([12.0, 14.0]), np.zeros(2))
    >>> ss = plant.steady_state([12.0, 14.0])
    >>> plant.advance(0.01, np.array([12.0, 14.0]), np.zeros(2), ss["gen_torque"], ss["pitch"])
    >>> y = plant.outputs()["ptfm_pitch"]
    """

    output_names: tuple[str, ...] = _OUTPUT_NAMES

    def __init__(self, params: ReferencePlantParams | None = None, rotor: RotorPerformance | None = None) -> None:
        if params is None:
            params = ReferencePlantParams()
        if not isinstance(params, ReferencePlantParams):
            raise TypeError(f"params must be a ReferencePlantParams; got {type(params).__name__}")
        if rotor is None:
            rotor = default_rotor_performance()
        if not isinstance(rotor, RotorPerformance):
            raise TypeError(f"rotor must be a RotorPerformance; got {type(rotor).__name__}")
        self.params = params
        self.rotor = rotor
        self._m = _Model(params, rotor)
        tp = params.turbine
        self._rated_speed = tp.rated_rotor_speed
        self._rated_gen_torque = tp.rated_power / (tp.generator_efficiency * tp.rated_gen_speed)
        if params.tsr_opt is None:
            tsr_f = self._m.tsr_f
            cp = self.rotor.Cp(tsr_f, np.full_like(tsr_f, params.fine_pitch))
            self._tsr_opt = float(tsr_f[int(np.argmax(cp))])
        else:
            self._tsr_opt = float(params.tsr_opt)
        self._Y: np.ndarray | None = None
        self._n = 0

    # ------------------------------------------------------------------ properties
    @property
    def n(self) -> int:
        """Batch size set by the last :meth:`reset` (0 before)."""
        return self._n

    @property
    def rated_gen_torque(self) -> float:
        """Generator torque at rated power and speed [N m] (HSS)."""
        return self._rated_gen_torque

    @property
    def tsr_opt(self) -> float:
        """Region-2 tip-speed ratio of the steady schedule [-]."""
        return self._tsr_opt

    def mass_properties(self) -> dict[str, float]:
        """Mass properties of the system at the current column spacing.

        Returns
        -------
        dict
            ``total_mass`` [kg], ``platform_mass`` [kg], ``platform_cm_z`` [m],
            ``platform_pitch_inertia`` [kg m^2] (about its CM), ``pitch_inertia_prp`` [kg m^2]
            (whole system about the platform reference point, without added mass),
            ``tower_mass``, ``rna_mass``, ``rotor_mass`` [kg], ``cm_z`` [m] (system CM),
            ``displaced_volume`` [m^3], ``pitch_stiffness`` [N m/rad] (hydrostatic + mooring +
            gravity, linear), ``heave_stiffness`` [N/m], ``tower_modal_stiffness`` [N/m].
        """
        m = self._m
        k55 = m.Kq[2, 2] - m.g * m.S_z
        return dict(total_mass=m.total_mass, platform_mass=m.platform_mass, platform_cm_z=m.platform_cm_z,
                    platform_pitch_inertia=m.platform_inertia, pitch_inertia_prp=m.pitch_inertia_prp,
                    tower_mass=m.tower_mass, rna_mass=m.rna_mass, rotor_mass=m.rotor_mass, cm_z=m.cm_z,
                    displaced_volume=m.volume, pitch_stiffness=float(k55), heave_stiffness=float(m.Kq[1, 1]),
                    tower_modal_stiffness=float(m.k_q))

    def natural_periods(self) -> dict[str, float]:
        """Undamped natural periods [s] of the structure linearized at rest (rotor parked, no aero).

        Keys ``surge``, ``heave``, ``pitch``, ``tower_fa`` (each mode assigned to the DOF with
        the largest share of modal kinetic energy).
        """
        m = self._m
        K = m.Kq.copy()
        K[2, 2] -= m.g * m.S_z
        K[2, 3] -= m.g * m.S_phi
        K[3, 2] -= m.g * m.S_phi
        w2, V = np.linalg.eig(np.linalg.solve(m.M, K))
        out = {}
        for k in range(4):
            v = V[:, k].real
            e = v * (m.M @ v)
            out[("surge", "heave", "pitch", "tower_fa")[int(np.argmax(np.abs(e)))]] = 2 * np.pi / math.sqrt(w2[k].real)
        return out

    # ------------------------------------------------------------------ aerodynamics helpers
    def _pitch_index(self, pitch: np.ndarray):
        """Table columns and weight for pitch [rad] (linear in pitch, clamped to the table).

        Returns ``(base, w)``: ``base`` (2, n) are the flat column offsets of the two bracketing
        pitch nodes in :attr:`_Model.tab_flat`, ``w`` (n,) the weight of the upper one.
        """
        m = self._m
        u = np.asarray(pitch, float) * m.inv_dpitch
        u -= m.pitch_off
        np.fmax(u, 0.0, out=u)  # NaN -> 0 (a NaN pitch is caught in advance)
        np.fmin(u, m.npitch_max, out=u)
        j = u.astype(np.intp)
        u -= j
        j *= m.tsr_f.size
        return j + m.base_off, u

    def _coeffs(self, tsr, pitch):
        """``(kT Ct, kQ Cq)`` at ``tsr`` and ``pitch`` with the interpolation of the dynamics."""
        m = self._m
        tsr = np.asarray(tsr, float)
        pitch = np.broadcast_to(np.asarray(pitch, float), tsr.shape)
        base, w = self._pitch_index(pitch.ravel())
        fi = np.clip(tsr.ravel() * m.inv_dtsr - m.tsr_off, 0.0, m.ntsr_max)
        i0 = fi.astype(np.intp)
        f = fi - i0
        c2 = m.tab_flat.take(base + i0, axis=1)
        cell = c2[:, 0] + (c2[:, 1] - c2[:, 0]) * w
        c = cell[0:2] + cell[2:4] * f
        return c[0].reshape(tsr.shape), c[1].reshape(tsr.shape)

    # ------------------------------------------------------------------ steady state
    def _schedule(self, v_n: np.ndarray):
        """Steady rotor speed, pitch and generator torque for rotor-normal wind ``v_n``.

        Region 1.5/2: ``Omega = clip(tsr_opt V / R, min, rated)`` at fine pitch. If the aero
        torque there exceeds the rated torque, the torque saturates at rated and the rotor
        speeds up until the aero torque falls to it (region 2.5); if that needs more than rated
        speed, the speed is rated and the pitch is raised until the aero torque equals the rated
        torque (region 3). Fixed-count bisections keep batched and single evaluations identical.
        """
        p, tp = self.params, self.params.turbine
        R = self._m.R
        N = tp.gearbox_ratio
        v = np.maximum(v_n, 1e-3)
        v2 = v * v
        om_r = self._rated_speed
        q_rated = N * self._rated_gen_torque
        fine = np.full_like(v, p.fine_pitch)

        def q_aero(om, beta):
            return self._coeffs(om * R / v, beta)[1] * v2

        om = np.clip(self._tsr_opt * v / R, tp.min_rotor_speed, om_r)
        beta = fine.copy()
        q = q_aero(om, beta)
        sat = q > q_rated
        if np.any(sat):
            reg3 = sat & (q_aero(np.full_like(v, om_r), fine) > q_rated)
            lo, hi = om.copy(), np.full_like(v, om_r)
            for _ in range(60):  # region 2.5: speed at which the aero torque equals rated
                mid = 0.5 * (lo + hi)
                big = q_aero(mid, fine) > q_rated
                lo = np.where(big, mid, lo)
                hi = np.where(big, hi, mid)
            om = np.where(reg3, om_r, np.where(sat, 0.5 * (lo + hi), om))
            lo = fine.copy()
            hi = np.full_like(v, float(self._m.pitch_grid[-1]))
            for _ in range(60):  # region 3: pitch at which the aero torque equals rated
                mid = 0.5 * (lo + hi)
                big = q_aero(om, mid) > q_rated
                lo = np.where(big, mid, lo)
                hi = np.where(big, hi, mid)
            beta = np.where(reg3, 0.5 * (lo + hi), beta)
            q = np.where(sat, q_rated, q)
        return om, beta, q / N

    def rated_wind_speed(self) -> float:
        """Hub-height wind speed [m/s] at which the steady schedule reaches rated power (and
        rated speed)."""
        lo, hi = 4.0, 20.0
        target = self.params.turbine.rated_power * (1 - 1e-9)
        for _ in range(5):  # vectorized grid refinement: resolution 16 m/s / 40^5
            grid = np.linspace(lo, hi, 41)
            k = int(np.argmax(self.steady_state(grid)["gen_power"] >= target))
            if k == 0:
                raise ValueError("rated power is not reached between 4 and 20 m/s in the steady schedule")
            lo, hi = float(grid[k - 1]), float(grid[k])
        return hi

    def steady_state(self, wind) -> dict[str, np.ndarray]:
        """Steady operating point in constant wind ``wind`` [m/s] (array_like, any shape).

        Below cut-in and above cut-out the rotor is parked (zero speed and torque, pitch
        :attr:`ReferencePlantParams.parked_pitch`). Otherwise the schedule is: region 2 at
        ``tsr_opt`` and fine pitch (rotor speed clipped to [min, rated]); above rated, rated
        speed and the pitch that gives the rated generator torque. Platform and tower are in
        static equilibrium with the resulting thrust (Newton on all static forces); the
        rotor-normal wind depends on the platform pitch, iterated to convergence.

        Returns
        -------
        dict of ndarray
            Each shaped like ``wind``: the canonical outputs (``wind``, ``wind_rotor``,
            ``rot_speed``, ``gen_speed`` [rad/s], ``pitch`` [rad], ``gen_torque`` [N m],
            ``gen_power`` [W], ``rot_thrust`` [N] (OpenFAST RotThrust: aerodynamic thrust plus
            the rotor-weight component along the tilted shaft), ``surge``, ``heave`` [m],
            ``ptfm_pitch`` [rad], ``tt_disp`` [m], ``twr_bs_my`` [N m], ...) plus
            ``aero_thrust`` [N] (along the shaft) and ``tsr`` [-].
        """
        w = np.asarray(wind, dtype=float)
        shape = w.shape
        w = w.ravel()
        if w.size == 0:
            raise DimensionError("wind: steady_state needs at least one wind speed")
        if not np.all(np.isfinite(w)):
            raise DataError("wind: steady_state needs finite wind speeds")
        p, tp = self.params, self.params.turbine
        n = w.size
        parked = (w < tp.cut_in) | (w > tp.cut_out)
        Y = np.zeros((_NY, n))
        Y[_I_ONE] = 1.0
        Y[_I_VR] = w
        Y[_I_VH] = w
        th = np.zeros(n)
        beta = np.full(n, p.parked_pitch)
        for _ in range(6):  # fixed counts: results do not depend on the batch
            v_n = w * np.cos(p.shaft_tilt + th) / self._m.ca
            o, b, t = self._schedule(v_n)
            Y[_I_OM] = np.where(parked, 0.0, o)
            beta = np.where(parked, p.parked_pitch, b)
            Y[_I_TAU] = np.where(parked, 0.0, t)
            Y = self._static_equilibrium(Y, beta)
            th = Y[_I_TH].copy()
        O, extra = self._outputs_of(Y, self._pitch_index(beta), beta, extras=True)
        res = dict(zip(_OUTPUT_NAMES, O))
        res.update(extra)
        return {k: np.asarray(v, float).reshape(shape) for k, v in res.items()}

    def _static_equilibrium(self, Y: np.ndarray, beta: np.ndarray) -> np.ndarray:
        """Newton iteration on (surge, heave, pitch, tower) with zero velocities."""
        pix = self._pitch_index(beta)
        Y = Y.copy()
        Y[4:8] = 0.0
        Y[_I_EF:_I_EFD + 1] = 0.0
        Y[_I_ETA] = 0.0
        A, G = self._m.A, self._m.G
        def acc(Yx):
            return (A[4:8] @ Yx + G[4:8] @ self._features(Yx, pix)[0])
        eps = np.array([1e-4, 1e-4, 1e-6, 1e-5])
        for _ in range(10):
            F = acc(Y)
            Jm = np.empty((Y.shape[1], 4, 4))
            for j in range(4):
                Yp = Y.copy()
                Yp[j] += eps[j]
                Jm[:, :, j] = ((acc(Yp) - F) / eps[j]).T
            dx = np.linalg.solve(Jm, -F.T[:, :, None])[:, :, 0].T
            Y[0:4] += dx
        return Y

    # ------------------------------------------------------------------ dynamics
    def _features(self, Y: np.ndarray, pix, ctx=None, out=None):
        """Nonlinear features Phi (``_NF``, n) of the augmented state ``Y``, the rotor-normal
        wind V_n (n,) and the table context.

        ``pix`` = :meth:`_pitch_index` of the pitch command. Without ``ctx`` the rotor
        coefficients are looked up (piecewise linear in TSR and pitch, clamped to the table) and
        the TSR cell is returned as ``ctx``; with a ``ctx`` from an earlier stage of the same
        step, the coefficients are evaluated on that cell's linear piece (clamped to the table
        range): identical unless the TSR crosses a grid node (0.05 apart) within the step.
        ``out`` (``_NF``, n) receives Phi if given.
        """
        m = self._m
        Lc = m.Cm @ Y
        Phi = np.empty((_NF, Y.shape[1])) if out is None else out
        np.cos(Lc[0:4], out=Phi[0:4])        # cos(a+th), sin(a+th), sin th, cos th
        v_n = Lc[4] * Phi[0]
        av = np.abs(v_n)                     # TSR from |V_n| (reverse flow keeps the table's sign)
        fi = np.maximum(av, 0.1)
        np.divide(Lc[5], fi, out=fi)         # TSR / dtsr
        if ctx is None:
            fi -= m.tsr_off
            np.fmax(fi, 0.0, out=fi)         # also maps NaN to 0 (the NaN propagates via v_n)
            np.fmin(fi, m.ntsr_max, out=fi)
            i0 = fi.astype(np.intp)
            fi -= i0
            base, w = pix
            c2 = m.tab_flat.take(base + i0, axis=1)   # (4, 2, n): both pitch nodes
            cell = c2[:, 1] - c2[:, 0]
            cell *= w
            cell += c2[:, 0]
            ctx = (cell, m.tsr_off + i0, -1.0 * i0, m.ntsr_max - i0)
        else:
            cell, off, f_lo, f_hi = ctx
            fi -= off
            np.fmax(fi, f_lo, out=fi)
            np.fmin(fi, f_hi, out=fi)
        TQ = Phi[4:6]
        np.multiply(cell[2:4], fi, out=TQ)
        TQ += cell[0:2]
        av *= v_n
        TQ *= av
        np.multiply(Phi[4], Phi[0:2], out=Phi[6:8])
        np.multiply(Phi[4], Y[3], out=Phi[8])
        np.multiply(Y[3], Phi[3], out=Phi[9])
        np.multiply(Y[0], Y[0], out=Phi[10])
        np.multiply(Phi[10], Y[0], out=Phi[11])
        D = Phi[12:15]
        np.abs(Y[4:7], out=D)
        D *= Y[4:7]
        np.maximum(Y[9], self.params.rotor_avg_min_wind, out=Phi[15])
        Phi[15] *= Lc[6]
        return Phi, v_n, ctx

    # ------------------------------------------------------------------ hot path (advance)
    def _make_work(self, n: int) -> None:
        """Preallocate the buffers and views of the RK4 loop for a batch of ``n``."""
        m = self._m
        W = _Work()
        W.YP = np.empty((_NY + _NF, n))
        Yk, Phi = W.YP[:_NY], W.YP[_NY:]
        W.Yk = Yk
        W.Lc = np.empty((m.Cm.shape[0], n))
        W.k = [np.empty((_NY, n)) for _ in range(3)]
        W.v_n, W.av, W.fi = np.empty(n), np.empty(n), np.empty(n)
        W.views = (W.Lc, W.Lc[0:4], W.Lc[4], W.Lc[5], W.Lc[6], Yk[0], Yk[3], Yk[9], Yk[4:7],
                   Phi[0:4], Phi[0], Phi[0:2], Phi[3], Phi[4:6], Phi[4], Phi[6:8], Phi[8], Phi[9],
                   Phi[10], Phi[11], Phi[12:15], Phi[15])
        self._work = W

    def _features_hot(self, ctx=None, pix=None):
        """:meth:`_features` of ``W.Yk`` into the work buffers; with ``ctx=None`` the table
        lookup at ``pix`` is done and the new context returned."""
        W = self._work
        m = self._m
        (Lc, Lc03, Lc4, Lc5, Lc6, y0, y3, y9, y46, p03, p0, p01, p3, p45, p4, p67, p8, p9,
         p10, p11, pD, p15) = W.views
        v_n, av, fi = W.v_n, W.av, W.fi
        np.matmul(m.Cm, W.Yk, out=Lc)
        np.cos(Lc03, out=p03)
        np.multiply(Lc4, p0, out=v_n)
        np.abs(v_n, out=av)
        np.maximum(av, 0.1, out=fi)
        np.divide(Lc5, fi, out=fi)
        if ctx is None:
            fi -= m.tsr_off
            np.fmax(fi, 0.0, out=fi)
            np.fmin(fi, m.ntsr_max, out=fi)
            i0 = fi.astype(np.intp)
            fi -= i0
            base, w = pix
            c2 = m.tab_flat.take(base + i0, axis=1)
            cell = c2[:, 1] - c2[:, 0]
            cell *= w
            cell += c2[:, 0]
            ctx = (cell, m.tsr_off + i0, -1.0 * i0, m.ntsr_max - i0)
            W.i0 = i0
        else:
            cell, off, f_lo, f_hi = ctx
            fi -= off
            np.fmax(fi, f_lo, out=fi)
            np.fmin(fi, f_hi, out=fi)
        np.multiply(cell[2:4], fi, out=p45)
        p45 += cell[0:2]
        av *= v_n
        p45 *= av
        np.multiply(p4, p01, out=p67)
        np.multiply(p4, y3, out=p8)
        np.multiply(y3, p3, out=p9)
        np.multiply(y0, y0, out=p10)
        np.multiply(p10, y0, out=p11)
        np.abs(y46, out=pD)
        pD *= y46
        np.maximum(y9, self.params.rotor_avg_min_wind, out=p15)
        p15 *= Lc6
        return ctx

    # ------------------------------------------------------------------ Plant protocol
    def reset(self, wind: np.ndarray, wave: np.ndarray, *, gen_torque: np.ndarray | None = None,
              pitch: np.ndarray | None = None) -> None:
        """Start ``n = len(wind)`` simulations at the steady operating point of ``wind``.

        Parameters
        ----------
        wind : array_like, shape (n,)
            Hub-height wind [m/s] (also the initial rotor-averaged wind).
        wave : array_like, shape (n,)
            Initial wave elevation [m] (the wave filter starts at rest at this value).
        gen_torque, pitch : array_like, shape (n,), optional
            Initial commands [N m], [rad]; default the steady values of :meth:`steady_state`.
            The structural state is the steady one either way.
        """
        w = np.atleast_1d(np.asarray(wind, dtype=float))
        if w.ndim != 1 or w.size == 0:
            raise DimensionError(f"wind must have shape (n,) with n >= 1; got shape {np.shape(wind)}")
        n = w.size
        eta = self._vec(wave, "wave", n)
        if not np.all(np.isfinite(w)):
            raise DataError("wind: reset needs finite wind speeds")
        if not np.all(np.isfinite(eta)):
            raise DataError("wave: reset needs finite wave elevations")
        ss = self.steady_state(w)
        tau = ss["gen_torque"] if gen_torque is None else self._vec(gen_torque, "gen_torque", n)
        beta = ss["pitch"] if pitch is None else self._vec(pitch, "pitch", n)
        Y = np.zeros((_NY, n))
        for k in ("surge", "heave", "ptfm_pitch", "tt_disp", "rot_speed"):
            Y[_IX[k]] = ss[k]
        Y[_I_VR] = w
        Y[_I_EF] = eta
        Y[_I_ONE] = 1.0
        Y[_I_VH], Y[_I_ETA], Y[_I_TAU] = w, eta, tau
        self._Y = Y
        self._n = n
        self._beta = np.array(beta, dtype=float)
        self._pix = self._pitch_index(self._beta)
        self._out_cache = None
        self._reuse = None
        self._make_work(n)

    def _vec(self, v, name: str, n: int) -> np.ndarray:
        a = np.asarray(v, dtype=float)
        if a.ndim == 0:
            a = np.full(n, float(a))
        if a.shape != (n,):
            raise DimensionError(f"{name} must have shape ({n},); got shape {a.shape}")
        return a

    def _require_reset(self) -> None:
        if self._Y is None:
            raise RuntimeError("ReferencePlant: call reset(wind, wave) before advance/outputs/failed")

    def advance(self, dt: float, wind: np.ndarray, wave: np.ndarray, gen_torque: np.ndarray,
                pitch: np.ndarray) -> None:
        """Integrate every simulation over ``dt`` [s] with the inputs held (RK4 substeps).

        Parameters
        ----------
        dt : float
            Step [s], > 0; split into ``ceil(dt / dt_internal)`` equal RK4 substeps.
        wind, wave, gen_torque, pitch : ndarray, shape (n,)
            Hub-height wind [m/s], wave elevation [m], generator torque [N m], pitch [rad].
            A non-finite value makes that simulation's state non-finite (see :meth:`failed`);
            the other simulations of the batch are not affected.
        """
        if self._Y is None:
            self._require_reset()
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive finite time step [s]; got {dt!r}")
        n = self._n
        Y = self._Y.copy()
        try:
            Y[_I_VH] = wind
            Y[_I_ETA] = wave
            Y[_I_TAU] = gen_torque
            beta = np.array(pitch, dtype=float)
            if beta.shape != (n,):
                beta = self._vec(pitch, "pitch", n)
        except ValueError:
            for name, v in (("wind", wind), ("wave", wave), ("gen_torque", gen_torque), ("pitch", pitch)):
                self._vec(v, name, n)
            raise
        bad = ~np.isfinite(beta)
        if bad.any():
            Y[:, bad] = np.nan
        pix = self._pix = self._pitch_index(beta)
        nsub = int(math.ceil(dt / self.params.dt_internal - 1e-9)) or 1
        h = dt / nsub
        h2, h6 = 0.5 * h, h / 6.0
        AG = self._m.AG
        W = self._work
        # work array YP = [Y_stage; Phi(Y_stage)]: each stage derivative is one product AG @ YP
        YP, Yk, (k1, k2, k3) = W.YP, W.Yk, W.k
        Phi = YP[_NY:]
        hot = self._features_hot
        reuse, self._reuse = self._reuse, None
        for _ in range(nsub):
            Yk[...] = Y
            if reuse is None:
                ctx = hot(None, pix)
            else:
                ctx = self._first_stage_from(reuse, Y, beta, pix)
                reuse = None
            np.matmul(AG, YP, out=k1)
            np.multiply(k1, h2, out=Yk)
            Yk += Y
            hot(ctx)
            np.matmul(AG, YP, out=k2)
            np.multiply(k2, h2, out=Yk)
            Yk += Y
            hot(ctx)
            np.matmul(AG, YP, out=k3)
            k2 += k3
            np.multiply(k3, h, out=Yk)
            Yk += Y
            hot(ctx)
            k1 += AG @ YP
            k2 *= 2.0
            k1 += k2
            k1 *= h6
            Y += k1
        self._Y = Y
        self._beta = beta
        self._out_cache = None
        self._reuse = None

    def _outputs_of(self, Y: np.ndarray, pix, beta: np.ndarray, extras: bool = False):
        """Canonical outputs at augmented state ``Y`` as rows of one array (order
        ``_OUTPUT_NAMES``) and extras (``aero_thrust``, ``tsr``)."""
        m = self._m
        n = Y.shape[1]
        Phi, v_n, _ = self._features(Y, pix)
        d = m.A[4:8] @ Y
        d += m.G[4:8] @ Phi
        Z = np.empty((_NZ, n))
        Z[0:_NY] = Y
        Z[_Z_D:_Z_D + 4] = d
        Z[_Z_PHI:_Z_PHI + _NF] = Phi
        # a0 = platform-frame acceleration of the platform reference point (x, z)
        np.multiply(d[0], Phi[_F_C], out=Z[_Z_A0X])
        Z[_Z_A0X] -= d[1] * Phi[_F_S]
        np.multiply(d[0], Phi[_F_S], out=Z[_Z_A0Z])
        Z[_Z_A0Z] += d[1] * Phi[_F_C]
        np.multiply(Z[_Z_A0Z], Y[3], out=Z[_Z_A0ZQ])
        np.multiply(Y[_I_TAU], Y[_I_OM], out=Z[_Z_PW])
        Z[_Z_VN] = v_n
        O = m.Mo @ Z
        O[_OUTPUT_NAMES.index("pitch")] = beta
        if not extras:
            return O, None
        extra = {"aero_thrust": Phi[_F_T].copy(), "tsr": Y[_I_OM] * m.R / np.maximum(np.abs(v_n), 0.1)}
        return O, extra

    def _first_stage_from(self, reuse, Y: np.ndarray, beta: np.ndarray, pix):
        """Stage-1 features from those :meth:`outputs` computed at the same state.

        Only the wind-filter term (new hub wind) and, if the pitch changed, the rotor
        coefficients at the same TSR cell are recomputed; the result equals a full evaluation.
        """
        m, W = self._m, self._work
        Phi_c, ctx, i0, f, v2, beta_c = reuse
        Phi = W.YP[_NY:]
        Phi[...] = Phi_c
        np.maximum(Y[_I_VR], self.params.rotor_avg_min_wind, out=Phi[15])
        Phi[15] *= Y[_I_VH] - Y[_I_VR]
        if not np.array_equal(beta, beta_c):
            base, w = pix
            c2 = m.tab_flat.take(base + i0, axis=1)
            cell = c2[:, 1] - c2[:, 0]
            cell *= w
            cell += c2[:, 0]
            TQ = Phi[4:6]
            np.multiply(cell[2:4], f, out=TQ)
            TQ += cell[0:2]
            TQ *= v2
            np.multiply(Phi[4], Phi[0:2], out=Phi[6:8])
            np.multiply(Phi[4], Y[3], out=Phi[8])
            ctx = (cell,) + ctx[1:]
        return ctx

    def _outputs_hot(self) -> np.ndarray:
        """:meth:`_outputs_of` of the current state on the work buffers."""
        m, W, Y = self._m, self._work, self._Y
        W.Yk[...] = Y
        ctx = self._features_hot(None, self._pix)
        Phi = W.YP[_NY:]
        # what the first RK4 stage of the next advance can reuse (same state, new inputs)
        self._reuse = (Phi.copy(), ctx, W.i0, W.fi.copy(), W.av.copy(), self._beta)
        d = m.AG[4:8] @ W.YP
        Z = W.Z if hasattr(W, "Z") else np.empty((_NZ, Y.shape[1]))
        W.Z = Z
        Z[0:_NY] = Y
        Z[_Z_D:_Z_D + 4] = d
        Z[_Z_PHI:_Z_PHI + _NF] = Phi
        np.multiply(d[0], Phi[_F_C], out=Z[_Z_A0X])
        Z[_Z_A0X] -= d[1] * Phi[_F_S]
        np.multiply(d[0], Phi[_F_S], out=Z[_Z_A0Z])
        Z[_Z_A0Z] += d[1] * Phi[_F_C]
        np.multiply(Z[_Z_A0Z], Y[3], out=Z[_Z_A0ZQ])
        np.multiply(Y[_I_TAU], Y[_I_OM], out=Z[_Z_PW])
        Z[_Z_VN] = W.v_n
        O = m.Mo @ Z
        O[_OUTPUT_NAMES.index("pitch")] = self._beta
        return O

    def outputs(self) -> Mapping[str, np.ndarray]:
        """Current outputs, canonical names, SI, each shape ``(n,)`` (see :attr:`output_names`).

        Accelerations (``tt_acc``, ``nac_rot_acc``) and loads (``twr_bs_my``, ``rot_thrust``)
        use the state derivative with the inputs of the last step held. ``gen_torque`` and
        ``pitch`` are the commands of the last step; ``wind_rotor`` is the rotor-averaged
        relative wind along the shaft (OpenFAST RtVAvgxh).
        """
        self._require_reset()
        if self._out_cache is None:
            self._out_cache = self._outputs_hot()
        return dict(zip(_OUTPUT_NAMES, self._out_cache.copy()))

    def outputs_openfast(self) -> dict[str, np.ndarray]:
        """:meth:`outputs` under OpenFAST channel names and units (GenSpeed rpm, PtfmPitch deg,
        TwrBsMyt kN-m, NcIMURAys deg/s^2, ...), via :func:`dfsm_core.channels.from_si`."""
        out = {}
        for name, v in self.outputs().items():
            sig = channels.signal(name)
            out[sig.openfast[0]] = channels.from_si(v, sig.openfast_unit)
        return out

    def failed(self) -> np.ndarray:
        """Boolean ``(n,)``: simulations whose state is non-finite or whose rotor speed exceeds
        3x rated (in magnitude)."""
        self._require_reset()
        Y = self._Y
        bad = ~np.all(np.isfinite(Y[:_NS]), axis=0)
        with np.errstate(invalid="ignore"):
            bad |= ~(np.abs(Y[_I_OM]) <= 3.0 * self._rated_speed)
        return bad

    # ------------------------------------------------------------------ state access
    def state(self) -> dict[str, np.ndarray]:
        """Copy of the state by name (:data:`STATE_NAMES`), each shape ``(n,)``, SI."""
        self._require_reset()
        return {k: self._Y[i].copy() for k, i in _IX.items()}

    def set_state(self, **values) -> None:
        """Overwrite named states (keywords from :data:`STATE_NAMES`; scalars or shape ``(n,)``).

        For free-decay studies, e.g. ``plant.set_state(surge=plant.state()["surge"] + 10)``.
        """
        self._require_reset()
        for k, v in values.items():
            if k not in _IX:
                raise ValueError(f"unknown state {k!r}; known: {', '.join(STATE_NAMES)}")
            self._Y[_IX[k]] = self._vec(v, k, self._n)
        self._out_cache = None
        self._reuse = None
