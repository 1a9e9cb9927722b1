"""95 % confidence intervals for closed-loop rates, without SciPy.

- Event rates (collisions, interventions per 100 m): the **exact Poisson** (Garwood)
  interval for a count ``k`` over an exposure of ``d`` hundred metres, found by bisection on
  the Poisson CDF: the lower bound solves P(X >= k; λ) = α/2, the upper P(X <= k; λ) = α/2.
  With k = 0 the lower bound is 0 and the upper is -ln(α/2) ≈ 3.69 events per exposure.
- The share of collision-free episodes: the **Wilson score** interval for a binomial share.

Two drivers *differ* on a figure only when their intervals do not overlap (conservative: it
is stricter than a test at the 5 % level).
"""

from __future__ import annotations

import math
from typing import Any

Z95 = 1.959963984540054
METHODS = {"rate": "exact Poisson (Garwood) 95% interval", "share": "Wilson score 95% interval"}


def poisson_cdf(k: int, lam: float) -> float:
    """P(X <= k) for X ~ Poisson(lam), summed in log space (stable for large k and lam)."""
    if k < 0:
        return 0.0
    if lam <= 0:
        return 1.0
    log_terms = [i * math.log(lam) - lam - math.lgamma(i + 1) for i in range(k + 1)]
    top = max(log_terms)
    return min(1.0, math.exp(top) * sum(math.exp(t - top) for t in log_terms))


def _solve(f: Any, target: float, hi: float) -> float:
    """The lam in [0, hi] where the decreasing ``f(lam)`` crosses ``target`` (bisection)."""
    lo = 0.0
    while f(hi) > target:
        hi *= 2
    for _ in range(200):
        mid = (lo + hi) / 2
        if f(mid) > target:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10 * max(1.0, hi):
            break
    return (lo + hi) / 2


def poisson_interval(k: int, alpha: float = 0.05) -> tuple[float, float]:
    """Exact (Garwood) interval for the mean of a Poisson count ``k``."""
    if k < 0:
        raise ValueError("a count cannot be negative")
    hi0 = k + 10 * math.sqrt(k + 1) + 10
    lower = 0.0 if k == 0 else _solve_increasing(lambda lam: 1.0 - poisson_cdf(k - 1, lam), alpha / 2, hi0)
    upper = _solve(lambda lam: poisson_cdf(k, lam), alpha / 2, hi0)
    return lower, upper


def _solve_increasing(f: Any, target: float, hi: float) -> float:
    """The lam where the increasing ``f(lam)`` crosses ``target``."""
    return _solve(lambda lam: -f(lam), -target, hi)


def rate_per_100m(count: int, distance_m: float, alpha: float = 0.05) -> dict[str, Any]:
    """``count`` events over ``distance_m``: the rate per 100 m with its exact Poisson interval."""
    if distance_m <= 0:
        return {"value": math.nan, "lo": math.nan, "hi": math.nan, "count": count, "method": METHODS["rate"]}
    per = distance_m / 100.0
    lo, hi = poisson_interval(count, alpha)
    return {"value": count / per, "lo": lo / per, "hi": hi / per, "count": count, "method": METHODS["rate"]}


def wilson_interval(successes: int, n: int, z: float = Z95) -> dict[str, Any]:
    """Share ``successes / n`` with its Wilson score interval."""
    if n <= 0:
        return {"value": math.nan, "lo": math.nan, "hi": math.nan, "n": 0, "method": METHODS["share"]}
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return {"value": p, "lo": max(0.0, centre - half), "hi": min(1.0, centre + half), "n": n, "successes": successes,
            "method": METHODS["share"]}


def differ(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """True only when the two intervals do not overlap (NaN intervals never differ)."""
    vals = (a.get("lo"), a.get("hi"), b.get("lo"), b.get("hi"))
    if any(v is None or (isinstance(v, float) and math.isnan(v)) for v in vals):
        return False
    return bool(a["hi"] < b["lo"] or b["hi"] < a["lo"])
