"""Shared fixtures.

``shared_data`` locates the reference data set (real OpenFAST runs, the OpenFAST deck and
ROSCO tuning files). It is looked for in ``$DFSM_SHARED_DATA`` or ``../shared/data`` from
the project root. In CI it is always there; in a clone without it, the tests that need it
skip and say so.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _find_shared_data() -> Path | None:
    env = os.environ.get("DFSM_SHARED_DATA")
    candidates = [Path(env)] if env else []
    candidates.append(ROOT.parent / "shared" / "data")
    for c in candidates:
        if (c / "openfast").is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of the reference data folder (``openfast/``, ``openfast-deck/``, ``rosco-tuning/``)."""
    found = _find_shared_data()
    if found is None:
        pytest.skip(
            "reference data not found: set DFSM_SHARED_DATA or place it at ../shared/data "
            "(real OpenFAST runs and ROSCO tuning files used by these tests)"
        )
    return found


@pytest.fixture(scope="session")
def openfast_dir(shared_data: Path) -> Path:
    """Folder of the real OpenFAST runs of the IEA-15 VolturnUS-S."""
    return shared_data / "openfast"


def _find_shared_bin() -> Path | None:
    env = os.environ.get("DFSM_SHARED_DATA")
    candidates = [Path(env) / ".." / "bin"] if env else []
    candidates.append(ROOT.parent / "shared" / "bin")
    for c in candidates:
        if (c / "openfast").is_file() and os.access(c / "openfast", os.X_OK):
            return c.resolve()
    return None


@pytest.fixture(scope="session")
def shared_bin() -> Path:
    """Folder of the OpenFAST v5 and TurbSim executables built for this machine kind
    (``openfast``, ``turbsim``: wrappers that set their library path)."""
    found = _find_shared_bin()
    if found is None:
        pytest.skip(
            "OpenFAST/TurbSim executables not found: set DFSM_SHARED_DATA (its ../bin) or place them at "
            "../shared/bin (the real-OpenFAST tests need them)"
        )
    return found


@pytest.fixture(scope="session")
def openfast_exe(shared_bin: Path) -> Path:
    """The real OpenFAST executable (``../shared/bin/openfast``)."""
    return shared_bin / "openfast"


@pytest.fixture(scope="session")
def turbsim_exe(shared_bin: Path) -> Path:
    """The real TurbSim executable (``../shared/bin/turbsim``)."""
    p = shared_bin / "turbsim"
    if not p.is_file():
        pytest.skip(f"TurbSim executable not found at {p}")
    return p


@pytest.fixture(scope="session")
def openfast_deck(shared_data: Path) -> Path:
    """The runnable IEA-15 UMaineSemi OpenFAST v5 deck (template, never modified)."""
    p = shared_data / "openfast-deck" / "IEA-15-240-RWT-UMaineSemi" / "IEA-15-240-RWT-UMaineSemi.fst"
    if not p.is_file():
        pytest.skip(f"OpenFAST deck not found at {p}")
    return p
