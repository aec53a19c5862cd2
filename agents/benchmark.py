"""Robustness scores as the double_pendulum benchmark computes them; knows no robot.

A benchmark run is a list of records, one per scored episode, each with its ``controller``,
``criterion``, ``level`` (the swept value or noise level) and ``success``. Per controller and
criterion:

* a *plain* criterion (model parameters, delay, servo response, perturbations, drift) scores
  the fraction of its episodes that succeed;
* a *repeated* criterion (sensor and command noise: several seeded repetitions per level)
  scores the fraction of its levels at which more than half of the repetitions succeed
  (strictly more: 5 of 10 does not pass);
* the overall score is the mean of the controller's criterion scores.

Every score comes with the number of episodes behind it.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

__all__ = ["CriterionScore", "criterion_score", "score_records", "failing_levels"]


@dataclass(frozen=True)
class CriterionScore:
    """A criterion's score, its episodes and (repeated criteria) its levels."""

    score: float
    runs: int
    levels: int


def _key(level: Any) -> Any:
    return tuple(level) if isinstance(level, list) else level


def criterion_score(successes: Sequence[tuple[Any, bool]], repeated: bool) -> CriterionScore:
    """Score of ``(level, success)`` pairs (module docstring).

    Raises:
        ValueError: No episodes.
    """
    if not successes:
        raise ValueError("a criterion needs at least one scored episode")
    if not repeated:
        n_ok = sum(bool(ok) for _, ok in successes)
        levels = len({_key(lv) for lv, _ in successes})
        return CriterionScore(n_ok / len(successes), len(successes), levels)
    per_level: dict[Any, list[bool]] = defaultdict(list)
    for level, ok in successes:
        per_level[_key(level)].append(bool(ok))
    passed = sum(2 * sum(v) > len(v) for v in per_level.values())
    return CriterionScore(passed / len(per_level), len(successes), len(per_level))


def score_records(
    records: Iterable[Mapping[str, Any]],
    repeated: Iterable[str] = (),
    success_key: str = "success",
) -> dict[str, dict[str, CriterionScore | float]]:
    """``{controller: {criterion: CriterionScore, ..., "overall": mean score}}``.

    Args:
        records: One per scored episode (``controller``, ``criterion``, ``level``, and the
            success flag under ``success_key``).
        repeated: Criteria scored by the > 50 % rule per level.
        success_key: The record's success flag (e.g. a stricter tolerance's).
    """
    rep = set(repeated)
    grouped: dict[str, dict[str, list[tuple[Any, bool]]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        grouped[r["controller"]][r["criterion"]].append((r["level"], bool(r[success_key])))
    out: dict[str, dict[str, CriterionScore | float]] = {}
    for ctrl, crits in grouped.items():
        scores: dict[str, CriterionScore | float] = {
            c: criterion_score(v, c in rep) for c, v in crits.items()
        }
        vals = [s.score for s in scores.values() if isinstance(s, CriterionScore)]
        scores["overall"] = sum(vals) / len(vals)
        out[ctrl] = scores
    return out


def failing_levels(
    records: Iterable[Mapping[str, Any]],
    controller: str,
    criterion: str,
    repeated: bool = False,
    success_key: str = "success",
) -> list[tuple[Any, Any]]:
    """``(parameter, level)`` of every failed episode (repeated: every level that failed)."""
    rows: dict[tuple[Any, Any], list[bool]] = defaultdict(list)
    for r in records:
        if r["controller"] == controller and r["criterion"] == criterion:
            rows[(r.get("parameter"), _key(r["level"]))].append(bool(r[success_key]))
    if repeated:
        return [k for k, v in rows.items() if not 2 * sum(v) > len(v)]
    return [k for k, v in rows.items() if not all(v)]
