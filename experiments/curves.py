"""Learning curves over seeds: median and interquartile band, and steps to a threshold.

Generic (no robot): a curve is a list of ``(env_steps, value)`` points in step order, one per
evaluation (an RL evaluation, an iLQG-LD episode). Used by ``brachiation compare``.

* :func:`band` puts the seeds' curves on the union of their steps, each curve holding its last
  value until its next point (a policy is what its last evaluation measured), and takes the
  median and the 25th/75th percentiles over the seeds that have a value there.
* :func:`steps_to` is the first step at which a curve is at or below a threshold, or stays
  there for ``consecutive`` evaluations (then the step of the last of them: the step at which
  the stability is known).
* :func:`censored_median` is the median over seeds with a seed that never got there counted as
  +∞, ``None`` when that median is +∞ (reported as "> budget").
* :func:`thirds` and :func:`trend` are the budget check: the median value over the evaluations
  in each third of the budget, and whether the last third is flat against the middle one
  (within a factor :data:`FLAT_FACTOR`), still falling, or rising again.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Band", "band", "steps_to", "censored_median", "thirds", "trend", "FLAT_FACTOR"]

Curve = Sequence[tuple[float, float]]

#: The last third of a budget is flat if its median is within this factor of the middle
#: third's (either way): a learning curve that still falls by more than 20 % over a third of
#: its budget was stopped too early; one that rises by more got worse.
FLAT_FACTOR = 1.25


@dataclass(frozen=True)
class Band:
    """Median and interquartile range of one metric over seeds, on a grid of steps.

    Attributes:
        steps: The grid (every step at which some seed was evaluated), ascending.
        median, q25, q75: Over the seeds with a value at each step.
        n: Seeds with a value at each step.
    """

    steps: np.ndarray
    median: np.ndarray
    q25: np.ndarray
    q75: np.ndarray
    n: np.ndarray


def _held(curve: Curve, grid: np.ndarray) -> np.ndarray:
    """The curve's value at each grid step: its last point at or before it (NaN before its first)."""
    steps = np.array([p[0] for p in curve], dtype=float)
    values = np.array([p[1] for p in curve], dtype=float)
    idx = np.searchsorted(steps, grid, side="right") - 1
    out = np.where(idx >= 0, values[np.clip(idx, 0, None)], np.nan)
    return out


def band(curves: Sequence[Curve]) -> Band:
    """Median and IQR over ``curves`` (one per seed) on the union of their steps.

    Raises:
        ValueError: for no curve, an empty one, or steps that are not ascending.
    """
    if not curves or any(len(c) == 0 for c in curves):
        raise ValueError("band needs at least one curve, each with at least one point")
    for c in curves:
        s = [p[0] for p in c]
        if any(b < a for a, b in zip(s, s[1:], strict=False)):
            raise ValueError(f"curve steps must be ascending, got {s}")
    grid = np.unique(np.concatenate([[p[0] for p in c] for c in curves]).astype(float))
    held = np.vstack([_held(c, grid) for c in curves])
    n = np.sum(~np.isnan(held), axis=0)
    with np.errstate(all="ignore"):
        q25, med, q75 = np.nanpercentile(held, [25, 50, 75], axis=0)
    return Band(grid, med, q25, q75, n)


def steps_to(curve: Curve, threshold: float, consecutive: int = 1) -> float | None:
    """The first step at which ``consecutive`` evaluations in a row are ``<= threshold``.

    Returns the step of the last of those evaluations, ``None`` if the curve never gets there.
    """
    if consecutive < 1:
        raise ValueError(f"consecutive must be >= 1, got {consecutive!r}")
    run = 0
    for step, value in curve:
        run = run + 1 if (value is not None and math.isfinite(value) and value <= threshold) else 0
        if run >= consecutive:
            return float(step)
    return None


def censored_median(values: Sequence[float | int | None]) -> float | None:
    """Median over seeds where ``None`` (never within the budget) counts as +∞.

    ``None`` if that median is +∞ (half or more of the seeds never got there), or no value.
    """
    if not values:
        return None
    v = sorted(math.inf if x is None else float(x) for x in values)
    n = len(v)
    m = v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])
    return None if math.isinf(m) else m


def thirds(
    curve: Sequence[tuple[float, float | None]], budget: float
) -> tuple[float | None, float | None, float | None]:
    """The median value over the evaluations in each third of ``budget`` env steps.

    The thirds are (0, B/3], (B/3, 2B/3] and (2B/3, ∞): the evaluation before any training
    (step 0) is in none, one past the budget (a learner that rounds up to whole rollouts) in
    the last. ``None`` for a third without an evaluation (a run that ended early).

    Raises:
        ValueError: for a budget that is not a positive finite number.
    """
    if not (math.isfinite(budget) and budget > 0):
        raise ValueError(f"budget must be a positive number of env steps, got {budget!r}")
    bins: list[list[float]] = [[], [], []]
    for step, value in curve:
        if step > 0 and value is not None and math.isfinite(value):
            bins[min(2, math.ceil(3.0 * step / budget) - 1)].append(float(value))
    m0, m1, m2 = (float(np.median(b)) if b else None for b in bins)
    return m0, m1, m2


def trend(medians: Sequence[float | None]) -> str | None:
    """``"flat"``, ``"falling"`` or ``"rising"``: the last third's median against the middle's.

    Flat within a factor :data:`FLAT_FACTOR` either way; ``None`` if either third has no
    evaluation (or the middle's median is 0 while the last's is not).
    """
    if len(medians) != 3:
        raise ValueError(f"trend needs the three thirds' medians, got {list(medians)!r}")
    mid, last = medians[1], medians[2]
    if mid is None or last is None:
        return None
    if mid == last:
        return "flat"
    if mid == 0.0:
        return None
    r = last / mid
    return "falling" if r < 1.0 / FLAT_FACTOR else "rising" if r > FLAT_FACTOR else "flat"
