"""OpenSim's SimmSpline: a natural-looking cubic spline with Forsythe-Malcolm-Moler end
conditions, extrapolated linearly with the end slope outside the knots.

Reference: Forsythe, Malcolm & Moler (1977), Computer Methods for Mathematical Computations,
routine SPLINE (end third derivatives matched to those of the cubics through the first and last
four knots); OpenSim ``SimmSpline`` uses the same construction and extrapolates linearly
(data/GAIT2354_SUMMARY.md, "Knee"). Two knots give a straight line; three knots give zero end
third-derivative conditions.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _fmm_coefficients(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(x)
    b = np.zeros(n)
    c = np.zeros(n)
    d = np.zeros(n)
    if n == 2:
        b[:] = (y[1] - y[0]) / (x[1] - x[0])
        return b, c, d
    # Tridiagonal system for the second-derivative-like sigma: b diagonal, d off-diagonal, c rhs.
    d[0] = x[1] - x[0]
    c[1] = (y[1] - y[0]) / d[0]
    for i in range(1, n - 1):
        d[i] = x[i + 1] - x[i]
        b[i] = 2.0 * (d[i - 1] + d[i])
        c[i + 1] = (y[i + 1] - y[i]) / d[i]
        c[i] = c[i + 1] - c[i]
    b[0] = -d[0]
    b[n - 1] = -d[n - 2]
    c[0] = 0.0
    c[n - 1] = 0.0
    if n > 3:
        # End third derivatives from divided differences over the first and last four knots.
        c[0] = c[2] / (x[3] - x[1]) - c[1] / (x[2] - x[0])
        c[n - 1] = c[n - 2] / (x[n - 1] - x[n - 3]) - c[n - 3] / (x[n - 2] - x[n - 4])
        c[0] = c[0] * d[0] ** 2 / (x[3] - x[0])
        c[n - 1] = -c[n - 1] * d[n - 2] ** 2 / (x[n - 1] - x[n - 4])
    for i in range(1, n):
        t = d[i - 1] / b[i - 1]
        b[i] = b[i] - t * d[i - 1]
        c[i] = c[i] - t * c[i - 1]
    c[n - 1] = c[n - 1] / b[n - 1]
    for i in range(n - 2, -1, -1):
        c[i] = (c[i] - d[i] * c[i + 1]) / b[i]
    b[n - 1] = (y[n - 1] - y[n - 2]) / d[n - 2] + d[n - 2] * (c[n - 2] + 2.0 * c[n - 1])
    for i in range(n - 1):
        b[i] = (y[i + 1] - y[i]) / d[i] - d[i] * (c[i + 1] + 2.0 * c[i])
        d[i] = (c[i + 1] - c[i]) / d[i]
        c[i] = 3.0 * c[i]
    c[n - 1] = 3.0 * c[n - 1]
    d[n - 1] = d[n - 2]
    return b, c, d


@dataclass(frozen=True)
class SimmSpline:
    """y(q) through knots (x, y); x strictly increasing, at least 2 knots.

    Inside [x0, xn]: y_i + b_i dx + c_i dx^2 + d_i dx^3 with dx = q - x_i.
    Outside: linear with the end slope (b_0 below, b_n above).
    """

    x: np.ndarray
    y: np.ndarray
    b: np.ndarray
    c: np.ndarray
    d: np.ndarray

    @classmethod
    def from_knots(cls, x, y) -> "SimmSpline":
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if x.ndim != 1 or x.shape != y.shape or len(x) < 2:
            raise ValueError(f"SimmSpline needs matching 1-D knots, at least 2; got {x.shape}, {y.shape}")
        if np.any(np.diff(x) <= 0):
            raise ValueError("SimmSpline knots x must be strictly increasing")
        b, c, d = _fmm_coefficients(x, y)
        return cls(x, y, b, c, d)

    @classmethod
    def from_json(cls, f: dict) -> "SimmSpline":
        """From a gait2354 JSON function record of type SimmSpline."""
        if f.get("type") != "SimmSpline":
            raise ValueError(f"not a SimmSpline record: {f.get('type')!r}")
        return cls.from_knots(f["x"], f["y"])

    def _segment(self, q: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self.x, q, side="right") - 1, 0, len(self.x) - 2)

    def __call__(self, q):
        q = np.asarray(q, dtype=np.float64)
        i = self._segment(q)
        dx = q - self.x[i]
        inside = self.y[i] + dx * (self.b[i] + dx * (self.c[i] + dx * self.d[i]))
        below = self.y[0] + self.b[0] * (q - self.x[0])
        above = self.y[-1] + self.b[-1] * (q - self.x[-1])
        return np.where(q < self.x[0], below, np.where(q > self.x[-1], above, inside))

    def derivative(self, q):
        """dy/dq, same branches as the value."""
        q = np.asarray(q, dtype=np.float64)
        i = self._segment(q)
        dx = q - self.x[i]
        inside = self.b[i] + dx * (2.0 * self.c[i] + 3.0 * dx * self.d[i])
        return np.where(q < self.x[0], self.b[0], np.where(q > self.x[-1], self.b[-1], inside))
