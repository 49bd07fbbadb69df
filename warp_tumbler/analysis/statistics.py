"""Means over ensemble members with Student-t confidence intervals, without scipy.

The members of one parameter point differ only in their fill seed, so their results are
independent samples of the same quantity; the interval on their mean is the textbook
mean ± t_{(1+c)/2, n−1} s/√n (s the sample standard deviation, ddof = 1). The t quantile is found
by bisection on the t distribution's CDF, written through the regularized incomplete beta
function, which is evaluated by its continued fraction (modified Lentz).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CONFIDENCE = 0.95
_TINY = 1.0e-300
_CONTINUED_FRACTION_TOLERANCE = 1.0e-15
_CONTINUED_FRACTION_TERMS = 100_000  # a, b ~ 1e5 need ~ sqrt(a) terms; far fewer for the sizes used here


def _beta_continued_fraction(a: float, b: float, x: float) -> float:
    """The continued fraction of I_x(a, b) (Numerical Recipes' betacf), converging for x < (a+1)/(a+b+2)."""
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > _TINY else _TINY)
    h = d
    for m in range(1, _CONTINUED_FRACTION_TERMS + 1):
        m2 = 2 * m
        for numerator in (m * (b - m) * x / ((qam + m2) * (a + m2)),
                          -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > _TINY else _TINY)
            c = 1.0 + numerator / c
            c = c if abs(c) > _TINY else _TINY
            step = d * c
            h *= step
        if abs(step - 1.0) < _CONTINUED_FRACTION_TOLERANCE:
            return h
    raise ArithmeticError(f"incomplete beta continued fraction did not converge (a = {a}, b = {b}, x = {x})")


def regularized_incomplete_beta(a: float, b: float, x: float) -> float:
    """I_x(a, b) for a, b > 0 and 0 ≤ x ≤ 1."""
    if not (a > 0.0 and b > 0.0):
        raise ValueError(f"incomplete beta: a = {a}, b = {b}: both must be > 0")
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"incomplete beta: x = {x}: must be in [0, 1]")
    if x == 0.0 or x == 1.0:
        return x
    log_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_continued_fraction(a, b, x) / a
    return 1.0 - math.exp(log_front) * _beta_continued_fraction(b, a, 1.0 - x) / b


def student_t_cdf(t: float, degrees_of_freedom: float) -> float:
    """P(T ≤ t) for Student's t with ν = degrees_of_freedom > 0."""
    nu = float(degrees_of_freedom)
    if not nu > 0.0:
        raise ValueError(f"Student t: degrees of freedom {degrees_of_freedom}: must be > 0")
    tail = 0.5 * regularized_incomplete_beta(0.5 * nu, 0.5, nu / (nu + t * t))
    return 1.0 - tail if t >= 0.0 else tail


def student_t_quantile(probability: float, degrees_of_freedom: float) -> float:
    """The t with P(T ≤ t) = probability (0 < probability < 1), by bisection to ~1e-12 relative."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"Student t quantile: probability {probability}: must be in (0, 1)")
    if probability < 0.5:
        return -student_t_quantile(1.0 - probability, degrees_of_freedom)
    if probability == 0.5:
        return 0.0
    low, high = 0.0, 1.0
    while student_t_cdf(high, degrees_of_freedom) < probability:
        low, high = high, 2.0 * high
    for _ in range(200):
        middle = 0.5 * (low + high)
        if student_t_cdf(middle, degrees_of_freedom) < probability:
            low = middle
        else:
            high = middle
        if high - low <= 1e-13 * high:
            break
    return 0.5 * (low + high)


@dataclass(frozen=True, kw_only=True)
class MeanInterval:
    """The mean of n values with its confidence interval mean ± half_width (NaN below two values)."""

    count: int
    mean: float
    """NaN when count = 0."""
    std: float
    """Sample standard deviation (ddof = 1); NaN below two values."""
    half_width: float
    """t_{(1+c)/2, n−1} std / √n; NaN below two values: one member gives no interval."""
    confidence: float

    @classmethod
    def of(cls, values, confidence: float = CONFIDENCE) -> "MeanInterval":
        """Of the finite entries of `values` (a member without, say, an avalanche gives NaN and is left out)."""
        values = np.asarray(values, dtype=np.float64).ravel()
        values = values[np.isfinite(values)]
        n = int(values.size)
        mean = float(values.mean()) if n else math.nan
        if n < 2:
            return cls(count=n, mean=mean, std=math.nan, half_width=math.nan, confidence=confidence)
        std = float(values.std(ddof=1))
        t = student_t_quantile(0.5 * (1.0 + confidence), n - 1)
        return cls(count=n, mean=mean, std=std, half_width=t * std / math.sqrt(n), confidence=confidence)
