"""Controllers for the closed-loop simulation engine.

- :mod:`.base`: the batched controller protocol (:class:`Controller`) and its
  :class:`Measurements` / :class:`Commands`.
- :mod:`.rosco`: :class:`RoscoController`, the real compiled ROSCO library driven through
  its DISCON interface.
- :mod:`.fast`: :class:`FastRosco`, a ROSCO-compatible controller for many simulations at once
  (its control law compiled with numba, :mod:`dfsm_core._kernels`).
- :mod:`.discon`, :mod:`.tuning`: ROSCO parameter files and the tuning x_c -> parameters.
- :mod:`.replay`: :class:`ReplayController`, recorded commands (open loop).
"""
from __future__ import annotations

from .base import MEASUREMENT_FIELDS, Commands, Controller, Measurements
from .discon import DisconFile, read_discon
from .fast import FastRosco, FastRoscoError
from .replay import ReplayController
from .rosco import AVRSWAP_SIZE, RoscoController, RoscoError, default_library_path, read_discon_value
from .tuning import controller_bounds, tune_controller, tuned_discon

__all__ = [
    "Controller",
    "Measurements",
    "Commands",
    "MEASUREMENT_FIELDS",
    "RoscoController",
    "RoscoError",
    "AVRSWAP_SIZE",
    "default_library_path",
    "read_discon_value",
    "FastRosco",
    "FastRoscoError",
    "ReplayController",
    "DisconFile",
    "read_discon",
    "tuned_discon",
    "tune_controller",
    "controller_bounds",
]
