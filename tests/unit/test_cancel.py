"""Cooperative cancellation (:mod:`dfsm_core.cancel`): the simulation loops and the OpenFAST
runner stop when their cancel check says so, and only then."""
from __future__ import annotations

import time

import numpy as np
import pytest

from dfsm_core.cancel import CHUNK_STEPS, Cancelled, PollingCheck, cancel_scope, checkpoint, current_check
from dfsm_core.control.fast import FastRosco
from dfsm_core.simulate import DFSMPlant, simulate

from .test_openfast_runner import LC, deck_fst, fake_bin, fake_openfast, tuned  # noqa: F401 - fixtures
from .test_simulate_fused import DT, _env, _model


class Counter:
    """A cancel check that says stop at its ``n``-th call."""

    def __init__(self, n: int) -> None:
        self.n, self.calls = n, 0

    def __call__(self) -> bool:
        self.calls += 1
        return self.calls >= self.n


def test_scopes_combine_and_reset():
    assert current_check() is None
    checkpoint()  # no check: nothing happens
    with cancel_scope(lambda: False):
        checkpoint()
        with cancel_scope(lambda: True):
            with pytest.raises(Cancelled):
                checkpoint()
        checkpoint()
    assert current_check() is None
    assert issubclass(Cancelled, BaseException) and not issubclass(Cancelled, Exception)


def test_polling_check_asks_at_most_once_per_period_and_remembers_stop():
    asked = []
    stop = PollingCheck(lambda: (asked.append(1), len(asked) >= 2)[1], period=0.05)
    assert stop() is False and stop() is False and len(asked) == 1
    time.sleep(0.06)
    assert stop() is True and len(asked) == 2
    assert stop() is True and len(asked) == 2, "a stop is remembered without asking again"
    broken = PollingCheck(lambda: 1 / 0, period=0.0)
    assert broken() is False, "a failing probe never stops good work"


@pytest.mark.shared_data
@pytest.mark.parametrize("engine", ["generic", "auto"])
def test_a_simulation_stops_at_its_cancel_check(openfast_dir, engine):
    env = _env((12.0, 14.0))
    n_t = env["wind"].shape[1]
    model = _model()
    ref = simulate(DFSMPlant(model), FastRosco(openfast_dir / "DISCON.IN", DT, 2), env, DT, engine=engine,
                   should_stop=lambda: False)  # never stops: the same run as without a check
    assert not ref.failed.any() and ref.engine == ("generic" if engine == "generic" else "fast")
    stop = Counter(2)  # the first check is before the loop, the second inside it
    with pytest.raises(Cancelled, match="the simulation was cancelled"):
        simulate(DFSMPlant(model), FastRosco(openfast_dir / "DISCON.IN", DT, 2), env, DT, engine=engine,
                 should_stop=stop)
    assert stop.calls == 2, "it stopped at the check that said so, not later"
    # through a scope (how the workers pass it down), checked often enough
    stop = Counter(10**9)
    with cancel_scope(stop):
        simulate(DFSMPlant(model), FastRosco(openfast_dir / "DISCON.IN", DT, 2), env, DT, engine=engine)
    every = 256 if engine == "generic" else CHUNK_STEPS
    assert stop.calls >= (n_t - 1) // every, (stop.calls, n_t)


def test_a_cancelled_openfast_run_is_killed(tmp_path, deck_fst, tuned, fake_openfast):
    """The stand-in hangs (as a long OpenFAST run would): the check kills its process group
    within about 0.5 s of saying stop; the case files are kept and marked."""
    import json

    from dfsm_core.hf.openfast_runner import CASE_MARKER, run_openfast, write_case_deck

    fake_openfast.setenv("FAKE_OPENFAST_MODE", "hang")
    case = write_case_deck(deck_fst, tmp_path / "case", tuned, LC, validate=False)
    t_stop = time.monotonic() + 1.5
    t0 = time.monotonic()
    with pytest.raises(Cancelled, match="the OpenFAST run was cancelled"):
        run_openfast(case.fst, time_limit_s=60.0, should_stop=lambda: time.monotonic() > t_stop)
    took = time.monotonic() - t0
    assert 1.4 < took < 4.0, took
    assert json.loads((tmp_path / "case" / CASE_MARKER).read_text())["status"] == "failed"
    assert case.fst.is_file()
