"""The package is self-contained: a clone with no ``../shared`` and no ``DFSM_SHARED_DATA`` runs
the demo's study (``make demo`` = ``dfsm run examples/controller_mf.yaml``, shortened here).

The project's packages are copied into a fresh temporary folder (whose parents hold no
``shared/``), the environment drops ``DFSM_SHARED_DATA`` and ``python -m service.cli run`` runs
from there; the default turbine (ROSCO DISCON.IN, rotor table) must come from
``dfsm_core/data``.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]


def _clone(dest: Path) -> Path:
    for pkg in ("dfsm_core", "service", "workers", "migrations", "examples"):
        # copy2 keeps mtimes, so numba's on-disk cache of the kernels stays valid in the copy
        shutil.copytree(ROOT / pkg, dest / pkg, copy_function=shutil.copy2)
    return dest


def _env(clone: Path) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("REDIS_URL", "DFSM_REDIS_URL", "DATABASE_URL", "DFSM_DATABASE_URL", "DFSM_ARTIFACT_DIR",
                        "DFSM_SHARED_DATA")}
    env["PYTHONPATH"] = str(clone)
    return env


def test_demo_study_runs_without_shared_data(tmp_path):
    clone = _clone(tmp_path / "clone")
    assert not any((p / "shared").exists() for p in clone.parents), "the clone must have no ../shared"
    env = _env(clone)
    where = subprocess.run([sys.executable, "-c", "import dfsm_core, service; print(dfsm_core.__file__)"],
                           cwd=clone, env=env, capture_output=True, text=True, timeout=60)
    assert where.stdout.strip().startswith(str(clone)), where.stdout + where.stderr

    spec = yaml.safe_load((clone / "examples" / "controller_mf.yaml").read_text())
    spec["load_cases"].update({"mean_winds": [14], "duration": 120, "transient": 30})
    spec["dfsm"]["build"]["fit"].update({"transient": 30, "min_duration": 30})
    spec["optimizer"]["max_hf"] = 5  # x0 and its 4 forward-difference points: enough to show it runs
    (clone / "demo.yaml").write_text(yaml.safe_dump(spec))

    out = subprocess.run([sys.executable, "-m", "service.cli", "run", "demo.yaml", "--json"], cwd=clone, env=env,
                         capture_output=True, text=True, timeout=900)
    assert "DISCON.IN found" not in out.stderr and "Cp_Ct_Cq" not in out.stderr, out.stderr
    assert out.returncode in (0, 3), out.stdout + out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["status"] == "done", res
    assert res["hf_rows"] >= 1
    assert set(res["optimum"]["x"]) == {"omega_pc", "zeta_pc", "Fl_Kp", "ptfm_freq"}


def test_every_example_builds_without_shared_data(tmp_path):
    """Every example study validates and builds its evaluator (default turbine included) in the
    bare clone: what the Docker image, which ships no reference data, runs."""
    clone = _clone(tmp_path / "clone")
    code = (
        "import glob, json\n"
        "from dfsm_core.studies import build_study, load_study\n"
        "out = {}\n"
        "for p in sorted(glob.glob('examples/*.yaml')):\n"
        "    spec = load_study(p)\n"
        "    # the evaluator without its DFSM fit (that is an HF run): template, rotor table, backend\n"
        "    _, ev, _ = build_study(spec.replace(fidelity='high', kind='controller'))\n"
        "    out[p] = str(ev.template.path)\n"
        "print(json.dumps(out))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=clone, env=_env(clone), capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    built = json.loads(r.stdout.strip().splitlines()[-1])
    assert len(built) >= 5, built
    templates = {v for v in built.values() if v}
    assert templates and all(t.startswith(str(clone / "dfsm_core" / "data")) for t in templates), built
