"""Rotor performance tables (Cp, Ct, Cq over tip-speed ratio and blade pitch) and turbine scalars."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from ._validation import DataError

__all__ = ["RotorPerformance", "TurbineParams", "read_rotor_performance", "DATA_DIR",
           "default_discon_path", "default_rotor_table_path"]

#: The default turbine shipped with the package (IEA-15-240-RWT on the VolturnUS-S; see
#: ``data/PROVENANCE.md``): ROSCO parameter file and rotor performance table.
DATA_DIR = Path(__file__).resolve().parent / "data"


def default_discon_path() -> Path:
    """The package's ROSCO parameter file of the default turbine (``dfsm_core/data/DISCON.IN``).

    Its ``PerfFileName`` names the rotor table beside it (:func:`default_rotor_table_path`).
    """
    return DATA_DIR / "DISCON.IN"


def default_rotor_table_path() -> Path:
    """The package's rotor performance table of the default turbine (``Cp_Ct_Cq.IEA15MW.txt``)."""
    return DATA_DIR / "Cp_Ct_Cq.IEA15MW.txt"


@dataclass
class RotorPerformance:
    """Steady rotor coefficients on a (tip-speed ratio, pitch) grid.

    Attributes
    ----------
    pitch : ndarray, shape (n_pitch,)
        Blade pitch [rad], increasing.
    tsr : ndarray, shape (n_tsr,)
        Tip-speed ratio [-], increasing.
    cp, ct, cq : ndarray, shape (n_tsr, n_pitch)
        Power, thrust and torque coefficients [-].
    source : str
        File the table came from.
    """

    pitch: np.ndarray
    tsr: np.ndarray
    cp: np.ndarray
    ct: np.ndarray
    cq: np.ndarray
    source: str = "<memory>"

    def __post_init__(self) -> None:
        self._interp = {
            k: RegularGridInterpolator((self.tsr, self.pitch), getattr(self, k), bounds_error=False, fill_value=None)
            for k in ("cp", "ct", "cq")
        }

    def _eval(self, key: str, tsr, pitch) -> np.ndarray:
        tsr = np.clip(np.asarray(tsr, dtype=float), self.tsr[0], self.tsr[-1])
        pitch = np.clip(np.asarray(pitch, dtype=float), self.pitch[0], self.pitch[-1])
        b = np.broadcast_arrays(tsr, pitch)
        pts = np.stack([b[0].ravel(), b[1].ravel()], axis=-1)
        return self._interp[key](pts).reshape(b[0].shape)

    def Cp(self, tsr, pitch) -> np.ndarray:
        """Power coefficient at tip-speed ratio ``tsr`` [-] and pitch ``pitch`` [rad] (clamped to the table)."""
        return self._eval("cp", tsr, pitch)

    def Ct(self, tsr, pitch) -> np.ndarray:
        """Thrust coefficient at ``tsr`` [-] and ``pitch`` [rad] (clamped to the table)."""
        return self._eval("ct", tsr, pitch)

    def Cq(self, tsr, pitch) -> np.ndarray:
        """Torque coefficient at ``tsr`` [-] and ``pitch`` [rad] (clamped to the table)."""
        return self._eval("cq", tsr, pitch)

    def max_cp(self) -> tuple[float, float, float]:
        """``(cp_max, tsr_opt, pitch_opt [rad])`` on the table grid."""
        i, j = np.unravel_index(np.argmax(self.cp), self.cp.shape)
        return float(self.cp[i, j]), float(self.tsr[i]), float(self.pitch[j])


def read_rotor_performance(path: str | Path) -> RotorPerformance:
    """Read a ROSCO rotor performance file (``Cp_Ct_Cq.*.txt``).

    The format: comment lines starting with ``#``; a pitch vector [deg]; a TSR vector; a wind
    speed line; then the Cp, Ct and Cq matrices (rows: TSR, columns: pitch), each after a
    ``#`` header.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataError(f"{path}: cannot read rotor performance table ({exc.strerror})") from None
    blocks: list[list[list[float]]] = []
    current: list[list[float]] | None = None
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("#"):
            current = []
            blocks.append(current)
            continue
        if not s or current is None:
            continue
        try:
            current.append([float(v) for v in s.split()])
        except ValueError:
            raise DataError(f"{path}: not a number in line {line[:60]!r}") from None
    blocks = [b for b in blocks if b]
    if len(blocks) < 6:
        raise DataError(f"{path}: expected pitch, TSR, wind, Cp, Ct and Cq blocks; found {len(blocks)}")
    pitch_deg = np.array(blocks[0][0])
    tsr = np.array(blocks[1][0])
    mats = [np.array(b) for b in blocks[3:6]]
    for name, m in zip(("Cp", "Ct", "Cq"), mats):
        if m.shape != (tsr.size, pitch_deg.size):
            raise DataError(
                f"{path}: {name} matrix has shape {m.shape}; expected ({tsr.size}, {pitch_deg.size})"
            )
    return RotorPerformance(np.deg2rad(pitch_deg), tsr, mats[0], mats[1], mats[2], str(path))


@dataclass(frozen=True)
class TurbineParams:
    """Scalars of a wind turbine that the tuning and the reference plant need (SI units).

    Defaults are the IEA Wind 15-MW reference turbine on the UMaine VolturnUS-S
    (Gaertner et al. 2020, NREL/TP-5000-75698) exactly as the ROSCO toolbox tunes it
    (``Examples/Tune_Cases/IEA15MW.yaml`` of rosco 2.10.6 plus the OpenFAST deck's ElastoDyn,
    ServoDyn and .fst files); with them :mod:`dfsm_core.control.tuning` reproduces the
    toolbox's DISCON files. Each field's comment names its unit and source.
    """

    rotor_radius: float = 120.97         #: [m] ElastoDyn TipRad (= DISCON WE_BladeRadius)
    hub_height: float = 150.0            #: [m] nominal hub height (wind reference point)
    gearbox_ratio: float = 1.0           #: [-] direct drive (ElastoDyn GBRatio)
    rated_power: float = 15.0e6          #: electrical [W]
    rated_rotor_speed: float = 0.7916813478  #: [rad/s] (7.56 rpm; tuning yaml)
    min_rotor_speed: float = 0.523598775     #: [rad/s] (5 rpm; tuning yaml vs_minspd)
    generator_efficiency: float = 0.95756  #: [-] ServoDyn GenEff (= DISCON VS_GenEff / 100)
    rotor_inertia: float = 310619488.0    #: rotor (hub + blades) about the shaft [kg m^2] (yaml)
    generator_inertia: float = 1836784.0  #: generator about the HSS [kg m^2] (ElastoDyn GenIner)
    air_density: float = 1.225            #: [kg/m^3] (.fst AirDens)
    max_pitch_rate: float = 0.0349        #: [rad/s] (yaml; = DISCON PC_MaxRat)
    max_torque_rate: float = 4.5e6        #: [N m / s]
    cut_in: float = 3.0                   #: [m/s] (yaml v_min)
    cut_out: float = 25.0                 #: [m/s] (yaml v_max)
    rated_wind_speed: float = 10.74       #: [m/s] (yaml v_rated)
    tsr_operational: float = 9.0          #: below-rated tip-speed-ratio set point [-] (yaml)
    tower_height: float = 144.386         #: tower top above MSL [m] (ElastoDyn TowerHt)
    min_pitch: float = 0.0                #: fine (minimum) blade pitch [rad] (yaml min_pitch)
    gearbox_efficiency: float = 1.0       #: [-] (ElastoDyn GBoxEff / 100)

    @property
    def drivetrain_inertia(self) -> float:
        """Total inertia referred to the low-speed shaft [kg m^2]."""
        return self.rotor_inertia + self.generator_inertia * self.gearbox_ratio**2

    @property
    def rated_gen_speed(self) -> float:
        """Rated generator speed [rad/s]."""
        return self.rated_rotor_speed * self.gearbox_ratio

    @property
    def rated_torque(self) -> float:
        """Rated generator torque on the HSS [N m]: ``rated_power / (eff * rated_gen_speed)``."""
        return self.rated_power / (self.generator_efficiency * self.rated_gen_speed)
