"""The study-spec model: limits, the file resolver, fit options, unknown fields, the schema and
the README reference generated from it."""
from __future__ import annotations

import copy
import json
import os
import re
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from dfsm_core.study_spec import (
    FileAccess,
    SpecLimits,
    StudySpec,
    StudySpecError,
    parse_fit_options,
    public_spec,
    spec_reference_markdown,
    study_json_schema,
)

ROOT = Path(__file__).resolve().parents[2]

BASE = {
    "name": "tiny",
    "fidelity": "multi",
    "variables": [{"name": "omega_pc", "lower": 0.1, "upper": 0.3, "x0": 0.18},
                  {"name": "Fl_Kp", "lower": -40.0, "upper": 0.0, "x0": -4.9}],
    "objectives": ["del_t"],
    "load_cases": {"mean_winds": [14.0], "seeds": 1, "duration": 150.0, "transient": 50.0, "dt": 0.05},
}
LIMITS = SpecLimits()  # the defaults the service's settings have


def with_(path: str, value, base=BASE) -> dict:
    d = copy.deepcopy(base)
    node = d
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node.setdefault(k, {})
    if isinstance(node, list):
        node[int(keys[-1])] = value
    else:
        node[keys[-1]] = value
    return d


# ------------------------------------------------------------------ limits (issue 15 corpus)
@pytest.mark.parametrize("path, value, match", [
    ("load_cases.mean_winds", [3.0 + 0.001 * i for i in range(20_000)],
     r"^load_cases\.mean_winds: 20000 mean winds is above the limit of 100 .*DFSM_SPEC_MAX_LOAD_CASES"),
    ("load_cases.seeds", 200_000, r"^load_cases\.seeds: 200000 seeds per mean wind is above the limit of 20 "
                                  r"\(server setting DFSM_SPEC_MAX_SEEDS\)"),
    ("load_cases.seeds", list(range(200_000)), r"^load_cases\.seeds: 200000 seeds per mean wind is above the limit"),
    ("load_cases.duration", 1e12, r"^load_cases\.duration: 1e\+12 s is above the limit of 3600 s per load case "
                                  r"\(server setting DFSM_SPEC_MAX_DURATION\)"),
    ("load_cases.dt", 1e-9, r"^load_cases\.dt: 1e-09 s is below the limit of 0\.001 s \(server setting "
                            r"DFSM_SPEC_MIN_DT\)"),
    ("controller", {"dt": 1e-6}, r"^controller\.dt: 1e-06 s is below the limit of 0\.001 s"),
    ("optimizer", {"method": "COBYQA", "single": {"max_evals": 2 ** 70}},
     r"^optimizer\.single\.max_evals: 1180591620717411303424 is above the limit of 5000 .*DFSM_SPEC_MAX_EVALS"),
    ("optimizer", {"trust_region": {"max_iter": 10 ** 9}}, r"^optimizer\.trust_region\.max_iter: 1000000000 is above"),
    ("optimizer", {"trust_region": {"max_hf": 10 ** 6}}, r"^optimizer\.trust_region\.max_hf: 1000000 is above the "
                                                         r"limit of 500"),
    ("optimizer", {"max_hf": 2 ** 63}, r"^optimizer\.max_hf: 9223372036854775808 is above the limit of 500"),
    ("optimizer", {"stages": [{}]}, r"^optimizer\.stages: was removed"),
    ("optimizer", {"subproblem": {"line_points": 10 ** 7}}, r"^optimizer\.subproblem\.line_points: 10000000 is above"),
    ("variables", [{"name": "omega_pc", "lower": 0, "upper": 1}] * 17,
     r"^variables: 17 design variables is above the limit of 16 \(server setting DFSM_SPEC_MAX_VARIABLES\)"),
    ("load_cases", {"mean_winds": [12.0, 14.0], "duration": 3000, "dt": 0.01, "transient": 100},
     r"^load_cases\.dt: duration 3000 s / dt 0\.01 s = 300000 steps per load case is above the limit of 200000"),
    ("load_cases", {"mean_winds": [float(w) for w in range(4, 24)], "seeds": 10},
     r"^load_cases\.seeds: 20 mean wind\(s\) x 10 seed\(s\) = 200 load cases is above the limit of 100"),
    ("dfsm", {"build": {"seeds": 500}}, r"^dfsm\.build\.seeds: 500 seeds per mean wind is above the limit of 20"),
    ("dfsm", {"build": {"duration": 1e9}}, r"^dfsm\.build\.duration: 1e\+09 s is above the limit of 3600 s"),
    ("dfsm", {"build": {"fit": {"max_nfev": 10 ** 12}}}, r"^dfsm\.build\.fit\.max_nfev: 1000000000000 is above the "
                                                         r"limit of 5000"),
])
def test_limits_are_refused_fast_naming_the_field_and_the_limit(path, value, match):
    d = with_(path, value)
    t0 = time.perf_counter()
    with pytest.raises(StudySpecError, match=match):
        StudySpec.from_dict(d, limits=LIMITS)
    elapsed = time.perf_counter() - t0
    assert elapsed < 0.5, f"refusing {path} took {elapsed:.2f} s"
    if path != "variables":  # without limits (the library) the same spec is not refused for a limit
        try:
            StudySpec.from_dict(d)
        except StudySpecError as exc:
            assert "limit" not in str(exc)


def test_limits_leave_the_examples_alone():
    from dfsm_core.study_spec import load_study

    for name in ("controller_mf", "controller_lf", "controller_hf", "ccd", "controller_external"):
        assert load_study(ROOT / "examples" / f"{name}.yaml", limits=LIMITS).name == name


# ------------------------------------------------------------------ files
@pytest.fixture
def tree(tmp_path):
    """An allowed folder with a template and a model, a folder outside it, a symlink out."""
    allowed = tmp_path / "allowed"
    outside = tmp_path / "outside"
    allowed.mkdir()
    outside.mkdir()
    template = ROOT / "dfsm_core"  # any DISCON.IN the package can parse
    from dfsm_core.optimize.evaluators import EvaluatorError, default_discon_path

    try:
        discon = Path(default_discon_path())
    except EvaluatorError as exc:  # pragma: no cover - depends on the install
        pytest.skip(str(exc))
    (allowed / "DISCON.IN").write_bytes(discon.read_bytes())
    (outside / "DISCON.IN").write_bytes(discon.read_bytes())
    (outside / "secret.txt").write_text("*:20263::::::\n*:20263::::::\n")
    (allowed / "link.IN").symlink_to(outside / "secret.txt")
    (allowed / "bad.IN").write_text("x *:20263::::::\ny *:20263::::::\n")  # no parameter line at all
    (allowed / "bad2.IN").write_text("x  *:20263:::::: ! root\ny  *:20263:::::: ! root\n")  # a parse error
    from dfsm_core.control.discon import read_discon

    d = read_discon(discon)
    (allowed / "away.IN").write_text(d.with_values(PerfFileName=str(outside / "Cp_Ct_Cq.txt")).text(),
                                     encoding="latin-1")
    (allowed / str(d["PerfFileName"])).write_bytes(Path(d.perf_file_path).read_bytes())
    del template
    return allowed, outside


def refused(field: str, value: str) -> str:
    return f"{field}: {value!r} is not a file this study may use: name a file the team owns by id"


def test_restricted_access_gives_one_answer_outside_the_allowed_folders(tree):
    allowed, outside = tree
    files = FileAccess.restricted([allowed])
    for value in ("/etc/shadow", "/etc/no-such-file", str(outside / "DISCON.IN"), str(outside / "missing.IN"),
                  "../outside/DISCON.IN", "../outside/missing.IN", "link.IN", str(allowed / "link.IN"),
                  str(allowed / ".." / "outside" / "DISCON.IN")):
        with pytest.raises(StudySpecError) as exc:
            StudySpec.from_dict(with_("controller", {"template": value}), files=files)
        assert str(exc.value).startswith(refused("controller.template", value)), str(exc.value)
        assert "20263" not in str(exc.value) and str(allowed) not in str(exc.value).replace(value, "")
    # the same for every file field, and with no folder allowed at all (the default over HTTP)
    none = FileAccess.restricted([])
    for field, d in [("hf.deck", {"hf": {"backend": "openfast", "deck": "/etc/shadow"}, "fidelity": "high"}),
                     ("hf.executable", {"hf": {"backend": "openfast", "deck": str(allowed / "x.fst"),
                                               "executable": "/bin/sh"}, "fidelity": "high"}),
                     ("dfsm.model", {"dfsm": {"model": "/etc/shadow"}}),
                     ("controller.template", {"controller": {"template": str(allowed / "DISCON.IN")}})]:
        with pytest.raises(StudySpecError) as exc:
            StudySpec.from_dict({**BASE, **d}, files=none)
        value = (d.get("hf") or d.get("dfsm") or d.get("controller"))[field.split(".")[1]]
        assert str(exc.value).startswith(refused(field, value)), str(exc.value)
        assert "this server allows no server paths (DFSM_SPEC_FILE_ROOTS is empty)" in str(exc.value)


def test_restricted_access_reads_the_allowed_folders_without_quoting_files(tree):
    allowed, _ = tree
    files = FileAccess.restricted([allowed])
    for value in ("DISCON.IN", str(allowed / "DISCON.IN")):
        spec = StudySpec.from_dict(with_("controller", {"template": value}), files=files)
        assert spec.template == (allowed / "DISCON.IN").resolve()
    with pytest.raises(StudySpecError, match=r"^controller\.template: file 'missing\.IN' not found in the allowed "
                                             r"folders$"):
        StudySpec.from_dict(with_("controller", {"template": "missing.IN"}), files=files)
    for name in ("bad.IN", "bad2.IN"):
        with pytest.raises(StudySpecError) as exc:
            StudySpec.from_dict(with_("controller", {"template": name}), files=files)
        assert str(exc.value) == (f"controller.template: {name!r} is not a ROSCO parameter file (DISCON.IN) this "
                                  "service can read")
    with pytest.raises(StudySpecError, match=r"^controller\.template: 'away\.IN' names a rotor performance file "
                                             r"\(PerfFileName\) outside the folders this server allows"):
        StudySpec.from_dict(with_("controller", {"template": "away.IN"}), files=files)
    with pytest.raises(StudySpecError, match=r"^controller\.template: file '~/\.bashrc' not found in the allowed"):
        StudySpec.from_dict(with_("controller", {"template": "~/.bashrc"}), files=files)  # no ~ expansion
    # the local dfsm run reads what its user can (relative to the spec's folder)
    spec = StudySpec.from_dict(with_("controller", {"template": "DISCON.IN"}), base_dir=allowed)
    assert spec.template == allowed / "DISCON.IN"


def test_model_by_id_goes_through_the_lookup_and_is_shown_as_the_id(tmp_path):
    model = tmp_path / "m.dfsm.npz"
    model.write_bytes(b"x")
    asked = []

    def lookup(kind, item_id, field):
        asked.append((kind, item_id, field))
        if item_id != 7:
            raise ValueError(f"model {item_id} is queued; a study can use it once it is done")
        return model

    files = FileAccess.restricted([], lookup)
    spec = StudySpec.from_dict(with_("dfsm", {"model_id": 7}), files=files)
    assert spec.dfsm.model == model and asked == [("model", 7, "dfsm.model_id")]
    stored = spec.to_dict()
    assert stored["dfsm"] == {"model": str(model), "model_id": 7}
    assert public_spec(stored)["dfsm"] == {"model_id": 7}
    assert StudySpec.from_dict(stored) == spec  # the workers re-read the stored form
    with pytest.raises(StudySpecError, match=r"^dfsm\.model_id: model 8 is queued"):
        StudySpec.from_dict(with_("dfsm", {"model_id": 8}), files=files)
    with pytest.raises(StudySpecError, match=r"^dfsm\.model_id: give model_id alone, not with build"):
        StudySpec.from_dict(with_("dfsm", {"model_id": 7, "build": {}}), files=files)
    with pytest.raises(StudySpecError, match=r"^dfsm\.model_id: must be an integer"):
        StudySpec.from_dict(with_("dfsm", {"model_id": "7"}), files=files)


# ------------------------------------------------------------------ spec parts
def test_fit_options_are_checked_like_post_v1_models():
    with pytest.raises(StudySpecError, match=r"^dfsm\.build\.fit\.margin: Input should be a valid number"):
        StudySpec.from_dict(with_("dfsm", {"build": {"fit": {"margin": "big"}}}))
    with pytest.raises(StudySpecError, match=r"^dfsm\.build\.fit\.margin: must be a number >= 0; got -1"):
        StudySpec.from_dict(with_("dfsm", {"build": {"fit": {"margin": -1}}}))
    with pytest.raises(StudySpecError, match=r"^dfsm\.build\.fit\.inputs: unknown signal"):
        StudySpec.from_dict(with_("dfsm", {"build": {"fit": {"inputs": ["nope"]}}}))
    with pytest.raises(StudySpecError, match=r"^ccd\.update\.fit\.max_nfev: must be an integer >= 1"):
        StudySpec.from_dict({**with_("kind", "ccd"), "objectives": ["del_t", "gen_speed_std"],
                             "ccd": {"update": {"fit": {"max_nfev": 0}}}})
    with pytest.raises(ValueError, match=r"^fit\.margin: Input should be a valid number"):
        parse_fit_options({"margin": "big"})
    assert parse_fit_options({"margin": 0.01}).margin == 0.01


def test_name_fits_the_database_column():
    with pytest.raises(StudySpecError, match=r"^name: must be at most 200 characters; got 5000$"):
        StudySpec.from_dict({**BASE, "name": "x" * 5000})


def test_build_point_must_be_inside_the_bounds():
    with pytest.raises(StudySpecError, match=r"^dfsm\.build\.at\.omega_pc: 0\.5 is outside the bounds \[0\.1, 0\.3\] "
                                             r"\(variable 'omega_pc'\)$"):
        StudySpec.from_dict(with_("dfsm", {"build": {"at": {"omega_pc": 0.5}}}))
    with pytest.raises(StudySpecError, match=r"^dfsm\.build\.at\.zeta_pc: not a variable of the study"):
        StudySpec.from_dict(with_("dfsm", {"build": {"at": {"zeta_pc": 1.0}}}))
    spec = StudySpec.from_dict(with_("dfsm", {"build": {"at": {"omega_pc": 0.3}}}))
    assert spec.dfsm.build.at == {"omega_pc": 0.3}


CCD = {**BASE, "kind": "ccd", "objectives": ["del_t", "gen_speed_std"], "ccd": {}}


@pytest.mark.parametrize("base, path", [
    (BASE, "nope"), (BASE, "variables.0.nope"), ({**BASE, "objectives": [{"name": "del_t"}]}, "objectives.0.nope"),
    ({**BASE, "constraints": [{"name": "overspeed_ratio", "upper": 1.2}]}, "constraints.0.nope"),
    (BASE, "load_cases.nope"), (BASE, "load_cases.waves.nope"), (BASE, "load_cases.weibull.nope"),
    (BASE, "hf.nope"), (BASE, "hf.plant.nope"), (BASE, "controller.nope"), (BASE, "dfsm.nope"),
    (BASE, "dfsm.build.nope"), (BASE, "dfsm.build.fit.nope"), (BASE, "optimizer.nope"),
    (BASE, "optimizer.single.nope"), (BASE, "optimizer.trust_region.nope"), (BASE, "optimizer.subproblem.nope"),
    (CCD, "ccd.nope"),
    (CCD, "ccd.update.nope"), (CCD, "ccd.update.fit.nope"),
])
def test_unknown_fields_are_refused_everywhere(base, path):
    field = re.sub(r"\.(\d+)\.", r"[\1].", path)
    with pytest.raises(StudySpecError, match="^" + re.escape(field) + ": unknown field"):
        StudySpec.from_dict(with_(path, 1, base))


# ------------------------------------------------------------------ schema and reference
def test_json_schema_documents_every_part_and_refuses_extras():
    s = study_json_schema(inline=True)
    assert set(s["properties"]) == {"name", "kind", "fidelity", "variables", "objectives", "constraints",
                                    "load_cases", "hf", "controller", "dfsm", "optimizer", "ccd"}
    lc = s["properties"]["load_cases"]
    assert lc["properties"]["duration"]["unit"] == "s" and lc["properties"]["duration"]["default"] == 300.0
    assert lc["properties"]["mean_winds"]["unit"] == "m/s"
    assert s["properties"]["fidelity"]["enum"] == ["low", "high", "multi"]

    def objects(node, path=""):
        if isinstance(node, dict):
            if node.get("type") == "object" and "properties" in node:
                yield path, node
            for k, v in node.items():
                yield from objects(v, f"{path}/{k}")
        elif isinstance(node, list):
            for i, v in enumerate(node):
                yield from objects(v, f"{path}/{i}")

    found = list(objects(s))
    assert len(found) > 15
    assert all(o.get("additionalProperties") is False for _, o in found), \
        [p for p, o in found if o.get("additionalProperties") is not False]
    fit = s["properties"]["dfsm"]["anyOf"][0] if "anyOf" in s["properties"]["dfsm"] else s["properties"]["dfsm"]
    assert "margin" in json.dumps(fit)


def test_readme_reference_matches_the_model():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    m = re.search(r"<!-- spec-reference:start -->\n(.*?)<!-- spec-reference:end -->", text, re.S)
    assert m, "README.md has no spec-reference section"
    assert m.group(1) == spec_reference_markdown(), \
        "README's study-spec reference is out of date: paste the output of `dfsm spec reference` between the markers"
    for field in ("load_cases.duration", "load_cases.waves.hs", "optimizer.trust_region.max_iter",
                  "dfsm.build.fit.margin", "ccd.update.prior_weight", "hf.deck", "dfsm.model_id"):
        assert f"| `{field}` |" in m.group(1), field
    assert "| `load_cases.duration` | number | s | `300.0` |" in m.group(1)


def test_dfsm_spec_commands(tmp_path):
    from service.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["spec", "schema"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["title"] == "StudySpec"
    r = runner.invoke(app, ["spec", "reference"])
    assert r.exit_code == 0 and r.stdout == spec_reference_markdown()
    bad = tmp_path / "bad.yaml"
    bad.write_text("load_cases: {seeds: 0}\n")
    r = runner.invoke(app, ["spec", "check", str(bad)])
    assert r.exit_code == 2 and "load_cases.seeds: must be >= 1" in r.output
    r = runner.invoke(app, ["spec", "check", str(ROOT / "examples" / "ccd.yaml")])
    assert r.exit_code == 0 and json.loads(r.stdout)["kind"] == "ccd"


def test_env_settings_build_the_limits(monkeypatch):
    from service.store.settings import Settings

    monkeypatch.setenv("DFSM_SPEC_MAX_SEEDS", "3")
    monkeypatch.setenv("DFSM_SPEC_FILE_ROOTS", os.pathsep.join(["/data/decks", "/data/models"]))
    s = Settings()
    assert s.spec_limits().max_seeds == 3 and s.spec_limits().max_load_cases == 100
    assert s.spec_roots() == [Path("/data/decks"), Path("/data/models")]
    with pytest.raises(StudySpecError, match=r"^load_cases\.seeds: 4 seeds per mean wind is above the limit of 3"):
        StudySpec.from_dict(with_("load_cases.seeds", 4), limits=s.spec_limits())


def test_file_messages_do_not_echo_large_inputs(tmp_path):
    for files in (FileAccess(), FileAccess.restricted([tmp_path]), FileAccess.restricted([])):
        for value in (str(tmp_path / ("x" * 5000)), "y" * 5000):
            with pytest.raises(StudySpecError) as exc:
                StudySpec.from_dict(with_("controller", {"template": value}), files=files)
            assert len(str(exc.value)) < 500 and "characters)" in str(exc.value), str(exc.value)[:200]
