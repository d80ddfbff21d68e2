"""Helpers shared by the benchmarks: locating the reference data, quieting ROSCO's banner."""
from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def shared_data() -> Path:
    """The reference data folder (``$DFSM_SHARED_DATA`` or ``../shared/data``); exits if absent."""
    env = os.environ.get("DFSM_SHARED_DATA")
    for c in ([Path(env)] if env else []) + [ROOT.parent / "shared" / "data"]:
        if (c / "openfast").is_dir():
            return c
    sys.exit("reference data not found: set DFSM_SHARED_DATA or place it at ../shared/data")


@contextlib.contextmanager
def quiet_fortran():
    """Send the process's stdout file descriptor to /dev/null (ROSCO prints banners and warnings)."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def add_fit_options(ap) -> None:
    """The ``FitSpec`` options a benchmark can switch (default: the default FitSpec)."""
    ap.add_argument("--emphasis", type=float, nargs=2, metavar=("F_HZ", "GAIN"), default=None,
                    help="FitSpec.emphasis (default off)")
    ap.add_argument("--smooth-inputs", action="store_true", help="FitSpec.smooth_inputs (default off)")


def fit_options(args) -> dict:
    """FitSpec fields of :func:`add_fit_options`' arguments (only those switched on)."""
    fit = {}
    if args.emphasis is not None:
        fit["emphasis"] = list(args.emphasis)
    if args.smooth_inputs:
        fit["smooth_inputs"] = True
    return fit


def fit_and_validate(train, valid, discon, t_start: float = 100.0, fit: dict | None = None):
    """Fit a DFSM (default FitSpec, or these fields) and replay ``valid`` in closed loop with
    the real ROSCO.

    Returns ``(model, report, fit_seconds)`` and prints the fit line.
    """
    import time

    from dfsm_core.control.rosco import RoscoController
    from dfsm_core.identify import FitSpec, fit_dfsm
    from dfsm_core.validate import validate_dfsm

    t0 = time.perf_counter()
    model = fit_dfsm(train, FitSpec.from_dict(dict(fit or {})))
    fit_s = time.perf_counter() - t0
    print(f"DFSM fitted on {len(train)} runs in {fit_s:.2f} s; wind input {model.structure.inputs[0]}; "
          f"max Re(eig) on the grid {model.report['max_real_eig_grid']:+.4f} 1/s")
    with quiet_fortran():
        rep = validate_dfsm(model, valid, lambda dt, n: RoscoController(discon, dt, n=n), t_start=t_start)
    return model, rep, fit_s
