"""The physical band a closed-loop run must stay in, derived from the controller's parameters.

A surrogate driven in closed loop can diverge while every number stays finite (generator
speed running backwards, negative power of tens of MW). :class:`OperatingLimits` is the band
outside which :func:`dfsm_core.simulate.simulate` marks a run failed:

- generator speed below 0, or above ``overspeed_factor`` times the controller's overspeed
  limit (ROSCO ``SD_MaxGenSpd`` when the file has it, else 1.2 x ``PC_RefSpd``; the rated
  speed itself when it has neither);
- generator power below ``-power_tol`` times the rated power (``VS_RtPwr``);
- blade pitch outside the actuator limits ``[PC_MinPit, PC_MaxPit]`` widened by ``pitch_tol``.

For the IEA-15 ROSCO file (``SD_MaxGenSpd`` 0.95 rad/s, rated power 15 MW, pitch 0-90 deg) the
band is generator speed 0-11.8 rpm, power above -0.15 MW, pitch -1 to 91 deg.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = ["OperatingLimits", "controller_limits"]


@dataclass(frozen=True)
class OperatingLimits:
    """Failure band of a closed-loop run (SI units).

    Attributes
    ----------
    gen_speed_max : float
        Generator speed above which the run fails [rad/s].
    gen_speed_min : float
        Generator speed below which it fails [rad/s] (0: the rotor turning backwards).
    power_min : float
        Generator power below which it fails [W] (a small negative tolerance).
    pitch_min, pitch_max : float
        Blade pitch band [rad] (the actuator limits, slightly widened).
    basis : str
        What the overspeed bound was derived from (for the failure reason).
    """

    gen_speed_max: float
    gen_speed_min: float = 0.0
    power_min: float = -math.inf
    pitch_min: float = -math.inf
    pitch_max: float = math.inf
    basis: str = ""

    @classmethod
    def from_discon(cls, d, *, overspeed_factor: float = 1.3, power_tol: float = 0.01,
                    pitch_tol: float = math.radians(1.0)) -> "OperatingLimits":
        """The band of a ROSCO parameter file (a :class:`~dfsm_core.control.discon.DisconFile`)."""

        def num(name):
            v = d.get(name)
            try:
                v = float(v[0] if hasattr(v, "__len__") else v)
            except (TypeError, ValueError, IndexError):
                return None
            return v if math.isfinite(v) else None

        sd = num("SD_MaxGenSpd")
        ref = num("PC_RefSpd") or num("VS_RefSpd")
        if sd is not None and sd > 0:
            base, basis = sd, "SD_MaxGenSpd"
        elif ref is not None and ref > 0:
            base, basis = 1.2 * ref, "1.2 x PC_RefSpd"
        else:
            base, basis = math.inf, "none"
        rated = num("VS_RtPwr")
        lo, hi = num("PC_MinPit"), num("PC_MaxPit")
        return cls(gen_speed_max=overspeed_factor * base,
                   power_min=-power_tol * rated if rated and rated > 0 else -math.inf,
                   pitch_min=lo - pitch_tol if lo is not None else -math.inf,
                   pitch_max=hi + pitch_tol if hi is not None else math.inf,
                   basis=f"{overspeed_factor:g} x {basis}")

    @classmethod
    def from_path(cls, path, **kw) -> "OperatingLimits":
        from .discon import read_discon

        return cls.from_discon(read_discon(path), **kw)

    def widest(self, other: "OperatingLimits") -> "OperatingLimits":
        """The band containing both (for a batch of several controllers)."""
        return OperatingLimits(max(self.gen_speed_max, other.gen_speed_max),
                               min(self.gen_speed_min, other.gen_speed_min),
                               min(self.power_min, other.power_min), min(self.pitch_min, other.pitch_min),
                               max(self.pitch_max, other.pitch_max),
                               self.basis if self.gen_speed_max >= other.gen_speed_max else other.basis)


def controller_limits(controller: Any) -> OperatingLimits | None:
    """The band of a controller: its ``limits`` attribute, or the widest of its ``members``'."""
    lim = getattr(controller, "limits", None)
    if isinstance(lim, OperatingLimits):
        return lim
    members = getattr(controller, "members", None)
    if members:
        out = None
        for m in members:
            lm = controller_limits(m)
            if lm is None:
                return None
            out = lm if out is None else out.widest(lm)
        return out
    return None
