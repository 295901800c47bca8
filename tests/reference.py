"""Independent references for log N, used by the tests and benchmarks/normalizer.py.

* :func:`log_normalizer_series`: the power series of ``N(z) / (2 pi^2) =
  E_uniform[exp(sum_i z_i x_i^2)]`` using the uniform moments
  ``E[x1^{2i} x2^{2j} x3^{2k}] = (1/2)_i (1/2)_j (1/2)_k / (2)_{i+j+k}``.
  Different mathematics from the library's integral; exact for small ``|z|``.
* :func:`log_normalizer_mpmath`: docs/design.md's 1-D integral in 30-digit
  arithmetic with mpmath's own adaptive quadrature, split at the boundary
  layers. Different numerics from the library's quadrature.
* :func:`log_normalizer_tplquad`: scipy's ``tplquad`` over hyperspherical
  coordinates of S^3, the original paper's reference method (slow; moderate z).
"""

from __future__ import annotations

import math

import mpmath as mp


def log_normalizer_series(z: tuple[float, float, float], terms: int = 60) -> float:
    """log N from the triple power series (accurate for ``|z_i| <~ 5``)."""
    mp.mp.dps = 40
    z1, z2, z3 = (mp.mpf(v) for v in z)
    half = mp.mpf(1) / 2
    total = mp.mpf(0)
    for i in range(terms):
        ti = mp.rf(half, i) * z1**i / mp.factorial(i)
        for j in range(terms - i):
            tj = ti * mp.rf(half, j) * z2**j / mp.factorial(j)
            for k in range(terms - i - j):
                tk = tj * mp.rf(half, k) * z3**k / mp.factorial(k)
                total += tk / mp.rf(2, i + j + k)
    return float(mp.log(2 * mp.pi**2 * total))


def log_normalizer_mpmath(z: tuple[float, float, float]) -> float:
    """log N from the 1-D identity with mpmath at 30 digits (any ``z <= 0``)."""
    mp.mp.dps = 30
    z1, z2, z3 = sorted(mp.mpf(v) for v in z)
    p, d, g = -z2, z2 - z1, -z3 / 2

    def integrand(t):
        a, c = d * t / 2, g * (1 - t)
        return mp.exp(-p * t) * mp.besseli(0, a) * mp.exp(-a) * mp.besseli(0, c) * mp.exp(-c)

    points = {mp.mpf(0), mp.mpf(1)}
    for scale in (abs(z1), abs(z2), abs(z3)):
        if scale > 0:
            for k in (0.1, 1, 10, 100):
                t = k / scale
                if 0 < t < 1:
                    points.update({t, 1 - t})
    return float(mp.log(2 * mp.pi**2 * mp.quad(integrand, sorted(points))))


def log_normalizer_tplquad(z: tuple[float, float, float]) -> float:
    """log N by scipy ``tplquad`` over S^3 (x1 = cos a, x2 = sin a cos b, ...)."""
    from scipy.integrate import tplquad

    z1, z2, z3 = z

    def integrand(c, b, a):
        sa, sb = math.sin(a), math.sin(b)
        x1 = math.cos(a)
        x2 = sa * math.cos(b)
        x3 = sa * sb * math.cos(c)
        return math.exp(z1 * x1 * x1 + z2 * x2 * x2 + z3 * x3 * x3) * sa * sa * sb

    value, _ = tplquad(integrand, 0, math.pi, 0, math.pi, 0, 2 * math.pi, epsabs=0, epsrel=1e-11)
    return math.log(value)
