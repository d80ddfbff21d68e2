"""The one unit of every metric and variable the studies, the API, the CLI and the dashboard show.

Metrics are SI (N m, rad/s, W) except where the name says otherwise (``aep`` in MWh,
``ptfm_pitch_max`` in deg, ratios dimensionless). Tables and CSV headers write a quantity as
``name [unit]`` (:func:`label`); the API names the unit in its OpenAPI descriptions.
"""
from __future__ import annotations

__all__ = ["METRIC_UNITS", "VARIABLE_UNITS", "unit_of", "label", "UNITS_DOC"]

#: Unit of every metric (aggregated over the load cases, and per load case).
METRIC_UNITS: dict[str, str] = {
    "del_t": "N m",            # Weibull-weighted tower-base fore-aft damage-equivalent load
    "del": "N m",              # per load case
    "gen_speed_std": "rad/s",  # generator-speed standard deviation
    "overspeed_ratio": "-",    # max generator speed / rated
    "power_mean": "W",         # mean electrical power
    "aep": "MWh",              # annual energy production (Weibull)
    "ptfm_pitch_max": "deg",   # largest platform pitch
}

#: Unit of the design variables (ROSCO tuning and plant parameters).
VARIABLE_UNITS: dict[str, str] = {
    "omega_pc": "rad/s", "zeta_pc": "-", "Fl_Kp": "s", "ptfm_freq": "rad/s", "column_spacing": "m",
}


def unit_of(name: str) -> str | None:
    """The unit of a metric or variable, or ``None`` when unknown."""
    return METRIC_UNITS.get(name) or VARIABLE_UNITS.get(name)


def label(name: str) -> str:
    """``name [unit]`` (``name`` alone when the unit is unknown)."""
    u = unit_of(name)
    return f"{name} [{u}]" if u else name


#: The units as one sentence (OpenAPI descriptions).
UNITS_DOC = "Units: " + ", ".join(f"{k} [{v}]" for k, v in {**METRIC_UNITS, **VARIABLE_UNITS}.items()) + "."
