"""Multi-fidelity trust region as a pure, resumable state machine (``ask()`` / ``tell()``).

The high-fidelity (HF) objective and every HF constraint are approximated inside a trust
region around the centre ``c`` by the low-fidelity (LF) model plus its own additive
correction (Alexandrov et al. 2001; March & Willcox 2012; the paper's Ref. Jasa 2022),

    s_j(u) = lf_j(u) + e_j(u),   e_j(u) = e0_j + E1_j (u - c),   j = f, g_1 .. g_m,

on the scaled quantities (see :mod:`dfsm_core.optimize.problem`). ``e0 = hf(c) - lf(c)``
matches the value and ``E1`` the slope of ``hf - lf`` *at the current centre*: the model
is first-order consistent at every centre, which is what makes the trust region converge
to a stationary point of the HF problem whatever the LF model (Alexandrov's theorem).

How the slope is obtained (``gradient``)
---------------------------------------
``"fd"`` (default): forward differences at every new centre. The ``n`` points
``c + h e_i`` (``- h`` at the upper bound, or when the ``+`` point failed), ``h = fd_step``,
are evaluated in LF and HF, the HF ones as **one batch** (``n`` hifi workers take one HF
time); ``E1[:, i] = (Δhf_i - Δlf_i) / h``. The step does not follow the radius: it is
chosen for the noise of the metric (rainflow-counted DEL is not smooth below ~1 % of a
variable's range; 2 % is the default, 5 % suits the DEL of short runs (see "A noisy HF"),
``1e-6`` suits analytic problems). The slope error is ``h/2 |e''|`` at every centre,
independent of where the run came from.

``"regression"``: an interpolation set in the sense of Conn, Scheinberg & Vicente
(*Introduction to Derivative-Free Optimization*, ch. 6 and 10), kept poised *relative to
the current sampling radius* ``r = max(fd_step, radius)`` around the *current* centre:
points with both fidelities within ``fit_factor * r`` enter a least-squares linear fit of
``hf - lf``; when their displacements divided by ``r`` have a singular value below 0.5,
model-improvement points ``c +- r e_i`` are added along the missing directions. Old
points are reused, at the price of a slope error ``O(r |e''|)``.

Why ``"fd"`` is the default (measured)
-------------------------------------
Distinct HF evaluations to converge (all to ``|x - x*| <= 1e-3`` scaled) on the known-answer
pairs of ``tests/unit/test_optimize_mf_known_answers.py`` (``fd_step=1e-6``,
``radius_tol=1e-4``), against HF-only COBYQA run to a final radius of 1e-6:

================  =========  ==========  ===============  ================  ======
pair              fd + sr1   fd, none    regression+sr1   regression, none  COBYQA
================  =========  ==========  ===============  ================  ======
circle (constr.)  9          21          41               36                31
offset + bias     20         44          62               60                41
Rosenbrock        41         70          212              110               159
wrong-sign LF     25         15          41               33                30
sharp wrong-sign  36         29          56               44                30
================  =========  ==========  ===============  ================  ======

The regression set reuses old points, but it is accurate only to the scale of its radius,
so it needs the criticality step's radius reductions, each with a batch of new
model-improvement points, before it can certify a stationary point, and with a large
radius its slope is the stale secant of issue #9 (on the DEL problem: the wrong sign).
FD certifies stationarity at the first centre where it holds: its slope does not depend
on the radius, so the criticality step costs no HF evaluation. The price is ``n`` HF
points per accepted centre (one HF batch, so one HF time with ``n`` hifi workers).

``hessian="sr1"`` (default) adds a symmetric-rank-one estimate ``B`` of the curvature of
every correction, updated from the slopes at consecutive centres (the model stays
first-order consistent; only its curvature changes). It halves the HF count where the
correction's curvature is steady (LF = scaled HF plus a smooth bias, the usual DFSM case)
and costs up to 1.7x where it changes quickly (the wrong-sign pairs: a secant curvature
over a long step is stale); ``hessian="none"`` keeps the LF curvature only.

A noisy HF (``noise``)
---------------------
Rainflow-counted DEL is rough: around the paper's ``x_init`` on 3 winds x 1 seed x 200 s,
a quadratic fit over +-10 % of each range leaves an RMS residual of 0.08-0.70 % of DEL_t
(median 0.21 %; ``python -m benchmarks.multifidelity --noise``). Two consequences, measured
on that study (``--methods mf --trace``, 3 starts):

- with forward differences of 2 % the slope error from the noise, ``sqrt(2) 0.002 / 0.02``
  ~ 0.15-0.5 per variable, dominates the slope; the corrected model then predicted merit
  reductions of 6-19 % on steps where the HF fell by less than 1 % or rose, and the run
  spent 7 of its 32 (start 0) and 7 of its 27 (start 1) HF evaluations on rejected trials,
  shrinking the radius from 0.5 to the floor. The step is therefore set near the balance of
  noise and truncation error, ``h ~ sqrt(noise / |f''|)``: 5 % of each range.
- no trial is spent on a step the noise could explain: when the predicted reduction is at
  most :meth:`TrustRegion.noise_bound` (the standard deviation of the actual reduction plus
  that of the linear term's noise along the step), the radius shrinks without an HF
  evaluation, and at the floor the run has converged (status 3). This is the criticality
  test of a noisy function: the first-order consistent model predicts no decrease that
  the HF could show within the trust region. With ``noise=0`` (the default) nothing changes.

Measured (same study, ``fd_step=0.05``, ``noise=0.002``; the per-start breakdown is printed
by the benchmark): start 0 went from 32 HF evaluations (7 rejected trials) and DEL_t 5.615e7
to 26 (1 rejected; 5 start, 16 slope points at 4 accepted centres, 4 accepted trials) and
5.571e7; start 1 from 27 (7 rejected) and 6.055e7 to 21 (6 rejected) and 5.705e7; HF-only
COBYQA from start 1 reached 5.541e7 in 51. A bound of twice the worst case,
``2 noise (1 + |d|_1 / h)`` with ``noise=0.003``, stopped start 0 after 15 HF evaluations but
5.7 % higher, so the bound is the one-standard-deviation one above. What is left: ``n`` slope
points per accepted centre (first-order consistency at every centre costs ``n + 1`` HF
evaluations per accepted step), and the roughness of the LF itself (a DFSM with a rainflow
DEL): at start 1's last centre the model predicted a reduction of 0.0073-0.0076 at every
radius from 0.095 down to 0.02, a step-size-independent offset of ``lf`` at the centre that
the HF did not confirm (5 rejected trials).

Subproblem, ratio test, radius
------------------------------
The subproblem, solved by the caller in process (:func:`solve_subproblem`, or the batched
solver of :mod:`dfsm_core.optimize.evaluators`), minimizes the surrogate ℓ1 merit
``s_f(u) + penalty * sum(max(s_g(u), 0))`` over the unit box intersected with
``|u - c|_inf <= radius``. The candidate is evaluated in HF and

    rho = (merit_hf(c) - merit_hf(u)) / (merit_s(c) - merit_s(u))

(``merit_s(c) = merit_hf(c)`` by consistency) decides: accept (the centre moves) when
``rho >= eta_accept`` *and* the HF merit decreased, otherwise shrink the radius to
``shrink * radius``. After an accepted step the radius follows the step (Powell's rule,
:meth:`TrustRegion._update_radius`). The radius never goes below its floor ``radius_tol``.
A ratio always pairs an HF result with the prediction of the model that proposed the step.

Stopping (``converged`` only on a criticality test)
---------------------------------------------------
At every centre whose model is complete, the criticality measure

    chi = merit_lin(c; 0) - min_{d: 0 <= c + d <= 1, |d|_inf <= 1} merit_lin(c; d)

is computed from the model's slopes at the centre (``merit_lin`` is the ℓ1 merit of the
linearized objective and constraints; without constraints ``chi`` is the ℓ1 norm of the
projected gradient). If ``chi <= gtol`` at a feasible centre the radius is reduced to its floor (the criticality
step; with ``"fd"`` this changes nothing in the model, with ``"regression"`` it re-poises
the set) and, at the floor, the run has **converged** (status 1). It has also converged when
a step at the minimum radius brings no HF merit decrease (status 2: no HF-improving step
possible at the minimum radius) or the model predicts no decrease there (status 3). A
budget (``max_hf``, ``max_iter``) or the caller stops the run *without* convergence.

The result is the best *feasible* HF point ever evaluated (the least infeasible one when
none is feasible), not the last one; :class:`~dfsm_core.optimize.problem.OptimizeResult`
carries ``converged``, ``message`` and ``at_bounds``.

A changing LF model
-------------------
The LF may change between iterations (e.g. a DFSM refitted after each HF batch). Call
:meth:`TrustRegion.set_lf_version` with a new JSON value (a model id, a counter) before the
next :meth:`~TrustRegion.ask`: every stored LF value is dropped (HF values are kept), a
pending LF request or subproblem is withdrawn (its reply will be ignored), and the next
requests re-evaluate the new LF at the centre and at its probe points, so the correction is
recomputed at the centre for the new model. A step already waiting for its HF value keeps
the prediction of the model that proposed it, so no ratio mixes two models. The state field
``lf_version`` holds the current version and ``lf_changes`` counts the changes.

Resumability
------------
Every quantity of the state is a plain JSON value (floats round-trip exactly), there is no
random number generator, and the next request is a deterministic function of the state: a
run restored from any intermediate ``state_dict()`` follows exactly the trajectory of an
uninterrupted run.

Requests
--------
``ask()`` returns a :class:`Request`:

- ``kind="lf"``: evaluate ``points`` at low fidelity; ``tell(list of EvalResult)``;
- ``kind="hf"``: evaluate ``points`` at high fidelity; ``tell(list of EvalResult)``;
- ``kind="lf_subproblem"``: solve ``request.subproblem`` (e.g. with
  :func:`solve_subproblem`); ``tell(SubproblemResult)``;
- ``kind="done"``: finished; ``result()`` gives the :class:`OptimizeResult`.

Status codes
------------
Converged: 1 criticality measure ``chi <= gtol`` at the minimum radius; 2 no HF-improving
step at the minimum radius; 3 the model predicts no merit reduction at the minimum radius.
Not converged: 4 ``max_iter`` reached; 5 ``max_hf`` budget reached; 6 stopped by the caller;
7 the LF model failed at every candidate down to the minimum radius; -1 an evaluation failed
at the initial point.
"""
from __future__ import annotations

import copy
import logging
import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from scipy.optimize import linprog, minimize

from .._validation import DFSMError
from .problem import (
    EvalResult,
    IterationRecord,
    OptimizeResult,
    Problem,
    ProblemError,
    make_result,
    merit_value,
)

__all__ = [
    "StateError",
    "TrustRegionOptions",
    "Subproblem",
    "SubproblemResult",
    "Request",
    "TrustRegion",
    "solve_subproblem",
    "criticality",
    "hf_call_breakdown",
    "STATUS_CONVERGED",
]

logger = logging.getLogger(__name__)

STATE_VERSION = 2
#: Status codes that count as convergence.
STATUS_CONVERGED = (1, 2, 3)
#: Two points closer than this (infinity norm, unit box) are the same point.
DUP_TOL = 1e-10
#: A regression set is poised when every singular value of its displacements / r is >= POISE.
POISE = 0.5
#: Value added to the LF centre values where an LF evaluation fails inside the subproblem.
LF_FAIL_PENALTY = 1.0e6
#: The radius is "at its floor" within this relative tolerance.
_FLOOR_RTOL = 1e-12


class StateError(DFSMError):
    """A trust-region state, request or reply is inconsistent; the message says which."""


# ----------------------------------------------------------------------------- options
@dataclass(frozen=True)
class TrustRegionOptions:
    """Options of :class:`TrustRegion`; lengths are in the unit box, merits scaled.

    The defaults suit noisy metrics (rainflow DEL is not smooth in the variables): the
    finite-difference step is 2 % of each range and the radius floor 1 %. Analytic
    problems converge tighter with ``fd_step=1e-6`` and a smaller ``radius_tol``.

    Parameters
    ----------
    initial_radius, max_radius : float
        Initial and largest trust radius (infinity norm).
    radius_tol : float
        Floor of the radius: the criticality test and the "no HF-improving step" test
        apply there (see the module docstring).
    gtol : float
        Criticality tolerance: converged when the criticality measure of the corrected
        model at the centre (projected-gradient norm for bound constraints) is at most
        ``gtol`` at the minimum radius.
    xtol : float
        A subproblem step shorter than this is no step (the radius shrinks; at the floor
        the run has converged, status 3).
    ftol : float
        A predicted merit reduction below ``ftol * (1 + |merit|)`` is no reduction (same).
    max_iter : int
        Largest number of iterations (subproblem solves).
    max_hf : int, optional
        Budget of distinct HF evaluations; reaching it is ``converged: false``.
    eta_accept, eta_grow : float
        Accept when ``rho >= eta_accept`` (and the merit decreased); grow when ``rho >=
        eta_grow`` and the step reached the boundary.
    shrink, grow : float
        Radius factors, ``0 < shrink < 1 < grow``.
    penalty : float
        ℓ1 penalty weight of the scaled constraint violation in the merit.
    feas_tol : float
        A point is feasible when every scaled constraint is ``<= feas_tol``.
    gradient : {"fd", "regression"}
        How the correction slope ``E1`` is obtained (see the module docstring).
    hessian : {"sr1", "none"}
        Curvature of the correction: ``"sr1"`` updates ``B`` of every function from the
        slopes at consecutive centres (symmetric rank one); ``"none"`` keeps it zero (the
        LF model's curvature only).
    fd_step : float
        Forward-difference step of the HF slope (``"fd"``), smallest sampling radius
        (``"regression"``).
    noise : float
        Noise of the scaled HF merit (the objective is scaled by its value at ``x0``, so a
        relative noise of 0.5 % is 0.005); 0 for a smooth HF. A step whose predicted merit
        reduction is within :meth:`TrustRegion.noise_bound` is no step: no HF evaluation is
        spent on it, the radius shrinks, and at the floor the run has converged (status 3:
        the first-order consistent model predicts no decrease the HF could show).
    fit_factor : float
        ``"regression"``: points within ``fit_factor * r`` of the centre enter the fit.
    lf_fd_step : float
        Finite-difference step of the LF gradient inside the subproblem.
    lf_fd_scheme : {"central", "forward"}
        Finite-difference scheme inside the subproblem.
    lf_maxiter : int
        SLSQP iterations per subproblem.
    lf_ftol : float
        SLSQP tolerance.
    """

    initial_radius: float = 0.2
    max_radius: float = 1.0
    radius_tol: float = 1e-2
    gtol: float = 1e-4
    xtol: float = 1e-3
    ftol: float = 1e-6
    max_iter: int = 50
    max_hf: int | None = None
    eta_accept: float = 0.1
    eta_grow: float = 0.75
    shrink: float = 0.5
    grow: float = 2.0
    penalty: float = 10.0
    feas_tol: float = 1e-6
    gradient: str = "fd"
    hessian: str = "sr1"
    fd_step: float = 0.02
    noise: float = 0.0
    fit_factor: float = 1.0
    lf_fd_step: float = 5e-3
    lf_fd_scheme: str = "central"
    lf_maxiter: int = 100
    lf_ftol: float = 1e-10

    def __post_init__(self) -> None:
        def pos(name, upper=None):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
                raise ProblemError(f"options.{name} must be a positive finite number; got {v!r}")
            if upper is not None and v > upper:
                raise ProblemError(f"options.{name} must be <= {upper:g}; got {v!r}")
            object.__setattr__(self, name, float(v))

        for name in ("initial_radius", "max_radius", "radius_tol", "gtol", "xtol", "ftol", "penalty",
                     "fit_factor", "lf_ftol"):
            pos(name)
        pos("fd_step", 0.5)
        pos("lf_fd_step", 0.5)
        if self.initial_radius > self.max_radius:
            raise ProblemError(f"options.initial_radius ({self.initial_radius:g}) exceeds "
                               f"options.max_radius ({self.max_radius:g})")
        if self.radius_tol > self.initial_radius:
            raise ProblemError(f"options.radius_tol ({self.radius_tol:g}) exceeds "
                               f"options.initial_radius ({self.initial_radius:g})")
        if not 0 < self.shrink < 1:
            raise ProblemError(f"options.shrink must be in (0, 1); got {self.shrink!r}")
        if not self.grow >= 1:
            raise ProblemError(f"options.grow must be >= 1; got {self.grow!r}")
        if not 0 <= self.eta_accept < self.eta_grow <= 1:
            raise ProblemError(f"options: need 0 <= eta_accept < eta_grow <= 1; got "
                               f"eta_accept={self.eta_accept!r}, eta_grow={self.eta_grow!r}")
        if not (isinstance(self.noise, (int, float)) and not isinstance(self.noise, bool)
                and math.isfinite(self.noise) and 0 <= self.noise < 1):
            raise ProblemError(f"options.noise must be a number in [0, 1); got {self.noise!r}")
        object.__setattr__(self, "noise", float(self.noise))
        if not (isinstance(self.feas_tol, (int, float)) and math.isfinite(self.feas_tol) and self.feas_tol >= 0):
            raise ProblemError(f"options.feas_tol must be a finite number >= 0; got {self.feas_tol!r}")
        for name in ("max_iter", "lf_maxiter"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ProblemError(f"options.{name} must be a positive integer; got {v!r}")
        if self.max_hf is not None and (not isinstance(self.max_hf, int) or isinstance(self.max_hf, bool)
                                        or self.max_hf < 1):
            raise ProblemError(f"options.max_hf must be a positive integer or None; got {self.max_hf!r}")
        if self.gradient == "zeroth":
            raise ProblemError("options.gradient 'zeroth' was removed: a zeroth-order correction is not "
                               "first-order consistent and cannot converge to the HF optimum; use 'fd' "
                               "(default) or 'regression'")
        if self.gradient not in ("fd", "regression"):
            raise ProblemError(f"options.gradient must be 'fd' or 'regression'; got {self.gradient!r}")
        if self.hessian not in ("sr1", "none"):
            raise ProblemError(f"options.hessian must be 'sr1' or 'none'; got {self.hessian!r}")
        if self.lf_fd_scheme not in ("central", "forward"):
            raise ProblemError(f"options.lf_fd_scheme must be 'central' or 'forward'; got {self.lf_fd_scheme!r}")

    def to_dict(self) -> dict:
        """JSON-ready options."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> "TrustRegionOptions":
        """Inverse of :meth:`to_dict`; unknown fields raise :class:`ProblemError`."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ProblemError(f"options: unknown field {unknown[0]!r}; expected some of {sorted(known)}")
        return cls(**dict(d))


def criticality(center: np.ndarray, values: np.ndarray, slopes: np.ndarray, penalty: float) -> float:
    """Criticality measure of the ℓ1 merit of a linear model at ``center`` (unit box).

    ``chi = merit_lin(0) - min merit_lin(d)`` over ``0 <= center + d <= 1``, ``|d|_inf <= 1``,
    with ``merit_lin(d) = (f + G_f d) + penalty * sum(max(g_j + G_j d, 0))``; ``values`` are
    ``[f, g_1..g_m]`` and ``slopes`` their gradients, shape ``(1 + m, n)``. Zero exactly at a
    stationary point of the merit (a KKT point when ``penalty`` exceeds the multipliers);
    without constraints it is the ℓ1 norm of the projected gradient. Solved as a small LP
    (HiGHS, deterministic).
    """
    c = np.asarray(center, dtype=float)
    v = np.asarray(values, dtype=float)
    G = np.asarray(slopes, dtype=float).reshape(v.size, c.size)
    m = v.size - 1
    lo = np.maximum(-1.0, -c)
    hi = np.minimum(1.0, 1.0 - c)
    base = penalty * float(np.sum(np.maximum(v[1:], 0.0)))
    if m == 0:
        g = G[0]
        return float(np.sum(np.maximum(-g * hi, -g * lo)))
    cost = np.concatenate([G[0], np.full(m, penalty)])
    a_ub = np.hstack([G[1:], -np.eye(m)])  # G_j d - t_j <= -g_j
    b_ub = -v[1:]
    bounds = [(float(a), float(b)) for a, b in zip(lo, hi)] + [(0.0, None)] * m
    res = linprog(cost, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
    if res.status != 0:  # pragma: no cover - the LP is always feasible and bounded
        return math.inf
    return max(0.0, base - float(res.fun))


# ----------------------------------------------------------------------------- messages
@dataclass(frozen=True)
class Subproblem:
    """Everything needed to solve one trust-region subproblem on the corrected LF model.

    All vectors are in the unit box; values are scaled ``[f, g_1..g_m]``.

    Attributes
    ----------
    center : tuple of float, shape (n,)
        Trust-region centre ``c``.
    radius : float
        Trust radius (infinity norm).
    lower, upper : tuple of float, shape (n,)
        Box ``[0, 1]^n`` intersected with the trust region.
    lf_center : tuple of float, shape (1 + m,)
        LF values at the centre (already evaluated; no LF call needed there).
    correction_value : tuple of float, shape (1 + m,)
        ``e0 = hf(c) - lf(c)``.
    correction_gradient : tuple of tuple of float, shape (1 + m, n)
        ``E1``, slope of ``hf - lf`` at the centre.
    correction_hessian : tuple, shape (1 + m, n, n), optional
        ``B``, quasi-Newton (SR1) curvature of ``hf - lf`` (empty: none); the correction
        is ``e0 + E1 d + d^T B d / 2``, ``d = u - c``.

    penalty : float
        ℓ1 penalty weight of the merit.
    fd_step, fd_scheme, maxiter, ftol
        LF finite-difference step and scheme, SLSQP iterations and tolerance.
    problem : dict
        :meth:`Problem.to_dict` of the (scale-resolved) problem, to map unit points to
        physical points and metrics to scaled values.
    """

    center: tuple[float, ...]
    radius: float
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    lf_center: tuple[float, ...]
    correction_value: tuple[float, ...]
    correction_gradient: tuple[tuple[float, ...], ...]
    penalty: float
    fd_step: float
    fd_scheme: str
    maxiter: int
    ftol: float
    problem: dict
    correction_hessian: tuple = ()

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(e0, E1)`` as arrays of shapes ``(1 + m,)`` and ``(1 + m, n)``."""
        k, n = len(self.correction_value), len(self.center)
        return (np.asarray(self.correction_value, dtype=float),
                np.asarray(self.correction_gradient, dtype=float).reshape(k, n))

    def hessian(self) -> np.ndarray:
        """``B`` as an array of shape ``(1 + m, n, n)`` (zeros when there is none)."""
        k, n = len(self.correction_value), len(self.center)
        if not self.correction_hessian:
            return np.zeros((k, n, n))
        return np.asarray(self.correction_hessian, dtype=float).reshape(k, n, n)

    def correction(self, u: np.ndarray) -> np.ndarray:
        """``e(u) = e0 + E1 d + d^T B d / 2``, ``d = u - c``, shape ``(1 + m,)``."""
        e0, e1 = self.arrays()
        d = np.asarray(u, dtype=float) - np.asarray(self.center)
        out = e0 + e1 @ d
        if self.correction_hessian:
            out = out + 0.5 * np.einsum("i,kij,j->k", d, self.hessian(), d)
        return out

    def correction_jacobian(self, u: np.ndarray) -> np.ndarray:
        """Gradient of :meth:`correction`, ``E1 + B d``, shape ``(1 + m, n)``."""
        _, e1 = self.arrays()
        if not self.correction_hessian:
            return e1
        d = np.asarray(u, dtype=float) - np.asarray(self.center)
        return e1 + self.hessian() @ d

    def corrected(self, u: np.ndarray, lf_values: np.ndarray) -> np.ndarray:
        """Surrogate values ``lf(u) + e(u)``, shape ``(1 + m,)``."""
        return np.asarray(lf_values, dtype=float) + self.correction(u)

    def merit(self, values: np.ndarray) -> float:
        """ℓ1 merit of scaled values."""
        return merit_value(values, self.penalty)

    def to_dict(self) -> dict:
        """JSON-ready form."""
        d = asdict(self)
        for k in ("center", "lower", "upper", "lf_center", "correction_value"):
            d[k] = [float(v) for v in d[k]]
        d["correction_gradient"] = [[float(v) for v in row] for row in self.correction_gradient]
        d["correction_hessian"] = [[[float(v) for v in row] for row in mat] for mat in self.correction_hessian]
        d["problem"] = copy.deepcopy(self.problem)
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "Subproblem":
        """Inverse of :meth:`to_dict`."""
        d = dict(d)
        for k in ("center", "lower", "upper", "lf_center", "correction_value"):
            d[k] = tuple(float(v) for v in d[k])
        d["correction_gradient"] = tuple(tuple(float(v) for v in row) for row in d["correction_gradient"])
        d["correction_hessian"] = tuple(tuple(tuple(float(v) for v in row) for row in mat)
                                        for mat in d.get("correction_hessian") or ())
        return cls(**d)


@dataclass(frozen=True)
class Request:
    """What the trust region needs next (see the module docstring).

    Attributes
    ----------
    kind : {"lf", "hf", "lf_subproblem", "done"}
        Type of work.
    id : int
        Sequence number; pass it back to :meth:`TrustRegion.tell` to make a repeated
        delivery of the same reply a no-op.
    points : tuple of dict
        Points to evaluate (physical units) for ``"lf"`` and ``"hf"``.
    unit_points : tuple of tuple of float
        The same points in the unit box.
    subproblem : Subproblem, optional
        For ``"lf_subproblem"``.
    status : int, optional
        Final status for ``"done"``.
    message : str
        Final message for ``"done"``.
    """

    kind: str
    id: int
    points: tuple[dict, ...] = ()
    unit_points: tuple[tuple[float, ...], ...] = ()
    subproblem: Subproblem | None = None
    status: int | None = None
    message: str = ""

    @property
    def fidelity(self) -> str | None:
        """``"low"`` or ``"high"`` for evaluation requests, else ``None``."""
        return {"lf": "low", "hf": "high"}.get(self.kind)

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {"kind": self.kind, "id": self.id, "points": [dict(p) for p in self.points],
                "unit_points": [[float(v) for v in u] for u in self.unit_points],
                "subproblem": None if self.subproblem is None else self.subproblem.to_dict(),
                "status": self.status, "message": self.message}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Request":
        """Inverse of :meth:`to_dict`."""
        return cls(kind=d["kind"], id=int(d["id"]), points=tuple(dict(p) for p in d.get("points", [])),
                   unit_points=tuple(tuple(float(v) for v in u) for u in d.get("unit_points", [])),
                   subproblem=None if d.get("subproblem") is None else Subproblem.from_dict(d["subproblem"]),
                   status=d.get("status"), message=d.get("message", ""))


@dataclass
class SubproblemResult:
    """Reply to an ``"lf_subproblem"`` request.

    Attributes
    ----------
    candidate : tuple of float, shape (n,)
        Candidate point in the unit box (inside ``[lower, upper]``).
    metrics : dict of str to float, optional
        Raw LF metrics at the candidate; ``None`` only when the candidate is the centre.
    n_lf : int
        Distinct LF evaluations spent on the subproblem.
    message : str
        Solver message.
    """

    candidate: tuple[float, ...]
    metrics: dict[str, float] | None
    n_lf: int = 0
    message: str = ""

    def to_dict(self) -> dict:
        """JSON-ready form (non-finite metrics become ``None``)."""
        return {"candidate": [float(v) for v in self.candidate],
                "metrics": None if self.metrics is None else
                {k: (float(v) if math.isfinite(v) else None) for k, v in self.metrics.items()},
                "n_lf": int(self.n_lf), "message": self.message}

    @classmethod
    def from_dict(cls, d: Mapping) -> "SubproblemResult":
        """Inverse of :meth:`to_dict`."""
        m = d.get("metrics")
        return cls(candidate=tuple(float(v) for v in d["candidate"]),
                   metrics=None if m is None else {k: float("nan") if v is None else float(v) for k, v in m.items()},
                   n_lf=int(d.get("n_lf", 0)), message=d.get("message", ""))


# ----------------------------------------------------------------------------- machine
def _clean_metrics(metrics: Mapping[str, float]) -> dict:
    return {k: (float(v) if math.isfinite(float(v)) else None) for k, v in metrics.items()}


def _metrics_from_state(d: Mapping) -> dict[str, float]:
    return {k: (float("nan") if v is None else float(v)) for k, v in d.items()}


class TrustRegion:
    """Multi-fidelity trust-region optimizer as a pure ``ask()`` / ``tell()`` state machine.

    Parameters
    ----------
    problem : Problem
        Single-objective problem. Automatic objective scales (``scale=None``) are resolved
        from the HF metrics at the initial point.
    x0 : dict or array_like, optional
        Initial point (physical units); default ``problem.x0``. The run starts exactly
        there (no random start).
    options : TrustRegionOptions, optional
        Algorithm options.
    lf_version : JSON value, optional
        Version of the LF model the first LF values come from (see
        :meth:`set_lf_version`).

    Examples
    --------
    >>> tr = TrustRegion(problem)                                   # doctest: +SKIP
    >>> while (req := tr.ask()).kind != "done":                     # doctest: +SKIP
    ...     if req.kind == "lf_subproblem":
    ...         tr.tell(solve_subproblem(req.subproblem, lambda p: ev.evaluate(p, "low")))
    ...     else:
    ...         tr.tell(ev.evaluate(list(req.points), req.fidelity))
    ...     save(json.dumps(tr.state_dict()))
    >>> tr.result()                                                 # doctest: +SKIP
    """

    def __init__(self, problem: Problem, x0: Mapping[str, float] | Sequence[float] | None = None,
                 options: TrustRegionOptions | None = None, *, lf_version: Any = 0) -> None:
        if not isinstance(problem, Problem):
            raise ProblemError(f"problem must be a Problem; got {type(problem).__name__}")
        problem.objective  # exactly one objective
        options = TrustRegionOptions() if options is None else options
        if isinstance(options, Mapping):
            options = TrustRegionOptions.from_dict(options)
        u0 = problem.to_unit(problem.x0 if x0 is None else x0, "x0")
        self._s: dict[str, Any] = {
            "version": STATE_VERSION,
            "problem": problem.to_dict(),
            "options": options.to_dict(),
            "x0": [float(v) for v in u0],
            "center": 0,
            "radius": float(options.initial_radius),
            "iteration": 0,
            "archive": [self._new_entry(u0, "center")],
            "candidate": None,
            "pending": None,
            "next_id": 0,
            "n_lf": 0,
            "n_hf": 0,
            "history": [],
            "status": None,
            "message": "",
            "lf_version": copy.deepcopy(lf_version),
            "lf_changes": 0,
            "criticality": None,
            "curvature": None,
        }
        self._load()

    # ------------------------------------------------------------------ state
    def _load(self) -> None:
        self.problem = Problem.from_dict(self._s["problem"])
        self.options = TrustRegionOptions.from_dict(self._s["options"])

    def state_dict(self) -> dict:
        """The complete state as plain JSON values (a deep copy).

        Keys: ``version``, ``problem`` (:meth:`Problem.to_dict`, scales resolved once known),
        ``options``, ``x0`` (unit box), ``center`` (archive index), ``radius``,
        ``iteration``, ``archive`` (list of points: ``u``, ``lf``/``hf`` metrics or ``None``,
        ``lf_reason``/``hf_reason`` when failed, ``role``), ``candidate`` (step awaiting its
        HF value), ``pending`` (the outstanding request), ``next_id``, ``n_lf``, ``n_hf``,
        ``history`` (list of :meth:`IterationRecord.to_dict`), ``status``, ``message``,
        ``lf_version`` / ``lf_changes`` (see :meth:`set_lf_version`), ``criticality`` (the
        last criticality measure and where it was computed), ``curvature`` (the SR1
        matrices ``B`` and the slope they were last updated with).
        """
        return copy.deepcopy(self._s)

    @classmethod
    def from_state(cls, state: Mapping) -> "TrustRegion":
        """Rebuild a machine from :meth:`state_dict` output (e.g. after ``json.loads``)."""
        if not isinstance(state, Mapping):
            raise StateError(f"state must be a mapping; got {type(state).__name__}")
        if state.get("version") != STATE_VERSION:
            raise StateError(f"state version {state.get('version')!r} is not supported; expected {STATE_VERSION} "
                             f"(version 1 was the staged trust region without first-order consistency: "
                             f"start the study again)")
        required = ("problem", "options", "x0", "center", "radius", "iteration", "archive", "candidate",
                    "pending", "next_id", "n_lf", "n_hf", "history", "status", "message", "lf_version",
                    "lf_changes", "criticality", "curvature")
        missing = [k for k in required if k not in state]
        if missing:
            raise StateError(f"state lacks field {missing[0]!r}")
        obj = cls.__new__(cls)
        obj._s = copy.deepcopy(dict(state))
        obj._load()
        if not 0 <= obj._s["center"] < len(obj._s["archive"]):
            raise StateError(f"state field 'center' = {obj._s['center']!r} is not an archive index")
        return obj

    # ------------------------------------------------------------------ read-only views
    @property
    def done(self) -> bool:
        """True once the run has stopped."""
        return self._s["status"] is not None

    @property
    def status(self) -> int | None:
        """Final status code (``None`` while running)."""
        return self._s["status"]

    @property
    def message(self) -> str:
        """Final message (empty while running)."""
        return self._s["message"]

    @property
    def converged(self) -> bool:
        """True when the run stopped on a convergence test (status 1, 2 or 3)."""
        return self._s["status"] in STATUS_CONVERGED

    @property
    def radius(self) -> float:
        """Current trust radius (unit box, infinity norm)."""
        return float(self._s["radius"])

    @property
    def center(self) -> dict[str, float]:
        """Current centre in physical units."""
        return self.problem.from_unit(self._u(self._s["center"]))

    @property
    def center_unit(self) -> np.ndarray:
        """Current centre in the unit box, shape ``(n,)``."""
        return self._u(self._s["center"])

    @property
    def n_lf(self) -> int:
        """Distinct LF evaluations so far (requests plus subproblem solves)."""
        return int(self._s["n_lf"])

    @property
    def n_hf(self) -> int:
        """Distinct HF evaluations so far."""
        return int(self._s["n_hf"])

    @property
    def iteration(self) -> int:
        """Iterations (subproblem solves) completed."""
        return int(self._s["iteration"])

    @property
    def history(self) -> list[IterationRecord]:
        """Per-iteration records."""
        return [IterationRecord.from_dict(h) for h in self._s["history"]]

    @property
    def lf_version(self) -> Any:
        """Version of the LF model the stored LF values come from."""
        return copy.deepcopy(self._s["lf_version"])

    # ------------------------------------------------------------------ LF model changes
    def set_lf_version(self, version: Any) -> bool:
        """Declare that the LF model changed (e.g. the DFSM was refitted on new HF runs).

        Every stored LF value is dropped (HF values are kept); a pending ``"lf"`` or
        ``"lf_subproblem"`` request is withdrawn (a late reply to it is ignored, as a
        repeated one is); the next :meth:`ask` re-evaluates the new LF at the centre and at
        its probe points, so the correction ``e0, E1`` is recomputed at the centre for the
        new model. A candidate waiting for its HF value keeps the prediction of the model
        that proposed it, so a ratio never mixes two models. Call it between a
        :meth:`tell` and the next :meth:`ask`, with the evaluator already on the new model.

        Parameters
        ----------
        version : JSON value
            Anything that identifies the model (a counter, a model id); stored in the state.

        Returns
        -------
        bool
            False when ``version`` equals the current one (nothing changes).
        """
        s = self._s
        if version == s["lf_version"]:
            return False
        s["lf_version"] = copy.deepcopy(version)
        s["lf_changes"] += 1
        s["criticality"] = None
        for e in s["archive"]:
            e["lf"] = None
            e["lf_reason"] = None
        pend = s["pending"]
        if pend is not None and pend["request"]["kind"] in ("lf", "lf_subproblem"):
            s["pending"] = None
        logger.info("trust region: LF model changed to version %r; LF values dropped", version)
        return True

    # ------------------------------------------------------------------ archive helpers
    @staticmethod
    def _new_entry(u: np.ndarray, role: str) -> dict:
        return {"u": [float(v) for v in u], "lf": None, "lf_reason": None,
                "hf": None, "hf_reason": None, "role": role}

    def _u(self, i: int) -> np.ndarray:
        return np.array(self._s["archive"][i]["u"], dtype=float)

    @staticmethod
    def _state_of(e: Mapping, fid: str) -> str:
        if e[f"{fid}_reason"] is not None:
            return "failed"
        return "none" if e[fid] is None else "ok"

    def _complete(self, i: int) -> bool:
        e = self._s["archive"][i]
        return e["lf"] is not None and e["hf"] is not None

    def _failed(self, i: int) -> bool:
        e = self._s["archive"][i]
        return e["lf_reason"] is not None or e["hf_reason"] is not None

    def _values(self, i: int, fid: str) -> np.ndarray:
        return self.problem.scaled(_metrics_from_state(self._s["archive"][i][fid]))

    def _merit(self, values: np.ndarray) -> float:
        return merit_value(values, self.options.penalty)

    def _find(self, u: np.ndarray) -> int | None:
        for i, e in enumerate(self._s["archive"]):
            if np.max(np.abs(np.asarray(e["u"]) - u)) <= DUP_TOL:
                return i
        return None

    def _add(self, u: np.ndarray, role: str) -> int:
        i = self._find(u)
        if i is not None:
            return i
        self._s["archive"].append(self._new_entry(u, role))
        return len(self._s["archive"]) - 1

    def _at_floor(self, radius: float | None = None) -> bool:
        r = float(self._s["radius"]) if radius is None else radius
        return r <= self.options.radius_tol * (1.0 + _FLOOR_RTOL)

    # ------------------------------------------------------------------ correction model
    def _sampling_radius(self) -> float:
        """``"regression"``: ``r = max(fd_step, radius)``, the scale the set is poised at."""
        return max(self.options.fd_step, float(self._s["radius"]))

    def _fd_points(self, create: bool) -> list[int | None]:
        """Archive indices of the forward-difference points of the centre (``None``: unusable)."""
        uc = self.center_unit
        h = self.options.fd_step
        out: list[int | None] = []
        for i in range(uc.size):
            chosen = None
            for sg in ((1.0, -1.0) if uc[i] + h <= 1.0 else (-1.0, 1.0)):
                p = uc.copy()
                p[i] += sg * h
                if not 0.0 <= p[i] <= 1.0:
                    continue
                j = self._find(p)
                if j is not None and self._failed(j):
                    continue
                if j is None:
                    if not create:
                        chosen = -1
                        break
                    j = self._add(p, "probe")
                chosen = j
                break
            out.append(None if chosen is None or chosen < 0 else chosen)
        return out

    def _near(self, radius: float) -> list[int]:
        """Archive indices (not the centre) within ``radius`` of the centre."""
        c = self._s["center"]
        uc = self._u(c)
        out = []
        for i, e in enumerate(self._s["archive"]):
            if i != c and np.max(np.abs(np.asarray(e["u"]) - uc)) <= radius * (1.0 + 1e-12):
                out.append(i)
        return out

    def _regression_points(self) -> list[int]:
        r = self._sampling_radius()
        return [i for i in self._near(self.options.fit_factor * r) if not self._failed(i)]

    def _select_probes(self) -> list[int]:
        """Archive indices whose evaluations the model at the centre needs."""
        if self.options.gradient == "fd":
            return [j for j in self._fd_points(create=True) if j is not None]
        uc = self.center_unit
        r = self._sampling_radius()
        usable = self._regression_points()
        rows = [(self._u(i) - uc) / r for i in usable]
        tried: set[int] = set()
        new: list[np.ndarray] = []
        n = uc.size
        while True:
            if rows:
                _, sv, vt = np.linalg.svd(np.array(rows), full_matrices=True)
                k = int(np.sum(sv >= POISE))
                null = vt[k:]
            else:
                null = np.eye(n)
            if null.shape[0] == 0:
                break
            proj = np.linalg.norm(null, axis=0)
            chosen = None
            for i in np.argsort(-proj, kind="stable"):
                i = int(i)
                if i in tried or proj[i] < 1e-9:
                    continue
                tried.add(i)
                for sg in ((1.0, -1.0) if uc[i] + r <= 1.0 else (-1.0, 1.0)):
                    p = uc.copy()
                    p[i] = float(np.clip(uc[i] + sg * r, 0.0, 1.0))
                    if abs(p[i] - uc[i]) < POISE * r:
                        continue
                    j = self._find(p)
                    if j is not None and self._failed(j):
                        continue
                    chosen = p
                    break
                if chosen is not None:
                    break
            if chosen is None:
                break
            rows.append((chosen - uc) / r)
            new.append(chosen)
        out = list(usable)
        for p in new:
            j = self._add(p, "probe")
            if j not in out:
                out.append(j)
        return out

    def _model(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(e0, E1, G)``: value and slope of the HF - LF correction at the centre, and the
        HF slope ``G`` (the corrected model's slope at the centre), shapes ``(1+m,)``,
        ``(1+m, n)``, ``(1+m, n)``."""
        c = self._s["center"]
        uc = self._u(c)
        hc = self._values(c, "hf")
        lc = self._values(c, "lf")
        k, n = hc.size, uc.size
        e1 = np.zeros((k, n))
        g = np.zeros((k, n))
        if self.options.gradient == "fd":
            for i, j in enumerate(self._fd_points(create=False)):
                if j is None or not self._complete(j):
                    continue  # a direction without usable probes keeps the LF slope
                step = float(self._u(j)[i] - uc[i])
                dh = self._values(j, "hf") - hc
                dl = self._values(j, "lf") - lc
                g[:, i] = dh / step
                e1[:, i] = (dh - dl) / step
            return hc - lc, e1, g
        pts = [i for i in self._regression_points() if self._complete(i)]
        if pts:
            disp = np.array([self._u(i) - uc for i in pts])
            dh = np.array([self._values(i, "hf") - hc for i in pts])
            dl = np.array([self._values(i, "lf") - lc for i in pts])
            g = np.linalg.lstsq(disp, dh, rcond=None)[0].T
            e1 = g - np.linalg.lstsq(disp, dl, rcond=None)[0].T
        return hc - lc, e1, g

    def _correction(self) -> tuple[np.ndarray, np.ndarray]:
        """``(e0, E1)``: value and slope of the HF - LF correction at the centre."""
        e0, e1, _ = self._model()
        return e0, e1

    def correction_points(self) -> list[list[float]]:
        """Unit-box points (besides the centre) the current correction uses."""
        if self.options.gradient == "fd":
            idx = [j for j in self._fd_points(create=False) if j is not None and self._complete(j)]
        else:
            idx = [i for i in self._regression_points() if self._complete(i)]
        return [list(self._s["archive"][i]["u"]) for i in idx]

    # ------------------------------------------------------------------ ask
    def ask(self) -> Request:
        """The next piece of work; repeated calls without :meth:`tell` return the same request."""
        s = self._s
        if s["pending"] is not None:
            return Request.from_dict(s["pending"]["request"])
        req = self._next_request()
        if req.kind != "done":
            s["pending"] = {"request": req.to_dict(), "indices": list(self._pending_indices)}
        return req

    def _make_request(self, kind: str, indices: list[int] | None = None,
                      subproblem: Subproblem | None = None) -> Request:
        rid = self._s["next_id"]
        self._s["next_id"] = rid + 1
        indices = indices or []
        self._pending_indices = indices
        us = [self._u(i) for i in indices]
        return Request(kind=kind, id=rid, points=tuple(self.problem.from_unit(u) for u in us),
                       unit_points=tuple(tuple(float(v) for v in u) for u in us), subproblem=subproblem)

    def _done_request(self) -> Request:
        return Request(kind="done", id=self._s["next_id"], status=self._s["status"], message=self._s["message"])

    def _finish(self, status: int, message: str) -> None:
        self._s["status"] = int(status)
        self._s["message"] = message
        logger.info("trust region finished: status %d, %s", status, message)

    def _hf_request(self, indices: list[int]) -> Request:
        o = self.options
        if o.max_hf is not None and self._s["n_hf"] + len(indices) > o.max_hf:
            self._finish(5, f"not converged: HF budget of {o.max_hf} reached (max_hf={o.max_hf}; the next "
                            f"request needs {len(indices)} more HF evaluation(s))")
            return self._done_request()
        return self._make_request("hf", indices)

    def _next_request(self) -> Request:
        s = self._s
        o = self.options
        if s["status"] is not None:
            return self._done_request()
        if s["candidate"] is not None:
            return self._hf_request([s["candidate"]["index"]])
        c = s["center"]
        e = s["archive"][c]
        for fid, label in (("lf", "low"), ("hf", "high")):
            if e[f"{fid}_reason"] is not None:
                if s["iteration"] == 0 and c == 0:
                    self._finish(-1, f"{label}-fidelity evaluation failed at the initial point: {e[f'{fid}_reason']}")
                else:
                    self._finish(7, f"not converged: {label}-fidelity evaluation failed at the centre: "
                                    f"{e[f'{fid}_reason']}")
                return self._done_request()
        if s["iteration"] >= o.max_iter:  # before the next centre's probes: they would not be used
            self._finish(4, f"not converged: iteration limit max_iter={o.max_iter} reached")
            return self._done_request()
        while True:
            need = [c] + [i for i in self._select_probes() if i != c]
            lf_missing = [i for i in need if self._state_of(s["archive"][i], "lf") == "none"]
            if lf_missing:
                return self._make_request("lf", lf_missing)
            hf_missing = [i for i in need if self._state_of(s["archive"][i], "hf") == "none"
                          and self._state_of(s["archive"][i], "lf") == "ok"]
            if hf_missing:
                return self._hf_request(hf_missing)
            if s["status"] is not None:
                return self._done_request()
            # criticality test on the complete model at the centre
            _, e1, g = self._model()
            self._update_curvature(c, e1)
            chi = criticality(self.center_unit, self._values(c, "hf"), g, o.penalty)
            s["criticality"] = {"center": c, "radius": float(s["radius"]), "chi": float(chi)}
            feasible = float(np.max(self._values(c, "hf")[1:], initial=0.0)) <= o.feas_tol
            if chi > o.gtol or not feasible:  # stationary but infeasible: let the steps reduce the violation
                break
            if self._at_floor():
                self._finish(1, f"converged: criticality measure {chi:.3g} <= gtol={o.gtol:g} at the minimum "
                                f"radius {s['radius']:.3g}")
                return self._done_request()
            # criticality step: the model is stationary; check it at the smallest radius
            s["radius"] = o.radius_tol if o.gradient == "fd" else max(o.radius_tol, o.shrink * float(s["radius"]))
        return self._make_request("lf_subproblem", subproblem=self._subproblem())

    def _update_curvature(self, c: int, e1: np.ndarray) -> None:
        """SR1 update of the correction curvature ``B`` with the slopes at the previous and
        the current centre (skipped when the LF model changed in between: ``B`` restarts)."""
        s = self._s
        k, n = e1.shape
        q = s["curvature"]
        if q is None or q["lf_version"] != s["lf_version"]:
            B = np.zeros((k, n, n))
        else:
            B = np.asarray(q["B"], dtype=float).reshape(k, n, n)
            if q["center"] != c:
                d = self._u(c) - self._u(q["center"])
                y = e1 - np.asarray(q["e1"], dtype=float)
                for j in range(k):
                    r = y[j] - B[j] @ d
                    den = float(d @ r)
                    if abs(den) > 1e-8 * float(np.linalg.norm(d)) * float(np.linalg.norm(r)) and abs(den) > 0:
                        upd = B[j] + np.outer(r, r) / den
                        if np.all(np.isfinite(upd)):
                            B[j] = upd
        s["curvature"] = {"center": c, "lf_version": copy.deepcopy(s["lf_version"]),
                          "e1": [[float(v) for v in row] for row in e1],
                          "B": [[[float(v) for v in row] for row in mat] for mat in B]}

    def _subproblem(self) -> Subproblem:
        o = self.options
        uc = self.center_unit
        r = float(self._s["radius"])
        e0, e1 = self._correction()
        q = self._s["curvature"]
        hess = () if o.hessian == "none" or q is None else \
            tuple(tuple(tuple(float(v) for v in row) for row in mat) for mat in q["B"])
        return Subproblem(
            center=tuple(float(v) for v in uc), radius=r,
            lower=tuple(float(v) for v in np.maximum(0.0, uc - r)),
            upper=tuple(float(v) for v in np.minimum(1.0, uc + r)),
            lf_center=tuple(float(v) for v in self._values(self._s["center"], "lf")),
            correction_value=tuple(float(v) for v in e0),
            correction_gradient=tuple(tuple(float(v) for v in row) for row in e1),
            correction_hessian=hess, penalty=o.penalty, fd_step=o.lf_fd_step, fd_scheme=o.lf_fd_scheme, maxiter=o.lf_maxiter,
            ftol=o.lf_ftol, problem=copy.deepcopy(self._s["problem"]))

    # ------------------------------------------------------------------ tell
    def tell(self, reply: Any, request_id: int | None = None) -> bool:
        """Give the reply to the pending request.

        Parameters
        ----------
        reply : list of EvalResult (or metric dicts), or SubproblemResult (or its dict)
            Results in the order of ``request.points`` for ``"lf"``/``"hf"``; the
            subproblem solution for ``"lf_subproblem"``.
        request_id : int, optional
            Id of the request answered. A reply to an already answered (or withdrawn)
            request is a logged no-op (returns ``False``); a reply to an unknown id raises.

        Returns
        -------
        bool
            True when the reply was applied.
        """
        s = self._s
        pend = s["pending"]
        if request_id is not None and (pend is None or request_id != pend["request"]["id"]):
            if request_id < s["next_id"] and (pend is None or request_id < pend["request"]["id"]):
                logger.info("trust region: reply to request %d already applied (or withdrawn); ignored", request_id)
                return False
            raise StateError(f"request_id {request_id} does not match the pending request "
                             f"{None if pend is None else pend['request']['id']}")
        if pend is None:
            raise StateError("tell() without a pending request; call ask() first")
        kind = pend["request"]["kind"]
        if kind in ("lf", "hf"):
            if isinstance(reply, (SubproblemResult,)):
                raise StateError(f"the pending request is {kind!r}; got a SubproblemResult")
            self._tell_evaluations(kind, pend["indices"], reply)
        else:
            if isinstance(reply, Mapping) and "candidate" in reply:
                reply = SubproblemResult.from_dict(reply)
            if not isinstance(reply, SubproblemResult):
                raise StateError(f"the pending request is 'lf_subproblem'; expected a SubproblemResult, "
                                 f"got {type(reply).__name__}")
            self._tell_subproblem(Subproblem.from_dict(pend["request"]["subproblem"]), reply)
        return True

    def _tell_evaluations(self, kind: str, indices: list[int], reply: Any) -> None:
        s = self._s
        fid = "low" if kind == "lf" else "high"
        results = self.problem.check_results(reply, len(indices), fid)
        names = self.problem.metric_names
        for i, r in zip(indices, results):
            e = s["archive"][i]
            reason = r.failure_reason(names)
            if reason is not None:
                e[f"{kind}_reason"] = reason
            elif kind == "lf":
                e["lf"] = _clean_metrics({k: r.metrics[k] for k in names})
            else:
                e["hf"] = _clean_metrics(r.metrics)
        s[f"n_{kind}"] += len(indices)
        s["pending"] = None
        if kind == "hf" and not self.problem.scales_resolved:
            c = s["archive"][s["center"]]
            if c["hf"] is not None:
                self.problem = self.problem.with_scales(_metrics_from_state(c["hf"]))
                s["problem"] = self.problem.to_dict()
        cand = s["candidate"]
        if cand is not None and self._state_of(s["archive"][cand["index"]], "hf") != "none":
            self._finish_step()

    def _record(self, **kw) -> None:
        rec = IterationRecord(iteration=self._s["iteration"], n_lf=self._s["n_lf"], n_hf=self._s["n_hf"], **kw)
        self._s["history"].append(rec.to_dict())
        self._s["iteration"] += 1

    def _tell_subproblem(self, sub: Subproblem, res: SubproblemResult) -> None:
        s = self._s
        o = self.options
        n = self.problem.n_vars
        try:
            cand = np.asarray(res.candidate, dtype=float)
        except (TypeError, ValueError):
            raise StateError(f"subproblem candidate must be numeric; got {res.candidate!r}") from None
        if cand.shape != (n,) or not np.all(np.isfinite(cand)):
            raise StateError(f"subproblem candidate must be {n} finite numbers; got {res.candidate!r}")
        cand = np.clip(cand, sub.lower, sub.upper)
        s["n_lf"] += int(res.n_lf)
        s["pending"] = None
        c = s["center"]
        uc = self._u(c)
        radius = float(s["radius"])
        merit_c = self._merit(self._values(c, "hf"))
        step_norm = float(np.max(np.abs(cand - uc)))
        common = dict(center=[float(v) for v in uc], radius=radius, candidate=[float(v) for v in cand],
                      step_norm=step_norm)
        lf_reason = None
        lf_vals = None
        if step_norm > DUP_TOL:
            if res.metrics is None:
                lf_reason = "subproblem returned no LF metrics for the candidate"
            else:
                r = EvalResult(metrics=dict(res.metrics))
                lf_reason = r.failure_reason(self.problem.metric_names)
                if lf_reason is None:
                    lf_vals = self.problem.scaled(r.metrics)
        predicted = None
        if lf_vals is not None:
            predicted = merit_c - self._merit(sub.corrected(cand, lf_vals))
        tol_f = max(o.ftol * (1.0 + abs(merit_c)), self.noise_bound(cand - uc))
        if step_norm <= o.xtol or predicted is None or predicted <= tol_f:
            self._no_progress(merit_c, step_norm, predicted, lf_reason, common, tol_f)
            return
        j = self._add(cand, "candidate")
        e = s["archive"][j]
        if e["lf"] is None and e["lf_reason"] is None:
            e["lf"] = _clean_metrics({k: float(res.metrics[k]) for k in self.problem.metric_names})
        s["candidate"] = {"index": j, "predicted": float(predicted), "merit_center": merit_c,
                          "step_norm": step_norm, "radius": radius}
        if self._state_of(e, "hf") != "none":  # repeated point: no new HF evaluation
            self._finish_step()

    def noise_bound(self, d: np.ndarray) -> float:
        """Merit change along the step ``d`` (unit box) that the HF noise alone can explain.

        ``sqrt(2) noise sqrt(1 + (|d|_2 / h)^2)``: the standard deviation of the actual
        reduction (a difference of two HF merit values, each with noise ``noise``) combined
        with that of the linear term ``E1 d`` (forward differences of step ``h`` have an
        error of standard deviation ``sqrt(2) noise / h`` per component; ``h = fd_step``, for
        ``"regression"`` the sampling radius). Zero when ``options.noise`` is 0.
        """
        o = self.options
        if o.noise <= 0.0:
            return 0.0
        h = o.fd_step if o.gradient == "fd" else self._sampling_radius()
        ratio = float(np.linalg.norm(np.asarray(d, dtype=float))) / h
        return math.sqrt(2.0) * o.noise * math.sqrt(1.0 + ratio * ratio)

    def _no_progress(self, merit_c: float, step_norm: float, predicted: float | None,
                     lf_reason: str | None, common: dict, tol_f: float = 0.0) -> None:
        """The subproblem found no worthwhile step: shrink the radius, or stop at the floor.

        The corrected model is first-order consistent, so a model that predicts no
        reduction at the minimum radius certifies (approximate) stationarity: converged,
        status 3. A failed LF evaluation at the candidate shrinks the radius too; at the
        floor the run stops without convergence (status 7).
        """
        o = self.options
        s = self._s
        if step_norm <= o.xtol:
            note = f"subproblem step {step_norm:.3g} below xtol={o.xtol:g}"
        elif lf_reason is not None:
            note = f"no usable candidate: {lf_reason}"
        else:
            note = (f"predicted merit reduction {predicted:.3g} below ftol={o.ftol:g}" if o.noise <= 0.0 else
                    f"predicted merit reduction {predicted:.3g} within the noise bound {tol_f:.3g} "
                    f"(noise={o.noise:g})")
        if self._at_floor():
            self._record(merit=merit_c, accepted=False, predicted=predicted, new_radius=s["radius"],
                         note=note + " at the minimum radius", **common)
            if lf_reason is not None and step_norm > o.xtol:
                self._finish(7, f"not converged: {note} at the minimum radius {s['radius']:.3g}")
            else:
                self._finish(3, f"converged: {note} at the minimum radius {s['radius']:.3g}")
            return
        new_r = max(o.shrink * s["radius"], o.radius_tol)
        self._record(merit=merit_c, accepted=False, predicted=predicted, new_radius=new_r,
                     note=note + "; radius shrunk", **common)
        s["radius"] = new_r

    def _finish_step(self) -> None:
        s = self._s
        o = self.options
        cand = s["candidate"]
        j = cand["index"]
        e = s["archive"][j]
        c = s["center"]
        radius = cand["radius"]
        predicted = cand["predicted"]
        merit_c = cand["merit_center"]
        step_norm = cand["step_norm"]
        merit_new = None
        if e["hf_reason"] is not None:
            actual = ratio = None
            accepted = False
            note = f"high-fidelity evaluation failed: {e['hf_reason']}"
        else:
            merit_new = self._merit(self._values(j, "hf"))
            actual = merit_c - merit_new
            ratio = actual / predicted
            accepted = ratio >= o.eta_accept and actual > 0.0
            note = "accepted" if accepted else "rejected"
        new_r = self._update_radius(radius, step_norm, ratio if accepted else None)
        if accepted:
            s["center"] = j
            merit_after = merit_new
        else:
            merit_after = merit_c
        self._record(center=list(s["archive"][c]["u"]), radius=radius, merit=merit_after, accepted=accepted,
                     ratio=ratio, candidate=list(e["u"]), step_norm=step_norm, predicted=predicted,
                     actual=actual, new_radius=new_r, note=note)
        s["radius"] = new_r
        s["candidate"] = None
        if not accepted and self._at_floor(radius):
            why = "HF evaluation failed" if e["hf_reason"] is not None else \
                f"HF merit {'rose' if (actual or 0.0) <= 0 else 'fell too little'} (ratio {ratio:.3g})"
            if e["hf_reason"] is not None:
                self._finish(7, f"not converged: the step at the minimum radius {radius:.3g} failed in HF: "
                                f"{e['hf_reason']}")
            else:
                self._finish(2, f"converged: no HF-improving step at the minimum radius {radius:.3g} ({why})")

    def _update_radius(self, radius: float, step_norm: float, ratio: float | None) -> float:
        """Radius after a step (``ratio=None``: rejected), never below ``radius_tol``.

        Rejected: ``shrink * radius``. Accepted with ``ratio < eta_grow``:
        ``max(shrink * radius, |s|)``. Accepted with ``ratio >= eta_grow``:
        ``max(shrink * radius, grow * |s|)`` capped at ``max_radius``, which grows the
        radius when the step reached the boundary and lets it follow the step length
        otherwise (Powell's rule).
        """
        o = self.options
        if ratio is None:
            r = o.shrink * radius
        elif ratio < o.eta_grow:
            r = max(o.shrink * radius, step_norm)
        else:
            r = min(max(o.shrink * radius, o.grow * step_norm), o.max_radius)
        return max(r, o.radius_tol)

    def stop(self, message: str = "stopped by the caller") -> None:
        """Stop the run (status 6, not converged); :meth:`result` still returns the best point."""
        if self._s["status"] is None:
            self._s["pending"] = None
            self._s["candidate"] = None
            self._finish(6, f"not converged: {message}")

    # ------------------------------------------------------------------ result
    def best_index(self) -> int | None:
        """Archive index of the best feasible HF point (least infeasible if none); ``None`` if no HF data."""
        if not self.problem.scales_resolved:
            return None
        best = None
        best_key = None
        tol = self.options.feas_tol
        for i, e in enumerate(self._s["archive"]):
            if e["hf"] is None:
                continue
            v = self._values(i, "hf")
            if not np.all(np.isfinite(v)):
                continue
            viol = float(np.max(v[1:], initial=0.0))
            key = (0.0, float(v[0])) if viol <= tol else (1.0, float(np.sum(np.maximum(v[1:], 0.0))), float(v[0]))
            if best_key is None or key < best_key:
                best, best_key = i, key
        return best

    def result(self) -> OptimizeResult:
        """:class:`OptimizeResult` with the best feasible HF point evaluated so far.

        ``converged`` is True only for the convergence statuses 1-3; ``success`` is
        converged and feasible; ``at_bounds`` names the variables at a bound.
        """
        s = self._s
        status = s["status"] if s["status"] is not None else 0
        message = s["message"] or "not finished"
        converged = status in STATUS_CONVERGED
        i = self.best_index()
        if i is None:
            problem = self.problem if self.problem.scales_resolved else self.problem.with_scales({})
            nan = {m: float("nan") for m in problem.metric_names}
            return make_result(problem, np.array(s["x0"]), nan, feas_tol=self.options.feas_tol, success=False,
                               status=status, message=message, n_lf=s["n_lf"], n_hf=s["n_hf"],
                               nit=s["iteration"], history=self.history, fidelity="multi", converged=False)
        return make_result(self.problem, self._u(i), _metrics_from_state(s["archive"][i]["hf"]),
                           feas_tol=self.options.feas_tol, success=converged, status=status, message=message,
                           n_lf=s["n_lf"], n_hf=s["n_hf"], nit=s["iteration"], history=self.history,
                           fidelity="multi", converged=converged)


# ----------------------------------------------------------------------------- accounting
def hf_call_breakdown(history: Sequence[IterationRecord | Mapping], n_hf: int) -> dict[str, int]:
    """Where the HF evaluations of a trust-region run went, from its history.

    Parameters
    ----------
    history : list of IterationRecord (or their dicts)
        :attr:`OptimizeResult.history` of a multi-fidelity run.
    n_hf : int
        Total distinct HF evaluations of the run (:attr:`OptimizeResult.n_hf`).

    Returns
    -------
    dict
        ``start`` (the initial point and its slope points), ``slope`` (slope points at the
        later centres), ``accepted`` / ``rejected`` / ``failed`` (HF evaluations of trial
        steps by outcome), ``rejected_at_floor`` (rejected trials at the minimum radius),
        ``criticality_steps`` (times the radius was cut by a criticality step) and
        ``after_criticality`` (trial evaluations made after the first criticality step).
        The counts add up to ``n_hf``.
    """
    recs = [h if isinstance(h, IterationRecord) else IterationRecord.from_dict(h) for h in history]
    out = {"start": 0, "slope": 0, "accepted": 0, "rejected": 0, "failed": 0, "rejected_at_floor": 0,
           "criticality_steps": 0, "after_criticality": 0}
    prev_n = 0
    prev_r = None
    floor = min((h.radius for h in recs if h.radius is not None), default=None)
    crit = False
    for k, h in enumerate(recs):
        delta = h.n_hf - prev_n
        prev_n = h.n_hf
        failed = h.note.startswith("high-fidelity evaluation failed")
        trial = h.actual is not None or failed
        if prev_r is not None and h.radius is not None and h.radius < prev_r * (1 - 1e-12):
            out["criticality_steps"] += 1
            crit = True
        prev_r = h.new_radius
        spent_trial = 1 if trial and delta > 0 else 0  # a repeated point costs no HF evaluation
        out["start" if k == 0 else "slope"] += delta - spent_trial
        if spent_trial:
            key = "failed" if failed else ("accepted" if h.accepted else "rejected")
            out[key] += 1
            if key == "rejected" and floor is not None and h.radius <= floor * (1 + 1e-12):
                out["rejected_at_floor"] += 1
            if crit:
                out["after_criticality"] += 1
    out["start" if not recs else "slope"] += n_hf - prev_n
    return out


# ----------------------------------------------------------------------------- subproblem solver
def _call_low(evaluate_low: Any, points: list[dict]) -> list:
    if hasattr(evaluate_low, "evaluate"):
        return evaluate_low.evaluate(points, "low")
    return evaluate_low(points)


def solve_subproblem(subproblem: Subproblem | Request | Mapping,
                     evaluate_low: Callable[[list[dict]], list[EvalResult]] | Any) -> SubproblemResult:
    """Solve a trust-region subproblem on the corrected LF model, in process.

    Minimizes the surrogate ℓ1 merit over ``[lower, upper]`` in its smooth elastic form

        min  s_f(u) + penalty * sum(t)   s.t.  t >= s_g(u),  t >= 0,  lower <= u <= upper

    with SLSQP from the centre. LF gradients are finite differences evaluated as one batch
    per gradient; LF values are cached within the call so no point is evaluated twice. The
    candidate is the evaluated point inside ``[lower, upper]`` with the lowest surrogate
    merit (the centre when nothing better was found). Deterministic: the same subproblem
    and LF model give the same candidate.

    Parameters
    ----------
    subproblem : Subproblem, Request or dict
        The ``"lf_subproblem"`` request (or its payload).
    evaluate_low : callable or Evaluator
        ``f(points: list[dict]) -> list[EvalResult]`` at low fidelity, or an
        :class:`~dfsm_core.optimize.problem.Evaluator` (called with ``"low"``).

    Returns
    -------
    SubproblemResult
    """
    if isinstance(subproblem, Request):
        if subproblem.subproblem is None:
            raise StateError(f"request of kind {subproblem.kind!r} carries no subproblem")
        subproblem = subproblem.subproblem
    if isinstance(subproblem, Mapping):
        subproblem = Subproblem.from_dict(subproblem)
    sub = subproblem
    prob = Problem.from_dict(sub.problem)
    names = prob.metric_names
    n = prob.n_vars
    m = prob.n_constraints
    c = np.asarray(sub.center)
    lo = np.asarray(sub.lower)
    hi = np.asarray(sub.upper)
    lfc = np.asarray(sub.lf_center)
    h = sub.fd_step

    def corr(u: np.ndarray) -> np.ndarray:
        return sub.correction(u)
    mu = sub.penalty

    def key(u: np.ndarray) -> tuple:
        return tuple(np.round(u, 13).tolist())

    # key -> [u, scaled values or None (failed), raw metrics or None (centre)]
    store: dict[tuple, list] = {key(c): [c.copy(), lfc.copy(), None]}
    n_calls = 0

    def values(us: list[np.ndarray]) -> list[np.ndarray]:
        nonlocal n_calls
        keys = [key(u) for u in us]
        missing: dict[tuple, np.ndarray] = {}
        for k, u in zip(keys, us):
            if k not in store and k not in missing:
                missing[k] = u
        if missing:
            pts = list(missing.values())
            res = prob.check_results(_call_low(evaluate_low, [prob.from_unit(u) for u in pts]), len(pts), "low")
            n_calls += len(pts)
            for (k, u), r in zip(missing.items(), res):
                ok = r.failure_reason(names) is None
                store[k] = [u.copy(), prob.scaled(r.metrics) if ok else None,
                            {q: r.metrics[q] for q in names} if ok else None]
        out = []
        for k in keys:
            v = store[k][1]
            out.append(v if v is not None else lfc + LF_FAIL_PENALTY)
        return out

    def surrogate(u: np.ndarray) -> np.ndarray:
        return values([u])[0] + corr(u)

    jac_cache: dict[tuple, np.ndarray] = {}

    def jacobian(u: np.ndarray) -> np.ndarray:
        k = key(u)
        if k in jac_cache:
            return jac_cache[k]
        ups, dns = [], []
        for i in range(n):
            up = u.copy()
            dn = u.copy()
            if sub.fd_scheme == "central":
                up[i] = min(u[i] + h, 1.0)
                dn[i] = max(u[i] - h, 0.0)
            elif u[i] + h <= 1.0:
                up[i] = u[i] + h
            else:
                dn[i] = u[i] - h
            ups.append(up)
            dns.append(dn)
        vals = values([u] + ups + dns)
        vu, vd = vals[1:1 + n], vals[1 + n:]
        jac = np.empty((1 + m, n))
        for i in range(n):
            jac[:, i] = (vu[i] - vd[i]) / (ups[i][i] - dns[i][i])
        jac = jac + sub.correction_jacobian(u)
        jac_cache[k] = jac
        return jac

    def clip(z: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(z[:n], dtype=float), lo, hi)

    def fun(z):
        return float(surrogate(clip(z))[0] + mu * np.sum(z[n:]))

    def fun_jac(z):
        return np.concatenate([jacobian(clip(z))[0], np.full(m, mu)])

    def con(z):
        return np.asarray(z[n:], dtype=float) - surrogate(clip(z))[1:]

    def con_jac(z):
        return np.hstack([-jacobian(clip(z))[1:], np.eye(m)])

    s_c = lfc + corr(c)
    z0 = np.concatenate([c, np.maximum(s_c[1:], 0.0)])
    bounds = [(float(a), float(b)) for a, b in zip(lo, hi)] + [(0.0, None)] * m
    constraints = [{"type": "ineq", "fun": con, "jac": con_jac}] if m else []
    message = ""
    try:
        res = minimize(fun, z0, jac=fun_jac, bounds=bounds, constraints=constraints, method="SLSQP",
                       options={"maxiter": sub.maxiter, "ftol": sub.ftol})
        message = str(res.message)
        values([clip(res.x)])
    except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:  # solver breakdown
        message = f"SLSQP stopped: {exc}"
    best_u, best_m, best_metrics = c, sub.merit(s_c), None
    for u, v, metrics in store.values():
        if v is None or np.any(u < lo - 1e-12) or np.any(u > hi + 1e-12):
            continue
        mer = sub.merit(v + corr(u))
        if mer < best_m:
            best_u, best_m, best_metrics = u, mer, metrics
    return SubproblemResult(candidate=tuple(float(v) for v in best_u), metrics=best_metrics,
                            n_lf=n_calls, message=message)
