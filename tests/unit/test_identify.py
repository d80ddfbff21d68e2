"""Known-answer tests of the DFSM identification (dfsm_core.identify, dfsm_core.dfsm)."""
from __future__ import annotations

import numpy as np
import pytest

from dfsm_core import DataError
from dfsm_core.dfsm import DFSM
from dfsm_core.identify import FitSpec, fit_dfsm, prepare_run, update_dfsm
from dfsm_core.synthetic import known_lpv_system, simulate_known

WINDS = (12.0, 14.0, 16.0)


def _theta(A, B, c, rows):
    return np.hstack([A[rows], B[rows], c[rows, None]])


@pytest.fixture(scope="module")
def known():
    sysm = known_lpv_system(WINDS)
    runs = [simulate_known(sysm, w, 400.0, 0.01, seed=s) for w in WINDS for s in (1, 2)]
    return sysm, runs


def exact_spec(**kw):
    kw.setdefault("input_lags", {"wave": (2.0,)})
    kw.setdefault("smooth_hz", None)
    kw.setdefault("refine", False)
    kw.setdefault("row_regressors", {})  # the known system couples every row: fit them all
    return FitSpec(**kw)


def test_noise_free_lpv_is_recovered(known):
    sysm, runs = known
    model = fit_dfsm(runs, exact_spec())
    np.testing.assert_allclose(model.winds, WINDS)
    rows = model.structure.unknown_rows
    for i, w in enumerate(WINDS):
        true = _theta(sysm.A[i], sysm.B[i], sysm.c[i], rows)
        got = _theta(model.A[i], model.B[i], model.c[i], rows)
        rel = np.abs(got - true) / np.abs(true).max(axis=1, keepdims=True)
        assert rel.max() < 2e-3, f"bin {w}: max row-relative error of [A|B|c] {rel.max():.2e}"
        np.testing.assert_allclose(model.C[i], sysm.C, rtol=1e-9, atol=1e-9 * np.abs(sysm.C).max(),
                                   err_msg=f"bin {w}: C")
        np.testing.assert_allclose(model.D[i], sysm.D, rtol=1e-9, atol=1e-9 * np.abs(sysm.D).max(),
                                   err_msg=f"bin {w}: D")
        rep = model.report["bins"][i]
        assert not rep["repaired"], "a stable noise-free fit must not need a repair"
        assert max(rep["nrmse_xdot"].values()) < 1e-3
    assert model.report["max_real_eig_grid"] < 0


def test_noisy_measurements_stay_within_stated_bound(known):
    """1 % white noise on every measured state and output; errors against the true system."""
    sysm = known[0]
    noisy = [simulate_known(sysm, w, 400.0, 0.01, seed=s, noise=0.01) for w in WINDS for s in (1, 2)]
    spec = exact_spec(smooth_hz=0.5)
    model = fit_dfsm(noisy, spec)
    st = model.structure
    rows = st.unknown_rows
    for i, w in enumerate(WINDS):
        clean = prepare_run(simulate_known(sysm, w, 400.0, 0.01, seed=7), st, spec)
        true = sysm.A[i] @ clean.X + sysm.B[i] @ clean.U + sysm.c[i][:, None]
        pred = model.A[i] @ clean.X + model.B[i] @ clean.U + model.c[i][:, None]
        nrmse = np.sqrt(np.mean((pred - true)[rows] ** 2, axis=1)) / true[rows].std(axis=1)
        assert nrmse.max() < 0.20, f"bin {w}: derivative NRMSE vs the true system {nrmse}"
        y_true = sysm.C @ clean.X + sysm.D @ clean.U + sysm.y0[:, None]
        y_pred = model.C[i] @ clean.X + model.D[i] @ clean.U + model.y0[i][:, None]
        nrmse_y = np.sqrt(np.mean((y_pred - y_true) ** 2, axis=1)) / y_true.std(axis=1)
        assert nrmse_y.max() < 0.05, f"bin {w}: output NRMSE vs the true system {nrmse_y}"
    assert model.report["max_real_eig_grid"] <= -1e-3 * 0.999


def test_unstable_least_squares_case_comes_back_stable_everywhere():
    sysm = known_lpv_system(WINDS, unstable_at=14.0)
    runs = [simulate_known(sysm, w, 300.0, 0.02, seed=3) for w in WINDS]
    spec = exact_spec(margin=5e-3)
    model = fit_dfsm(runs, spec)
    rep14 = model.report["bins"][1]
    assert rep14["ls_max_real"] > 0, "the least-squares fit of the 14 m/s bin should be unstable"
    assert rep14["repaired"]
    worst, _ = model.max_real_eig(n_grid=500)
    assert worst <= -5e-3 * 0.999, f"max real eigenvalue over the grid {worst}"
    assert model.report["max_real_eig_grid"] == pytest.approx(worst, abs=1e-4)
    for i in range(3):
        assert np.linalg.eigvals(model.A[i]).real.max() <= -5e-3 * 0.999


def test_save_load_is_bit_identical(known, tmp_path):
    model = fit_dfsm(known[1], exact_spec())
    path = model.save(tmp_path / "m.dfsm.npz")
    back = DFSM.load(path)
    for k in ("winds", "A", "B", "c", "C", "D", "y0"):
        assert np.array_equal(getattr(back, k), getattr(model, k)), k
    assert back.structure == model.structure
    assert back.fingerprint() == model.fingerprint()
    assert back.meta["fit_spec"]["input_lags"] == {"wave": [2.0]}
    assert back.report["bins"][0]["nrmse_y"] == model.report["bins"][0]["nrmse_y"]


def test_load_refuses_damaged_file(known, tmp_path):
    p = tmp_path / "bad.npz"
    p.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a DFSM model file"):
        DFSM.load(p)


def test_interpolation_and_clamping(known):
    model = fit_dfsm(known[1], exact_spec())
    mid = model.matrices(13.0)["A"]
    np.testing.assert_allclose(mid, 0.5 * (model.A[0] + model.A[1]))
    np.testing.assert_array_equal(model.matrices(30.0)["A"], model.A[-1])
    np.testing.assert_array_equal(model.matrices(3.0)["A"], model.A[0])


def test_too_short_run_names_the_file():
    sysm = known_lpv_system(WINDS)
    ts = simulate_known(sysm, 14.0, 120.0, 0.05, seed=1)
    with pytest.raises(DataError, match=r"known-lpv w=14 seed=1: too short to fit"):
        fit_dfsm([ts], FitSpec())


def test_missing_channel_names_the_file():
    sysm = known_lpv_system(WINDS)
    ts = simulate_known(sysm, 14.0, 300.0, 0.05, seed=1)
    ts.data.pop("twr_bs_my")
    with pytest.raises(DataError, match=r"seed=1: missing channel 'twr_bs_my'"):
        fit_dfsm([ts], FitSpec())


def test_configurable_structure_drop_a_state(known):
    spec = exact_spec(states=("surge", "ptfm_pitch", "gen_speed"), outputs=("gen_speed", "gen_power"))
    model = fit_dfsm(known[1], spec)
    assert model.structure.state_names == ("surge", "ptfm_pitch", "gen_speed", "d_surge", "d_ptfm_pitch",
                                           "lag_wave_2")
    assert model.report["max_real_eig_grid"] < 0


def test_warm_started_update_from_short_runs_recovers_the_new_plant():
    """Changed plant (pitch stiffness +5 %), one short run per bin, warm-started update."""
    base = known_lpv_system(WINDS)
    runs = [simulate_known(base, w, 400.0, 0.02, seed=s) for w in WINDS for s in (1, 2)]
    spec = exact_spec(refine=True)
    nominal = fit_dfsm(runs, spec)
    changed = known_lpv_system(WINDS, pitch_stiffness_scale=1.05)
    new = [simulate_known(changed, w, 200.0, 0.02, seed=9) for w in WINDS]
    warm = update_dfsm(nominal, new, spec)
    rows = warm.structure.unknown_rows
    for i, w in enumerate(WINDS):
        f_true = np.sort(np.abs(np.linalg.eigvals(changed.A[i])))
        f_warm = np.sort(np.abs(np.linalg.eigvals(warm.A[i])))
        np.testing.assert_allclose(f_warm, f_true, rtol=0.01, err_msg=f"bin {w}: modal frequencies")
        f_nom = np.sort(np.abs(np.linalg.eigvals(nominal.A[i])))
        assert np.abs(f_nom / f_true - 1).max() > 0.01, "the plant change must be visible"
    assert warm.report["max_real_eig_grid"] < 0
    assert warm.meta["warm_started_from"] == nominal.fingerprint()
    assert warm.structure == nominal.structure


def test_update_from_short_noisy_runs_beats_a_cold_fit_of_the_same_runs():
    """The prior carries what short, noisy runs of the changed plant cannot resolve."""
    base = known_lpv_system(WINDS)
    nominal = fit_dfsm([simulate_known(base, w, 400.0, 0.02, seed=s) for w in WINDS for s in (1, 2)], exact_spec())
    changed = known_lpv_system(WINDS, pitch_stiffness_scale=1.05)
    short = [simulate_known(changed, w, 160.0, 0.02, seed=5, noise=0.03) for w in WINDS]
    spec = exact_spec(smooth_hz=1.0, transient=20.0, min_duration=60.0)
    cold = fit_dfsm(short, spec)
    warm = update_dfsm(nominal, short, spec, prior_weight=1.0)
    st = cold.structure
    rows = st.unknown_rows

    def err(model):  # derivative NRMSE against the true changed plant on a clean trajectory
        e = []
        for i, w in enumerate(WINDS):
            clean = prepare_run(simulate_known(changed, w, 300.0, 0.02, seed=11), st, spec)
            true = changed.A[i] @ clean.X + changed.B[i] @ clean.U + changed.c[i][:, None]
            pred = model.A[i] @ clean.X + model.B[i] @ clean.U + model.c[i][:, None]
            e.append(np.sqrt(np.mean((pred - true)[rows] ** 2, axis=1)) / true[rows].std(axis=1))
        return float(np.max(e))

    e_warm, e_cold = err(warm), err(cold)
    # the worst derivative row of the cold fit is no better than its mean (NRMSE 1.75); the
    # warm update predicts every row of every bin (measured worst 0.56; with prior_weight
    # 0.05 it was 1.14, worse than the row's mean)
    assert e_warm < 0.7, (e_warm, e_cold)
    assert e_warm < 0.5 * e_cold, (e_warm, e_cold)
    assert warm.report["max_real_eig_grid"] < 0


@pytest.mark.parametrize("margin", [1e-3, 0.02, 0.1])
def test_stability_repair_never_fails_whatever_the_margin(margin):
    """Up to a margin well beyond what the data support, the fit comes back stable on the grid."""
    sysm = known_lpv_system(WINDS, unstable_at=14.0)
    runs = [simulate_known(sysm, w, 300.0, 0.02, seed=3) for w in WINDS]
    model = fit_dfsm(runs, exact_spec(margin=margin))
    worst, _ = model.max_real_eig(n_grid=800)
    assert worst <= -margin * (1 - 1e-6), f"margin {margin}: max real eigenvalue over the grid {worst}"
    assert all(rep["repaired"] for rep in model.report["bins"]) or margin < 0.01


def test_fallback_model_meets_the_margin_and_homotopy_is_minimal():
    from dfsm_core.identify import _BinProblem, _homotopy_repair, _max_real, _safe_theta
    sysm = known_lpv_system(WINDS, unstable_at=14.0)
    spec = exact_spec(margin=0.05).resolved()
    st = spec.structure()
    bp = _BinProblem([prepare_run(simulate_known(sysm, 14.0, 300.0, 0.02, seed=3), st, spec)], st)
    Theta = bp.least_squares()
    pts = [(1.0, np.zeros((st.n_x, st.n_x)))]
    assert _max_real(bp, Theta, pts) > 0
    safe = _safe_theta(bp, Theta, 0.05)
    assert _max_real(bp, safe, pts) <= -0.1 + 1e-12  # 2 x margin by construction
    fixed = _homotopy_repair(bp, Theta, safe, 0.05, pts)
    assert _max_real(bp, fixed, pts) <= -0.05
    # minimal: a little less of the way towards the fallback misses the margin
    t = np.sum((fixed - Theta) * (safe - Theta)) / np.sum((safe - Theta) ** 2)
    assert 0 < t < 1
    assert _max_real(bp, Theta + 0.98 * t * (safe - Theta), pts) > -0.05 * 1.05


def test_repair_that_the_structure_forbids_names_the_row():
    from dfsm_core import DFSMError
    sysm = known_lpv_system(WINDS, unstable_at=14.0)
    runs = [simulate_known(sysm, 14.0, 300.0, 0.02, seed=3)]
    st_names = exact_spec().resolved(runs).structure()
    second = st_names.second_order[0]
    # the acceleration row of the first second-order state may not depend on its own rate
    regs = [n for n in st_names.regressor_names if n not in (f"d_{second}", "1")]
    spec = exact_spec(margin=0.3, row_regressors={second: regs})
    with pytest.raises(DFSMError, match=rf"row of 'd_{second}' may not depend on 'd_{second}'"):
        fit_dfsm(runs, spec)


@pytest.fixture(scope="module")
def reference_runs():
    """Closed-loop reference-plant runs (ROSCO-tuned controller) at rated-region winds."""
    from dfsm_core.loadcases import dlc16_set
    from dfsm_core.optimize import InMemoryCache
    from dfsm_core.optimize.evaluators import ControllerEvaluator
    cases = dlc16_set((10.0, 14.0, 18.0), 1, 250.0, 0.05, transient=50.0)
    ev = ControllerEvaluator(cases, cache=InMemoryCache())
    res, runs = ev.simulate_runs({"omega_pc": 0.18, "zeta_pc": 2.2, "Fl_Kp": -4.9, "ptfm_freq": 0.2}, "high")
    assert not res.failed
    return runs


def _tower_mode(model):
    out = []
    for b in model.report["bins"]:
        md = b["modes"]
        k = int(np.argmax(md["frequency_hz"]))
        out.append((md["frequency_hz"][k], md["damping"][k]))
    return np.array(out)


@pytest.mark.slow
@pytest.mark.parametrize("margin", [1e-3, 0.02])
def test_reference_plant_runs_fit_stable_at_any_margin(reference_runs, margin):
    """The case that used to fail: closed-loop reference-plant runs at rated-region winds,
    whose least-squares tower mode is unstable; the repair must not fail at any margin."""
    model = fit_dfsm(reference_runs, FitSpec(margin=margin, transient=50.0))
    assert any(b["ls_max_real"] > 0 for b in model.report["bins"]), "expected an unstable least-squares bin"
    worst, _ = model.max_real_eig(n_grid=800)
    assert worst <= -margin * (1 - 1e-6)


@pytest.mark.slow
def test_emphasis_recovers_the_tower_mode_from_closed_loop_runs(reference_runs):
    """Weighing the regression towards content above 0.3 Hz recovers the plant's tower mode
    (natural frequency from the plant itself) with positive damping and no repair."""
    from dfsm_core.plants.reference import ReferencePlant
    f_plant = 1.0 / ReferencePlant().natural_periods()["tower_fa"]
    plain = _tower_mode(fit_dfsm(reference_runs, FitSpec(transient=50.0)))
    model = fit_dfsm(reference_runs, FitSpec(transient=50.0, emphasis=(0.3, 3.0)))
    weighted = _tower_mode(model)
    assert np.abs(plain[:, 0] / f_plant - 1).max() > 0.05, plain
    np.testing.assert_allclose(weighted[:, 0], f_plant, rtol=0.05)
    assert weighted[:, 1].min() > 0.005, weighted
    assert not any(b["repaired"] for b in model.report["bins"])


def test_emphasis_must_be_two_positive_numbers():
    from dfsm_core import DFSMError
    for bad in ([0.3], (0.3, -1.0), ("a", 2), (0.3, float("nan"))):
        with pytest.raises(DFSMError, match="emphasis must be"):
            FitSpec.from_dict({"emphasis": bad})
    assert FitSpec.from_dict({"emphasis": [0.3, 3]}).emphasis == (0.3, 3.0)


@pytest.mark.slow
def test_warm_started_refinement_needs_fewer_iterations_than_a_cold_one():
    """With the simulation-error refinement on (the iterative part of the fit), the update
    warm-started from the nominal model, capped at 2 Jacobian evaluations per bin, already
    has a lower simulation error than the cold fit of the same short, noisy runs converged
    (30 allowed; measured 0.0158 vs 0.0182)."""
    base = known_lpv_system(WINDS)
    nominal = fit_dfsm([simulate_known(base, w, 400.0, 0.02, seed=s) for w in WINDS for s in (1, 2)],
                       exact_spec(refine=True))
    changed = known_lpv_system(WINDS, pitch_stiffness_scale=1.05)
    new = [simulate_known(changed, w, 200.0, 0.02, seed=9, noise=0.01) for w in WINDS]
    cold = fit_dfsm(new, exact_spec(refine=True, smooth_hz=1.0, max_nfev=30))
    warm = update_dfsm(nominal, new, exact_spec(refine=True, smooth_hz=1.0, max_nfev=2), prior_weight=0.0)
    cost = [sum(b["sim_cost"] for b in m.report["bins"]) for m in (warm, cold)]
    assert cost[0] < 0.95 * cost[1], cost
    assert warm.report["max_real_eig_grid"] <= -1e-3


def test_emphasis_keeps_an_exact_relation_exact(known):
    """The reweighting filters both sides of xi' = A xi + B u: noise-free data still give the
    true matrices."""
    sysm, runs = known
    model = fit_dfsm(runs, exact_spec(emphasis=(0.3, 3.0)))
    rows = model.structure.unknown_rows
    for i, w in enumerate(WINDS):
        true = _theta(sysm.A[i], sysm.B[i], sysm.c[i], rows)
        got = _theta(model.A[i], model.B[i], model.c[i], rows)
        rel = np.abs(got - true) / np.abs(true).max(axis=1, keepdims=True)
        assert rel.max() < 5e-3, f"bin {w}: max row-relative error of [A|B|c] {rel.max():.2e}"


def test_smoothing_the_inputs_with_the_states_keeps_the_relation(known):
    """With a low-pass on the states, filtering the inputs too (the same filter on both sides
    of xi' = A xi + B u) recovers the known matrices far better (measured 0.09 vs 0.26
    max row-relative error at 0.5 Hz)."""
    sysm, runs = known
    rows = None
    err = {}
    for si in (False, True):
        model = fit_dfsm(runs, exact_spec(smooth_hz=0.5, smooth_inputs=si, dt=None))
        rows = model.structure.unknown_rows
        err[si] = max(
            np.abs(np.hstack([model.A[i][rows], model.B[i][rows]]) - np.hstack([sysm.A[i][rows], sysm.B[i][rows]])).max()
            / np.abs(np.hstack([sysm.A[i][rows], sysm.B[i][rows]])).max() for i in range(len(WINDS)))
    assert err[True] < 0.5 * err[False], err


def test_runs_of_several_controllers_fit_together_with_a_per_controller_split(known):
    sysm, runs = known
    labelled = []
    for i, ts in enumerate(runs):
        ts = ts.with_signals({})  # a copy: the fixture's runs stay unlabelled
        ts.meta["controller"] = "A" if i % 2 == 0 else "B"
        labelled.append(ts)
    model = fit_dfsm(labelled, exact_spec())
    split = model.report["controllers"]
    assert set(split) == {"A", "B"}
    assert split["A"]["n_runs"] == split["B"]["n_runs"] == 3
    assert split["A"]["winds"] == pytest.approx(list(WINDS), abs=0.3)
    # noise-free data of one true system: each controller's runs are fitted (near) exactly
    assert split["A"]["nrmse_xdot"] < 1e-3 and split["B"]["nrmse_xdot"] < 1e-3
    for b in model.report["bins"]:
        assert {k: v["n_runs"] for k, v in b["controllers"].items()} == {"A": 1, "B": 1}
    assert [t["controller"] for t in model.meta["training"]] == [t.meta["controller"] for t in labelled]
    # unlabelled runs are one group
    assert set(fit_dfsm(runs, exact_spec()).report["controllers"]) == {"(unlabelled)"}


def test_state_range_of_the_training_data_is_kept(known):
    _, runs = known
    model = fit_dfsm(runs, exact_spec())
    lo, hi = model.meta["state_range"]["ptfm_pitch"]
    k = runs[0].time >= runs[0].time[0] + 100.0
    x = runs[0]["ptfm_pitch"][k]
    tol = 0.02 * float(np.ptp(x))  # the fit resamples the 0.01 s runs to 0.05 s
    assert lo <= float(np.min(x)) + tol and hi >= float(np.max(x)) - tol and lo < hi


def test_emphasis_rows_weigh_only_their_rows_and_keep_an_exact_relation_exact(known):
    """emphasis_rows: the listed row takes its own stiffness and damping from the weighted
    fit and the rest from the plain data; noise-free data still give the true matrices, and
    every other row is exactly the plain fit."""
    sysm, runs = known
    plain = fit_dfsm(runs, exact_spec())
    model = fit_dfsm(runs, exact_spec(emphasis=(0.3, 3.0), emphasis_rows=["tt_disp"]))
    st = model.structure
    rows = st.unknown_rows
    tower = st.state_names.index("d_tt_disp")
    for i, w in enumerate(WINDS):
        true = _theta(sysm.A[i], sysm.B[i], sysm.c[i], rows)
        got = _theta(model.A[i], model.B[i], model.c[i], rows)
        rel = np.abs(got - true) / np.abs(true).max(axis=1, keepdims=True)
        assert rel.max() < 5e-3, f"bin {w}: max row-relative error of [A|B|c] {rel.max():.2e}"
        other = [r for r in rows if r != tower]
        np.testing.assert_array_equal(model.A[i][other], plain.A[i][other])
        np.testing.assert_array_equal(model.B[i][other], plain.B[i][other])


def test_emphasis_rows_on_noisy_data_move_only_the_listed_row(known):
    """On noisy data the weighting changes the listed row (it is not the plain fit) and leaves
    the others as the plain fit (up to the stability projection, which sees all rows at once)."""
    sysm = known[0]
    noisy = [simulate_known(sysm, w, 300.0, 0.01, seed=s, noise=0.01) for w in WINDS for s in (1, 2)]
    plain = fit_dfsm(noisy, exact_spec(smooth_hz=1.0))
    model = fit_dfsm(noisy, exact_spec(smooth_hz=1.0, emphasis=(0.3, 3.0), emphasis_rows=["tt_disp"]))
    st = model.structure
    tower = st.state_names.index("d_tt_disp")
    other = [r for r in st.unknown_rows if r != tower]
    for i in range(len(WINDS)):
        change = np.abs(model.A[i][tower] - plain.A[i][tower]).max() / np.abs(plain.A[i][tower]).max()
        other_change = np.abs(model.A[i][other] - plain.A[i][other]).max() / np.abs(plain.A[i][other]).max()
        assert change > 1e-3, change
        assert other_change < 0.1 * change, (other_change, change)


def test_emphasis_rows_are_checked():
    from dfsm_core import DFSMError
    with pytest.raises(DFSMError, match="emphasis_rows needs emphasis"):
        FitSpec.from_dict({"emphasis_rows": ["tt_disp"]})
    with pytest.raises(DFSMError, match=r"emphasis_rows: \['tower'\] not among the states"):
        FitSpec.from_dict({"emphasis": [0.3, 3], "emphasis_rows": ["tower"]})
    with pytest.raises(DFSMError, match="list of state names"):
        FitSpec.from_dict({"emphasis": [0.3, 3], "emphasis_rows": "tt_disp"})
    assert FitSpec.from_dict({"emphasis": [0.3, 3], "emphasis_rows": ["tt_disp"]}).to_dict()["emphasis_rows"] == ["tt_disp"]


def test_notching_the_inputs_with_the_states_keeps_the_relation(known):
    """A rotor-harmonic notch on the states only leaves the inputs' content in the notched
    band unexplained; the same notch on the inputs (both sides of xi' = A xi + B u) recovers
    the known matrices far better."""
    sysm, runs = known
    err = {}
    for ni in (False, True):
        model = fit_dfsm(runs, exact_spec(notch_harmonics=[3], notch_width=0.3, notch_inputs=ni))
        rows = model.structure.unknown_rows
        err[ni] = max(
            np.abs(np.hstack([model.A[i][rows], model.B[i][rows]]) - np.hstack([sysm.A[i][rows], sysm.B[i][rows]])).max()
            / np.abs(np.hstack([sysm.A[i][rows], sysm.B[i][rows]])).max() for i in range(len(WINDS)))
    assert err[True] < 0.5 * err[False], err
