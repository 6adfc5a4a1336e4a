"""SO(3) exponential and the discretisation of the error dynamics.

The error dynamics δẋ = F δx + G n with white gyro/accel noise and random-walk biases (densities as in
`ImuConfig`; the filter models the bias as a random walk — the Gauss–Markov correlation times of the
sensor, 300–1000 s, are longer than a mission) is discretised as
    Φ = I + F dt + (F dt)²/2,
    Q_d = Q_c dt + (F Q_c + Q_c Fᵀ) dt²/2 + (F Q_c Fᵀ + (F² Q_c + Q_c F²ᵀ)/2) dt³/3
(the integral ∫ Φ(s) Q_c Φ(s)ᵀ ds to third order in dt, with Φ(s) ≈ I + F s + F² s²/2; G Q_c Gᵀ is
diagonal because R Rᵀ = I): `discretise_series`. The test suite checks it against the exact Van Loan matrix
exponential, `discretise_van_loan` (`discretisation = "van_loan"`, the slow reference).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

F64 = NDArray[np.float64]


def exp_so3(x: float, y: float, z: float) -> F64:
    """Rodrigues' formula for Exp([x, y, z]). Hand-written: scipy's Rotation.from_rotvec(...).as_matrix()
    took ~26 µs a call here against ~4 µs for this; the test suite checks it against scipy."""
    return np.array(exp_so3_entries(x, y, z)).reshape(3, 3)


def exp_so3_entries(x: float, y: float, z: float) -> tuple[float, ...]:
    """Exp([x, y, z]) as nine Python floats, row-major (the propagation works on floats: see `Eskf._step`)."""
    th2 = x * x + y * y + z * z
    if th2 < 1e-12:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    return (
        1.0 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z,
        a * z + b * x * y, 1.0 - b * (x * x + z * z), -a * x + b * y * z,
        -a * y + b * x * z, a * x + b * y * z, 1.0 - b * (x * x + y * y),
    )  # fmt: skip


def skew(x: float, y: float, z: float) -> F64:
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def discretise_series(f: F64, q: F64, dt: float) -> tuple[F64, F64]:
    """(Φ, Q_d) for δẋ = F δx + w, E[w wᵀ] = diag(q) δ(t): Φ to O(dt²), Q_d to O(dt³) (module docstring)."""
    n = len(q)
    eye = _EYE.get(n)
    if eye is None:
        eye = _EYE[n] = np.eye(n)
    a = f * dt
    a2 = np.dot(a, a)  # F² dt²
    phi = a2 * 0.5
    phi += a
    phi += eye
    # Q_d = Q_c dt + C + Cᵀ with C = F Q_c dt²/2 + F² Q_c dt³/6 + F Q_c Fᵀ dt³/6: the series above, written
    # with as few numpy calls as possible (their overhead, not the flops, is the cost at 15×15).
    fq = f * q  # F · diag(q)
    c = fq * (0.5 * dt * dt)
    c += (a2 * q) * (dt / 6.0)
    c += np.dot(fq, a.T) * (dt * dt / 6.0)
    qd = c + c.T
    qd.flat[:: n + 1] += q * dt
    return phi, qd


_EYE: dict[int, F64] = {}


def discretise_van_loan(f: F64, q: F64, dt: float) -> tuple[F64, F64]:
    """Exact (Φ, Q_d) for constant F over dt by Van Loan's matrix exponential (reference, slow)."""
    n = len(q)
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -f
    m[:n, n:] = np.diag(q)
    m[n:, n:] = f.T
    e = expm(m * dt)
    phi = e[n:, n:].T
    qd = phi @ e[:n, n:]
    return phi, 0.5 * (qd + qd.T)
