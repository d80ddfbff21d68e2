"""``dfsm run STUDY.yaml`` end to end, as a user runs it: a fresh folder, no Redis, no PostgreSQL.

The command creates the embedded SQLite database in ``./.dfsm``, runs the whole study with the
in-process executor and prints the optimum. The study is the smallest multi-fidelity one
(``examples/controller_tiny.yaml`` when the examples have it, else the same document written
here).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "controller_tiny.yaml"
TINY_YAML = """\
# The smallest multi-fidelity controller study: two variables, one 120 s load case.
name: controller_tiny
kind: controller
fidelity: multi
variables:
  - {name: omega_pc, lower: 0.1, upper: 0.3, x0: 0.18}
  - {name: zeta_pc, lower: 0.6, upper: 3.0, x0: 2.2}
objectives: [del_t]
constraints:
  - {name: overspeed_ratio, upper: 1.25}
load_cases: {mean_winds: [14], seeds: 1, duration: 120, transient: 30}
dfsm:
  build: {fit: {transient: 30, min_duration: 30}}
optimizer:
  trust_region: {max_iter: 2, lf_maxiter: 4, lf_fd_scheme: forward}
"""


def _env() -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("REDIS_URL", "DFSM_REDIS_URL", "DATABASE_URL", "DFSM_DATABASE_URL", "DFSM_ARTIFACT_DIR")}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _dfsm(args, cwd, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=cwd, env=_env(), capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture
def study_file(tmp_path) -> Path:
    target = tmp_path / "study.yaml"
    if EXAMPLE.is_file():
        shutil.copy(EXAMPLE, target)
    else:
        target.write_text(TINY_YAML)
    return target


def test_dfsm_run_finishes_and_prints_the_optimum(tmp_path, study_file):
    out = _dfsm(["run", study_file.name], tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert (tmp_path / ".dfsm" / "dfsm.db").is_file(), "the embedded database is created in ./.dfsm"
    assert "creating the database sqlite:///./.dfsm/dfsm.db" in out.stderr
    lines = {line.split(":", 1)[0]: line.split(":", 1)[1].strip() for line in out.stdout.splitlines()
             if line.startswith(("optimum:", "objective:"))}
    x = json.loads(lines["optimum"])
    assert set(x) == {"omega_pc", "zeta_pc"}
    assert 0.1 <= x["omega_pc"] <= 0.3 and 0.6 <= x["zeta_pc"] <= 3.0
    assert float(lines["objective"].split()[0]) > 0
    assert "optimum of study 1" in out.stdout and "feasible" in out.stdout
    assert "baseline x0" in out.stdout and "improvement over x0" in out.stdout
    assert "study 1 of team 'local' (team created)" in out.stderr, "the team is named, never hidden"
    # max_iter: 2 stops the trust region before its convergence test, and the output says so
    assert "converged: no - iteration limit max_iter=2 reached" in out.stdout, out.stdout

    # the same study again: every HF evaluation comes from the database, same optimum
    again = _dfsm(["run", study_file.name, "--json"], tmp_path)
    assert again.returncode == 0, again.stdout + again.stderr
    res = json.loads(again.stdout.strip().splitlines()[-1])
    assert res["status"] == "done" and res["study_id"] == 2
    assert res["hf_rows"] >= 1 and res["hf_rows_cached"] == res["hf_rows"]
    assert res["optimum"]["x"] == x
    assert res["team"] == "local"
    base = res["optimum"]["baseline"]
    assert base["x"] == {"omega_pc": 0.18, "zeta_pc": 2.2} and base["fidelity"] == "high"
    assert base["objective"] > 0 and set(base["constraints"]) == {"overspeed_ratio"}
    expected = (base["objective"] - res["optimum"]["objective"]) / base["objective"]
    assert res["optimum"]["improvement"] == pytest.approx(expected, rel=1e-12)
    assert res["optimum"]["improvement"] >= 0, "the optimum is never worse than x0, which it evaluated"
    assert res["optimum"]["converged"] is False and isinstance(res["optimum"]["at_bounds"], list)
    # what the command printed is the high fidelity's answer at those points: evaluated afresh
    # with the library on the same spec, the optimum and the baseline have the same DEL_t
    from dfsm_core.studies import StudySpec, build_study, load_study

    d = load_study(study_file).to_dict()
    d["fidelity"] = "high"
    d.pop("dfsm", None)
    d["optimizer"] = {}
    _, ev, x0 = build_study(StudySpec.from_dict(d))
    assert x0 == base["x"]
    at_x0, at_opt = ev.evaluate([dict(x0), dict(x)], "high")
    assert res["optimum"]["objective"] == pytest.approx(at_opt.metrics["del_t"], rel=1e-9)
    assert float(lines["objective"].split()[0]) == pytest.approx(at_opt.metrics["del_t"], rel=1e-5)
    assert base["objective"] == pytest.approx(at_x0.metrics["del_t"], rel=1e-9)
    assert res["optimum"]["constraints"]["overspeed_ratio"] == pytest.approx(at_opt.metrics["overspeed_ratio"],
                                                                            rel=1e-9)

    # an HF budget: the centre and its 2 FD points fit, the first candidate does not
    import yaml

    spec = yaml.safe_load(study_file.read_text())
    spec["optimizer"] = {"trust_region": {"lf_maxiter": 4, "lf_fd_scheme": "forward"}, "max_hf": 3}
    (tmp_path / "budget.yaml").write_text(yaml.safe_dump(spec))
    budget = _dfsm(["run", "budget.yaml"], tmp_path)
    assert budget.returncode == 0, budget.stdout + budget.stderr
    assert "converged: no - HF budget of 3 reached" in budget.stdout, budget.stdout


def test_dfsm_run_of_an_infeasible_study_says_so_and_exits_3(tmp_path):
    """No point meets the constraint: the result is titled infeasible and the exit code is 3."""
    spec = tmp_path / "infeasible.yaml"
    spec.write_text(TINY_YAML.replace("{name: overspeed_ratio, upper: 1.25}", "{name: overspeed_ratio, upper: 0.5}")
                    .replace("max_iter: 2", "max_iter: 1"))
    out = _dfsm(["run", spec.name, "--team", "acme"], tmp_path)
    assert out.returncode == 3, out.stdout + out.stderr
    assert "best INFEASIBLE point" in out.stdout and "optimum of" not in out.stdout
    assert "no feasible point found" in out.stderr
    assert "study 1 of team 'acme'" in out.stderr


def test_dfsm_run_refuses_a_bad_spec_naming_the_field(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(TINY_YAML.replace("lower: 0.1, upper: 0.3", "lower: 0.3, upper: 0.1"))
    out = _dfsm(["run", "bad.yaml"], tmp_path, timeout=60)
    assert out.returncode == 2
    assert ("variables[0].lower: lower bound 0.3 must be below upper bound 0.1 (variable 'omega_pc')"
            in " ".join(out.stderr.split()))
    assert not (tmp_path / ".dfsm").exists(), "nothing is created for a refused spec"
    missing = _dfsm(["run", "nope.yaml"], tmp_path, timeout=60)
    assert missing.returncode == 2 and "study file not found" in missing.stderr
