"""Are the 90 terminal (periodicity) constraints of a half cycle met? In the tolerances' units.

Tolerances (issue 8, "Converged and met"): 0.5 deg on the 18 joint/pelvis angles, 0.05 rad/s on
their rates, 0.01 on the 54 activations. The gait problem's residuals are in rad, rad/s and 1
(model/problem.py); here they are converted to deg, rad/s and 1 and divided by the tolerance,
so ``ratio`` > 1 means "not met".

The check of a recorded half cycle (where its residuals come from, file output) is
model/io/terminal_check.py.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Tolerances of issue 8, by constraint kind: (unit, tolerance in that unit, factor from the
#: problem's unit to it).
TOLERANCES = {"q": ("deg", 0.5, 180.0 / math.pi), "qd": ("rad/s", 0.05, 1.0), "a": ("1", 0.01, 1.0)}


def problem_tolerances(names, velocity_constraint_scale: float = 1.0) -> np.ndarray:
    """The tolerances above in the units of the gait problem's residuals (rad, rad/s divided
    by velocity_constraint_scale, 1), one per constraint named ``names`` ("q[..]", "qd[..]",
    "a[..]"): the ProblemSpec.eq_tol the optimizer judges convergence with, from the same
    TOLERANCES this module checks exports and reports with."""
    out = []
    for name in names:
        kind = name.split("[", 1)[0]
        if kind not in TOLERANCES:
            raise ValueError(f"terminal tolerances: unknown constraint kind in {name!r}")
        _, tol, f = TOLERANCES[kind]
        t = tol / f
        if kind == "qd":  # the problem's rate residuals are divided by the scale
            t = t / velocity_constraint_scale
        out.append(t)
    return np.array(out, dtype=np.float64)


def deadzone(u: np.ndarray, delta: float) -> np.ndarray:
    """Smooth dead zone s(u) = u - delta tanh(u / delta) (any shape; same units as u).

    For a feasibility stage whose residuals u are constraints in units of their tolerances:
    |u| well below delta costs almost nothing (s ~ u^3 / (3 delta^2)), |u| well above it is
    shifted by delta (s ~ u - delta sign u), so a least-squares fit stops pulling constraints
    that are already inside their band and can trade them for the ones outside. C-infinity and
    strictly increasing (s' = tanh^2(u / delta) > 0 for u != 0), so it has an inverse."""
    u = np.asarray(u, dtype=np.float64)
    return u - delta * np.tanh(u / delta)


def deadzone_inverse(s: np.ndarray, delta: float) -> np.ndarray:
    """u with deadzone(u, delta) = s, by bisection (s' vanishes at 0, so Newton is unsafe
    there): |u| <= |s| + delta brackets it; 80 halvings reach the float64 spacing."""
    s = np.asarray(s, dtype=np.float64)
    lo = -(np.abs(s) + delta)
    hi = np.abs(s) + delta
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        below = deadzone(mid, delta) < s
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class TerminalRow:
    name: str  # e.g. "q[knee_angle_r]"
    value: float  # residual in ``unit``
    unit: str
    tol: float
    ratio: float  # |value| / tol


@dataclass(frozen=True)
class TerminalCheck:
    """rows sorted by ratio, largest first; met = every ratio <= 1; source: how it was found."""

    rows: tuple[TerminalRow, ...]
    source: str

    @property
    def met(self) -> bool:
        return all(r.ratio <= 1.0 for r in self.rows)

    def violated(self) -> tuple[TerminalRow, ...]:
        return tuple(r for r in self.rows if r.ratio > 1.0)

    def worst_by_kind(self) -> dict[str, TerminalRow]:
        out: dict[str, TerminalRow] = {}
        for r in self.rows:
            k = r.name.split("[", 1)[0]
            if k not in out:
                out[k] = r
        return out

    def summary(self, top: int = 5) -> str:
        """One paragraph for people: met or not, how many, the largest violations."""
        if self.met:
            w = self.worst_by_kind()
            return ("terminal constraints met (" + ", ".join(
                f"largest {k}: {abs(r.value):.3g} {r.unit} <= {r.tol:g}" for k, r in w.items())
                    + f"; {self.source})")
        bad = self.violated()
        worst = ", ".join(f"{r.name} {r.value:+.3g} {r.unit} ({r.ratio:.3g} x tol {r.tol:g})"
                          for r in bad[:top])
        kinds = ", ".join(f"{k} {abs(r.value):.3g} {r.unit}" for k, r in self.worst_by_kind().items())
        return (f"NOT PERIODIC: {len(bad)} of {len(self.rows)} terminal constraints are not met "
                f"(tolerances 0.5 deg, 0.05 rad/s, 0.01; {self.source}). Largest: {worst}. "
                f"Largest per kind: {kinds}. The half cycle does not join its mirror: a full "
                f"cycle built from it jumps at the mid point.")

    def to_json(self) -> dict:
        return {"met": self.met, "source": self.source, "violated": len(self.violated()),
                "rows": [{"name": r.name, "value": r.value, "unit": r.unit, "tol": r.tol,
                          "ratio": r.ratio} for r in self.rows]}


def check(names, eq, source: str = "residuals of the problem's evaluation") -> TerminalCheck:
    """TerminalCheck of residuals ``eq`` (problem units: rad, rad/s, 1) named ``names``
    (model.symmetry.constraint_names() form: "q[..]", "qd[..]", "a[..]"); ``source`` says
    where they come from."""
    eq = np.asarray(eq, dtype=np.float64).reshape(-1)
    if len(names) != eq.size:
        raise ValueError(f"terminal check: {len(names)} names but {eq.size} residuals")
    rows = []
    for name, v in zip(names, eq.tolist()):
        kind = name.split("[", 1)[0]
        if kind not in TOLERANCES:
            raise ValueError(f"terminal check: unknown constraint kind in {name!r}")
        unit, tol, f = TOLERANCES[kind]
        rows.append(TerminalRow(name, v * f, unit, tol, abs(v * f) / tol))
    rows.sort(key=lambda r: (-r.ratio, r.name))
    return TerminalCheck(tuple(rows), source)
