"""Statistics of success counts and training histories: Wilson / Clopper-Pearson intervals, runaway iterations.

``proportion_ci`` gives the two-sided interval of a success probability from ``k`` of ``n``
trials (the tables' "95% CI"); ``success_summary`` the JSON record ``vicjax-eval`` prints;
``runaway_iterations`` / ``runaway_seeds`` flag training iterations whose samples cost many
times the seed's usual iteration.

Example:
  >>> proportion_ci(16, 16)
  (0.8063..., 1.0)
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Mapping, Sequence

import numpy as np

def proportion_ci(successes: int, trials: int, level: float = 0.95, method: str = "wilson") -> tuple[float, float]:
    """Two-sided confidence interval for a success probability from ``successes`` of ``trials``.

    Args:
      successes: number of successes ``k``, ``0 <= k <= n``.
      trials: number of trials ``n >= 1``.
      level: confidence level, e.g. 0.95.
      method: ``"wilson"`` (score interval: centre ``(k + z^2/2)/(n + z^2)``, half-width
        ``z sqrt(k(n-k)/n + z^2/4)/(n + z^2)``) or ``"clopper-pearson"`` (exact: the
        ``alpha/2`` and ``1 - alpha/2`` quantiles of Beta(k, n-k+1) and Beta(k+1, n-k),
        found by bisection on the binomial tail; never below the nominal coverage).

    Returns:
      ``(low, high)`` with ``0 <= low <= k/n <= high <= 1``.

    References:
      Wilson (1927), JASA 22:209. Clopper & Pearson (1934), Biometrika 26:404.
      Brown, Cai & DasGupta (2001), Statistical Science 16:101.
    """
    k, n = int(successes), int(trials)
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= successes <= trials and trials >= 1, got {successes} of {trials}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    alpha = 1 - level
    if method == "wilson":
        z = statistics.NormalDist().inv_cdf(1 - alpha / 2)
        denom = n + z * z
        centre = (k + z * z / 2) / denom
        half = z * math.sqrt(k * (n - k) / n + z * z / 4) / denom
        return max(0.0, centre - half), min(1.0, centre + half)
    if method == "clopper-pearson":
        low = 0.0 if k == 0 else _bisect(lambda p: _binom_sf(k, n, p) - alpha / 2)
        high = 1.0 if k == n else _bisect(lambda p: alpha / 2 - _binom_cdf(k, n, p))
        return low, high
    raise ValueError(f"method must be 'wilson' or 'clopper-pearson', got {method!r}")


def _binom_pmf_log(i: int, n: int, p: float) -> float:
    return math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * math.log(p) + (n - i) * math.log1p(-p)


def _binom_cdf(k: int, n: int, p: float) -> float:
    """P[X <= k] for X ~ Binomial(n, p), 0 < p < 1."""
    return min(1.0, sum(math.exp(_binom_pmf_log(i, n, p)) for i in range(0, k + 1)))


def _binom_sf(k: int, n: int, p: float) -> float:
    """P[X >= k] for X ~ Binomial(n, p), 0 < p < 1."""
    return min(1.0, sum(math.exp(_binom_pmf_log(i, n, p)) for i in range(k, n + 1)))


def _bisect(f: Callable[[float], float], lo: float = 0.0, hi: float = 1.0, iters: int = 100) -> float:
    """Root of an increasing ``f`` on (lo, hi) by bisection (to double precision)."""
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        if f(mid) < 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def success_summary(success, level: float = 0.95, method: str = "wilson") -> dict:
    """``{"success_rate", "successes", "trials", "ci95": [low, high], "ci_method"}`` of a bool array."""
    s = np.asarray(success, dtype=bool).reshape(-1)
    k, n = int(s.sum()), int(s.size)
    low, high = proportion_ci(k, n, level, method)
    return {"success_rate": k / n, "successes": k, "trials": n, "ci95": [low, high], "ci_method": method}


RUNAWAY_FACTOR: float = 10.0
"""``runaway_seeds``' default: an iteration whose mean sample cost exceeds this many times
the seed's median over its earlier iterations is flagged."""


def _earlier_median(c: np.ndarray, t: int, min_history: int) -> float | None:
    """Median of the finite ``c[:t]``, or ``None`` with fewer than ``min_history`` of them."""
    prev = c[:t][np.isfinite(c[:t])]
    return float(np.median(prev)) if prev.size >= min_history else None


def _is_runaway(c: np.ndarray, t: int, factor: float, min_history: int) -> float | None:
    """The earlier median when ``c[t]`` is a runaway (:func:`runaway_iterations`), else ``None``."""
    m = _earlier_median(c, t, min_history) if t >= min_history and np.isfinite(c[t]) else None
    return m if m is not None and m > 0 and c[t] > factor * m else None


def runaway_iterations(cost: Sequence[float], factor: float = RUNAWAY_FACTOR, min_history: int = 2) -> list[int]:
    """0-based iterations of one seed's ``[I]`` mean sample costs that cost more than
    ``factor`` times the median of the earlier ones (at least ``min_history`` of them).

    A runaway iteration (a C-step whose feedback gains grew too far, or a contact impulse
    that kicked the part off) costs tens
    to hundreds of times the seed's usual iteration; the next one usually recovers, but a run
    that ends on one keeps its controllers. Non-finite costs are never flagged (a NaN is the
    train step's own error) and do not enter the medians.
    """
    c = np.asarray(cost, dtype=float).reshape(-1)
    return [t for t in range(c.size) if _is_runaway(c, t, factor, min_history) is not None]


def row_metric(row: Mapping, name: str) -> np.ndarray | None:
    """Metric ``name`` of a metrics row (``vicjax.run.reduce_metrics``) per seed: ``[S]`` from
    ``row["per_seed"]`` in runs of several seeds, else ``[1]`` from the row itself; ``None``
    when the row lacks it."""
    v = (row.get("per_seed") or {}).get(name, row.get(name))
    return None if v is None else np.atleast_1d(np.asarray(v, dtype=float))


def runaway_seeds(rows: Sequence[Mapping], factor: float = RUNAWAY_FACTOR, min_history: int = 2) -> list[dict]:
    """The seeds whose last iteration in ``rows`` is a runaway (:func:`runaway_iterations`).

    Args:
      rows: metrics rows (``reduce_metrics``) in iteration order, each with ``cost_mean``
        (a scalar) or ``per_seed["cost_mean"]`` (``[S]``, runs of several seeds).
      factor, min_history: as :func:`runaway_iterations`.

    Returns:
      one ``{"iteration", "seed" (index in the seed axis, 0 for a single run), "cost",
      "median"}`` per flagged seed; empty when none is, or a row lacks its costs.
    """

    series = [row_metric(r, "cost_mean") for r in rows]
    if len(rows) <= min_history or any(c is None for c in series) or any(c.shape != series[-1].shape for c in series):
        return []
    series = np.stack(series)
    last = len(rows) - 1
    out = []
    for i in range(series.shape[1]):
        m = _is_runaway(series[:, i], last, factor, min_history)
        if m is not None:
            out.append({"iteration": int(rows[-1].get("iteration", last)), "seed": i, "cost": float(series[last, i]),
                        "median": m})
    return out


def best_iteration(success: Sequence[float], cost: Sequence[float]) -> int:
    """0-based index of a seed's best training iteration: the highest sample success rate,
    among those the lowest mean sample cost, the earliest on a tie.

    Args:
      success: ``[I]`` sample success rate per iteration (``I >= 1``).
      cost: ``[I]`` mean sample cost per iteration (NaN counts as worse than any number).
    """
    s = np.asarray(success, float).reshape(-1)
    c = np.asarray(cost, float).reshape(-1)
    if s.shape != c.shape or s.size == 0:
        raise ValueError(f"success and cost need the same non-zero length, got {s.shape} and {c.shape}")
    s = np.where(np.isfinite(s), s, -np.inf)
    c = np.where(np.isfinite(c), c, np.inf)
    return int(np.lexsort((np.arange(s.size), c, -s))[0])


def best_checkpoints(rows: Sequence[Mapping], start: int = 0) -> list[int]:
    """Per seed, the checkpoint whose controllers did best in training (:func:`best_iteration`).

    Iteration ``i`` rolls out the local controllers of checkpoint ``i`` (the state after ``i``
    completed iterations), whose network was trained towards those controllers by the S-step
    of iteration ``i - 1``; so a seed's best iteration is also the number of its checkpoint.

    Args:
      rows: metrics rows (``vicjax.run.reduce_metrics``) in iteration order from 0, each with
        ``success_rate`` and ``cost_mean`` (scalars) or ``per_seed["success_rate"]`` and
        ``per_seed["cost_mean"]`` (``[S]``, runs of several seeds).
      start: the first eligible iteration: 1 for a network, which checkpoint 0 holds untrained.

    Returns:
      ``[S]`` checkpoint numbers (one for a single-seed run); empty when no row from ``start``
      on exists, or a row lacks these metrics.
    """
    if start < 0:
        raise ValueError(f"start must be >= 0, got {start}")

    succ = [row_metric(r, "success_rate") for r in rows]
    cost = [row_metric(r, "cost_mean") for r in rows]
    if not rows or any(v is None for v in succ + cost) or len({v.shape for v in succ + cost}) != 1:
        return []
    if len(rows) <= start:
        return []
    succ, cost = np.stack(succ)[start:], np.stack(cost)[start:]  # [I - start, S]
    return [start + best_iteration(succ[:, s], cost[:, s]) for s in range(succ.shape[1])]


__all__ = ["RUNAWAY_FACTOR", "best_checkpoints", "best_iteration", "proportion_ci", "row_metric", "runaway_iterations",
           "runaway_seeds", "success_summary"]
