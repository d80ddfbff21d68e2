"""Closed-loop controllers of a batch: several design points' controllers stepped as one.

The evaluator (:mod:`dfsm_core.optimize.evaluators`) simulates every case of every point of a
batch in one lock-step simulation; these are the controllers of such a batch. A stack of
separate controllers (:class:`_StackedController`), or one vectorized
:class:`~dfsm_core.control.fast.FastRosco` whose tuned parameters vary per member
(:func:`_member_fast_rosco`), checked against the stack once per evaluator
(:func:`_check_member_fast_rosco`).
"""
from __future__ import annotations

import contextlib
import os
import sys
from typing import Any, Sequence

import numpy as np

from ..control import rosco as _rosco
from ..control.base import Commands, Measurements
from ..control.discon import DisconFile
from .scoring import EvaluatorError

#: The DISCON parameters a controller design point sets (the ones a member FastRosco varies).
_TUNED = ("PC_GS_KP", "PC_GS_KI", "Fl_Kp", "F_FlCornerFreq")


class _StackedController:
    """Several batched controllers driven as one batch (members concatenated in order)."""

    def __init__(self, members: Sequence[Any]) -> None:
        self.members = list(members)
        self.n = int(sum(m.n for m in self.members))
        self.dt = float(self.members[0].dt)
        edges = np.cumsum([0] + [m.n for m in self.members])
        self._slices = [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]

    def _split(self, meas: Measurements) -> list[Measurements]:
        out = []
        for s in self._slices:
            out.append(Measurements(time=meas.time[s], gen_speed=meas.gen_speed[s], rot_speed=meas.rot_speed[s],
                                    gen_torque=meas.gen_torque[s], pitch=meas.pitch[s], wind=meas.wind[s],
                                    nac_rot_acc=meas.nac_rot_acc[s], tt_acc=meas.tt_acc[s],
                                    gen_power=meas.gen_power[s]))
        return out

    @staticmethod
    def _join(cmds: list[Commands]) -> Commands:
        return Commands(gen_torque=np.concatenate([c.gen_torque for c in cmds]),
                        pitch=np.concatenate([c.pitch for c in cmds]))

    def reset(self, meas: Measurements) -> Commands:
        return self._join([m.reset(x) for m, x in zip(self.members, self._split(meas))])

    def step(self, meas: Measurements) -> Commands:
        return self._join([m.step(x) for m, x in zip(self.members, self._split(meas))])

    def close(self) -> None:
        for m in self.members:
            with contextlib.suppress(Exception):
                m.close()


class _ScheduledPI:
    """Pitch PI with per-member gain tables, fed the (clipped) scheduling pitch as ``kp``."""

    def __init__(self, inner: Any, angles: np.ndarray, kp: np.ndarray, ki: np.ndarray) -> None:
        self.inner = inner
        self.angles = angles
        self.kp = kp  # (n, n_gs)
        self.ki = ki
        self._rows = np.arange(kp.shape[0])

    def gains(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = self.angles
        if a.size == 1:
            return self.kp[:, 0].copy(), self.ki[:, 0].copy()
        xc = np.clip(x, a[0], a[-1])
        j = np.clip(np.searchsorted(a, xc, side="right") - 1, 0, a.size - 2)
        w = (xc - a[j]) / (a[j + 1] - a[j])
        r = self._rows
        kp = self.kp[r, j] + w * (self.kp[r, j + 1] - self.kp[r, j])
        ki = self.ki[r, j] + w * (self.ki[r, j + 1] - self.ki[r, j])
        return kp, ki

    def step(self, err, kp, ki, lo, hi, i0, first):
        kp_m, ki_m = self.gains(np.asarray(kp, dtype=float))
        return self.inner.step(err, kp_m, ki_m, lo, hi, i0, first)

    def __getattr__(self, name):  # e.g. the integrator state ``i``
        return getattr(self.inner, name)


def _member_fast_rosco_class():
    from ..control.fast import FastRosco  # optional: Numba (the evaluator falls back to ROSCO)

    class _MemberFastRosco(FastRosco):
        """FastRosco whose tuned parameters (gain schedule, Fl_Kp, Fl filter) vary per member."""

        _member = None

        def set_members(self, angles, kp, ki, fl_kp, fl_w, fl_z) -> None:
            c = self.params
            if c.Fl_Mode > 0 and np.size(c.Fl_U) > 1:
                raise EvaluatorError("per-member FastRosco needs a single Fl_Kp gain (Fl_n = 1)")
            self._member = dict(angles=np.asarray(angles, float), kp=np.asarray(kp, float),
                                ki=np.asarray(ki, float), fl_w=np.asarray(fl_w, float), fl_z=np.asarray(fl_z, float))
            c.PC_GS_angles = self._member["angles"].copy()
            c.PC_GS_KP = self._member["angles"].copy()  # identity table: interp returns the clipped pitch
            c.PC_GS_KI = self._member["angles"].copy()
            c.Fl_Kp = np.asarray(fl_kp, float)[None, :]
            self._build()

        def _build(self) -> None:
            super()._build()
            m = self._member
            if m is None:
                return
            if self.params.Fl_Mode > 0:
                self._f_fl_lp = type(self._f_fl_lp)(self.dt, m["fl_w"], m["fl_z"], self.n)
            self._pi_pc = _ScheduledPI(self._pi_pc, m["angles"], m["kp"], m["ki"])

        def gain_schedule(self, pitch):
            if self._member is None:
                return super().gain_schedule(pitch)
            return self._pi_pc.gains(np.broadcast_to(np.asarray(pitch, float), (self.n,)))

    return _MemberFastRosco


def _fast_rosco(discon, dt, n, rotor):
    from ..control.fast import FastRosco  # optional: Numba

    return FastRosco(discon, dt, n, rotor=rotor)


def _member_fast_rosco(discons: Sequence[DisconFile], dt: float, n_per: int, rotor) -> Any | None:
    """One FastRosco for ``len(discons) * n_per`` members, or ``None`` when not applicable."""
    base = discons[0]
    for d in discons[1:]:
        diff = set(base.differing_parameters(d))
        if not diff <= set(_TUNED):
            return None
    angles = np.atleast_1d(np.asarray(base["PC_GS_angles"], float))
    rep = lambda vals: np.repeat(np.asarray(vals, float), n_per, axis=0)  # noqa: E731
    kp = rep([np.atleast_1d(np.asarray(d["PC_GS_KP"], float)) for d in discons])
    ki = rep([np.atleast_1d(np.asarray(d["PC_GS_KI"], float)) for d in discons])
    fl_kp = rep([float(np.atleast_1d(d["Fl_Kp"])[0]) for d in discons])
    fl = [np.atleast_1d(np.asarray(d["F_FlCornerFreq"], float)) for d in discons]
    fl_w = rep([f[0] for f in fl])
    fl_z = rep([f[-1] for f in fl])
    cls = _member_fast_rosco_class()
    ctrl = cls(base, dt, n_per * len(discons), rotor=rotor)
    ctrl.set_members(angles, kp, ki, fl_kp, fl_w, fl_z)
    return ctrl


def _check_member_fast_rosco(discons: Sequence[DisconFile], dt: float, rotor) -> str | None:
    """Compare the per-member FastRosco with separate ones on a synthetic run; ``None`` if equal."""
    try:
        n_per = 2
        joint = _member_fast_rosco(discons, dt, n_per, rotor)
        if joint is None:
            return "the tuned files differ in more than the tuned parameters"
        sep = _StackedController([_fast_rosco(d, dt, n_per, rotor) for d in discons])
        n = joint.n
        rng = np.random.default_rng(0)
        rated = 0.7916813478
        base_w = np.tile(np.array([12.0, 16.0]), len(discons))
        gs = np.full(n, rated)
        pit = np.full(n, 0.1)
        worst = 0.0
        for k in range(400):
            t = k * dt
            meas = Measurements(time=np.full(n, t), gen_speed=gs, rot_speed=gs, gen_torque=np.full(n, 1.9e7),
                                pitch=pit, wind=base_w + np.sin(0.3 * t), nac_rot_acc=0.02 * np.sin(0.2 * t + np.arange(n)),
                                tt_acc=np.zeros(n), gen_power=np.full(n, 15e6))
            a = joint.reset(meas) if k == 0 else joint.step(meas)
            b = sep.reset(meas) if k == 0 else sep.step(meas)
            worst = max(worst, float(np.max(np.abs(a.pitch - b.pitch))),
                        float(np.max(np.abs(a.gen_torque - b.gen_torque)) / 2e7))
            # crude closed loop so that the pitch loop and the schedule are exercised
            pit = b.pitch
            gs = rated * (1.0 + 0.08 * np.sin(0.5 * t) + 0.02 * rng.standard_normal(n) * 0.1) + 0.3 * (0.1 - pit)
        if worst > 1e-9:
            return f"per-member FastRosco differs from separate controllers by {worst:.3g}"
        return None
    except Exception as exc:  # noqa: BLE001 - any failure means: do not use it
        return f"per-member FastRosco unavailable ({type(exc).__name__}: {exc})"


@contextlib.contextmanager
def _quiet_stdout(enabled: bool):
    """Send file descriptor 1 to /dev/null (ROSCO prints a banner at every initialisation)."""
    if not enabled:
        yield
        return
    try:
        sys.stdout.flush()
    except Exception:  # noqa: BLE001
        pass
    try:
        saved = os.dup(1)
    except OSError:
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        try:
            _rosco._flush_fortran_units()
        except Exception:  # noqa: BLE001 - flushing is best effort
            pass
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
