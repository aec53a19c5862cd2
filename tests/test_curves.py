"""Learning-curve aggregation and the sample-efficiency numbers of ``brachiation compare``.

Every expected number below is computed by hand in the comments (numpy's default linear
percentiles: with two values a <= b, the 25th percentile is a + 0.25 (b - a)).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from experiments import compare_report, compare_rows
from experiments.curves import FLAT_FACTOR, band, censored_median, steps_to, thirds, trend


def test_band_holds_each_curve_and_takes_median_and_iqr():
    a = [(0, 1.0), (10, 0.5), (20, 0.1)]
    b = [(0, 2.0), (15, 0.2)]
    c = [(10, 3.0)]  # starts later: no value at step 0
    r = band([a, b])
    assert r.steps.tolist() == [0, 10, 15, 20]
    # held values: a = 1, .5, .5, .1; b = 2, 2, .2, .2
    assert r.median == pytest.approx([1.5, 1.25, 0.35, 0.15])
    assert r.q25 == pytest.approx([1.25, 0.875, 0.275, 0.125])
    assert r.q75 == pytest.approx([1.75, 1.625, 0.425, 0.175])
    r3 = band([a, b, c])
    assert r3.n.tolist() == [2, 3, 3, 3] and r3.median[0] == pytest.approx(1.5)
    assert r3.median[1] == pytest.approx(2.0)  # median of .5, 2, 3
    with pytest.raises(ValueError, match="ascending"):
        band([[(10, 1.0), (5, 1.0)]])
    with pytest.raises(ValueError, match="at least one"):
        band([])


def test_steps_to_first_and_stable():
    c = [(0, 0.1), (5, 0.03), (10, 0.05), (15, 0.01), (20, 0.02), (25, 0.03)]
    assert steps_to(c, 0.04) == 5
    assert steps_to(c, 0.04, 3) == 25  # 15, 20, 25 in a row: known at 25
    assert steps_to(c, 0.02) == 15 and steps_to(c, 0.02, 3) is None
    assert steps_to([(0, math.inf), (1, math.nan)], 1.0) is None
    with pytest.raises(ValueError, match="consecutive"):
        steps_to(c, 0.04, 0)


def test_censored_median():
    assert censored_median([100, None, 300]) == 300  # sorted 100, 300, inf
    assert censored_median([100, None]) is None  # (100 + inf) / 2
    assert censored_median([100, 200]) == 150 and censored_median([]) is None


def _point(steps, dist, grasped=True):
    return {
        "env_steps": steps,
        "final_distance_m": dist,
        "success_rate": 1.0 if grasped else 0.0,
        "J": 10.0,
    }


def test_rl_threshold_counts_only_grasping_evaluations():
    curves = [
        [
            _point(0, 0.5, False),
            _point(100, 0.03),
            _point(200, 0.001),
            _point(300, 0.001),
            _point(400, 0.0015),
        ],
        [
            _point(0, 0.001, False),
            _point(100, 0.05, False),
            _point(200, 0.02),
        ],  # 1 mm without a grasp
    ]
    eps = compare_rows._rl_threshold(curves, 0.04)
    assert eps["first"] == [100.0, 200.0] and eps["stable"] == [300.0, None]
    assert eps["first_median"] == 150.0 and eps["stable_median"] is None
    goal = compare_rows._rl_threshold(curves, 0.002)
    assert goal["first"] == [200.0, None] and goal["stable"] == [400.0, None]


def test_learn_threshold_pretraining_counts_steps_but_not_success():
    eps = [
        {"kind": "pre-training", "env_steps": 1000, "final_distance_m": 0.001, "phase": 1},
        {"kind": "ilqg-ld", "env_steps": 250, "final_distance_m": 0.03, "phase": 1},
        {"kind": "ilqg-ld", "env_steps": 250, "final_distance_m": 0.001, "phase": 1},
        {"kind": "ilqg-ld", "env_steps": 250, "final_distance_m": 0.0015, "phase": 1},
    ]
    assert compare_rows._learn_threshold(eps, [1], 0.0015, 0.04) == (1250.0, 1250.0)
    assert compare_rows._learn_threshold(eps, [1], 0.0015, 0.002) == (1500.0, 1500.0)
    assert compare_rows._learn_threshold(eps, [1], 0.003, 0.002) == (1500.0, None)  # final misses


def test_sample_efficiency_ratios_and_bounds():
    def rl(method, first, stable, budget):
        return {
            "method": method, "task": "b1", "kind": "rl", "seeds": [0, 1],
            "true_plant_steps": [budget, budget],
            "thresholds": {n: {"first_median": first[n], "stable_median": stable[n]} for n in ("eps_T", "goal")},
        }  # fmt: skip

    learn = [
        {"method": "iLQG-LD", "task": "b1", "kind": "learn", "seeds": [s], "true_plant_steps": [2000],
         "thresholds": {"eps_T": {"first": [f], "stable": [f]}, "goal": {"first": [g], "stable": [g]}}}
        for s, f, g in ((0, 1000, 1500), (1, 1200, 1700), (2, 1100, None))
    ]  # fmt: skip
    rows = [*learn, rl("PPO", {"eps_T": 4e5, "goal": None}, {"eps_T": 6e5, "goal": None}, 10**7)]
    eff = compare_rows.sample_efficiency(rows)["b1"]
    assert eff["iLQG-LD"]["eps_T"]["first"] == 1100 and eff["iLQG-LD"]["goal"]["first"] == 1700
    ppo = eff["PPO"]
    assert ppo["eps_T"]["ratio_first"] == pytest.approx(4e5 / 1100)
    assert (
        ppo["goal"]["ratio_first"] == pytest.approx(1e7 / 1700)
        and ppo["goal"]["bound_first"] == "lower"
    )
    text = compare_report.efficiency_table(compare_rows.sample_efficiency(rows))
    assert "> 10,000,000 (> 5,880×)" in text and "400,000 (364×)" in text
    assert np.isfinite(ppo["eps_T"]["ratio_stable"])
    # a second recipe with fewer steps becomes the reference (both at their best)
    lean = {**learn[0], "method": "iLQG-LD (lean: no pre-training)",
            "thresholds": {"eps_T": {"first": [400], "stable": [400]}, "goal": {"first": [500], "stable": [500]}}}  # fmt: skip
    eff2 = compare_rows.sample_efficiency([*rows, lean])["b1"]
    assert eff2["PPO"]["eps_T"]["ratio_first"] == pytest.approx(4e5 / 400)
    assert eff2["PPO"]["eps_T"]["reference_first"] == "iLQG-LD (lean: no pre-training)"
    assert eff2["iLQG-LD"]["goal"]["ratio_first"] == pytest.approx(1700 / 500)


def test_one_method_at_two_budgets_gets_one_row_and_label_each():
    """PPO run at 3e5 and at 1e7 steps must not pool as seeds nor overwrite each other."""

    def rec(seed, budget, dist):
        curve = [{"env_steps": s, "success_rate": 1.0, "final_distance_m": dist, "J": 1.0}
                 for s in (0, budget)]  # fmt: skip
        return {
            "method": "PPO", "task": "brachiation1", "timesteps": budget, "agent": {"model": "true"},
            "config": {"seed": seed}, "true_plant_steps": budget, "first_success": None,
            "pretraining": None, "best_train_distance_m": None, "wall_time_s": 1.0, "curve": curve,
            "final": {"success_rate": 1.0, "final_distance_m": dist, "min_distance_m": dist, "J": 1.0},
        }  # fmt: skip

    rows = compare_rows.baseline_rows(
        [rec(0, 300_000, 0.03), rec(1, 300_000, 0.03), rec(0, 10**7, 0.001)]
    )
    assert [(r["method"], r["seeds"]) for r in rows] == [
        ("PPO @ 300,000 steps", [0, 1]),
        ("PPO @ 10,000,000 steps", [0]),
    ]
    eff = compare_rows.sample_efficiency(rows)["brachiation1"]
    assert eff["PPO @ 10,000,000 steps"]["goal"]["first"] == 0  # 1 mm at its first evaluation
    assert eff["PPO @ 300,000 steps"]["goal"]["first"] is None  # never within 2 mm
    single = compare_rows.baseline_rows([rec(0, 300_000, 0.03)])
    assert [r["method"] for r in single] == ["PPO"]  # one budget: the plain label


def test_a_diverged_seed_pools_with_its_budget_and_is_noted():
    """SAC seed 2 of the first brachiation diverged at 500,064 of its 1e6 steps, and a seed
    trained per episode ends at 1,000,248: both stay seeds of "SAC" (the budget they were
    given), not rows "SAC @ 500,064 steps", and the table says where the diverged one ended."""

    def rec(seed, steps, diverged=None):
        curve = [{"env_steps": s, "success_rate": 0.0, "final_distance_m": 0.05, "J": 9.0}
                 for s in (0, steps)]  # fmt: skip
        return {
            "method": "SAC", "task": "brachiation1", "timesteps": steps,
            "agent": {"model": "true"}, "config": {"seed": seed, "timesteps": 1_000_000},
            "hyperparams": {}, "true_plant_steps": steps, "first_success": None,
            "pretraining": None, "best_train_distance_m": None, "wall_time_s": 1.0,
            "curve": curve, "diverged": diverged,
            "final": {"success_rate": 0.0, "final_distance_m": 0.05, "min_distance_m": 0.05, "J": 9.0},
        }  # fmt: skip

    rows = compare_rows.baseline_rows(  # seed 1 trained per episode and ended a few steps late
        [rec(0, 1_000_000), rec(1, 1_000_248), rec(2, 500_064, {"at_step": 500_064})]
    )
    assert [(r["method"], r["seeds"], r["diverged_at"]) for r in rows] == [
        ("SAC", [0, 1, 2], [None, None, 500_064])
    ]
    text = compare_report.markdown_table(rows, {})
    assert "- SAC (brachiation1): seed 2 diverged at 500,064 steps" in text


def test_thirds_of_a_budget_and_their_trend():
    # budget 90: thirds (0, 30], (30, 60], (60, inf); step 0 (before training) is in none
    c = [(0, 9.0), (10, 4.0), (20, 2.0), (30, 3.0), (40, 1.0), (60, 0.5), (70, 0.45), (95, 0.4)]
    m = thirds(c, 90)
    # medians: (4, 2, 3) -> 3; (1, 0.5) -> 0.75; (0.45, 0.4, past the budget) -> 0.425
    assert m == pytest.approx((3.0, 0.75, 0.425))
    assert trend(m) == "falling"  # 0.425 / 0.75 = 0.567 < 1 / 1.25
    assert trend((5.0, 1.0, 1.0 / FLAT_FACTOR)) == "flat"  # the band's edge is flat
    assert trend((5.0, 1.0, 0.79)) == "falling" and trend((5.0, 1.0, 1.26)) == "rising"
    assert trend((5.0, 0.0, 0.0)) == "flat" and trend((5.0, 0.0, 1.0)) is None
    # a run that ended in its middle third (a diverged learner): no last third, no verdict
    short = thirds([(0, 1.0), (20, 0.8), (50, 0.6)], 90)
    assert short == (0.8, 0.6, None) and trend(short) is None
    assert thirds([(10, math.nan), (40, 1.0)], 90) == (None, 1.0, None)  # NaN skipped
    with pytest.raises(ValueError, match="budget"):
        thirds(c, 0)
    with pytest.raises(ValueError, match="three"):
        trend((1.0, 2.0))


def test_trend_is_flat_at_both_edges_of_the_factor():
    """Flat "within a factor FLAT_FACTOR either way": last / middle = 1.25 exactly (2.5 / 2) is
    flat like 1 / 1.25 (2 / 2.5); just beyond either edge it is not."""
    assert FLAT_FACTOR == 1.25
    assert trend((9.0, 2.0, 2.5)) == "flat" and trend((9.0, 2.5, 2.0)) == "flat"
    assert trend((9.0, 2.0, 2.5 + 1e-9)) == "rising"
    assert trend((9.0, 2.5, 2.0 - 1e-9)) == "falling"


def test_rl_threshold_needs_every_episode_of_an_evaluation_to_grasp():
    """An evaluation counts toward a threshold only if it grasped (``success_rate`` 1): one whose
    episodes grasped half the time (0.5) is a miss even at 1 mm, so the first step within 2 mm
    is the next evaluation's, 200, and no three evaluations in a row are within it."""
    half = {**_point(100, 0.001), "success_rate": 0.5}
    curve = [_point(0, 0.5, False), half, _point(200, 0.001), _point(300, 0.001)]
    goal = compare_rows._rl_threshold([curve], 0.002)
    assert goal["first"] == [200.0] and goal["stable"] == [None]
    assert compare_rows._first_eval_success(curve) == 200


def test_learn_stable_success_restarts_after_a_miss():
    """Stable: the end of the first episode after which every later episode stays within the
    threshold. Episodes of 250 steps at 1, 50, 1, 1.5 mm (ends at 250, 500, 750, 1000 steps):
    within 2 mm first at 250, but the miss at 500 restarts the stable count, which is 750."""
    eps = [
        {"kind": "ilqg-ld", "env_steps": 250, "final_distance_m": d, "phase": 1}
        for d in (0.001, 0.05, 0.001, 0.0015)
    ]
    assert compare_rows._learn_threshold(eps, [1], 0.0015, 0.002) == (250.0, 750.0)
    # the two-phase case: phase 2's miss at 500 restarts it too, although phase 1 stays within
    two = [
        {"kind": "ilqg-ld", "env_steps": 250, "final_distance_m": {"1": 0.001, "2": d2}}
        for d2 in (0.001, 0.05, 0.001, 0.001)
    ]
    assert compare_rows._learn_threshold(two, [1, 2], 0.001, 0.002) == (250.0, 750.0)


def _learn_rows(method, seeds):
    """iLQG-LD rows, one per seed: (true-plant steps, {threshold: (first, stable)})."""
    return [
        {"method": method, "task": "b1", "kind": "learn", "seeds": [i], "true_plant_steps": [steps],
         "thresholds": {n: {"first": [f], "stable": [s]} for n, (f, s) in t.items()}}
        for i, (steps, t) in enumerate(seeds)
    ]  # fmt: skip


def test_sample_efficiency_references_per_kind_and_a_recipes_budget():
    """The reference is the recipe with the fewest steps per threshold *and* kind: recipe A
    reaches ε_T first at 1,000 but stably only at 5,000; recipe B first at 2,000, stably at
    3,000. PPO (first 4e5, stable 6e5): 4e5 / 1,000 = 400 against A, 6e5 / 3,000 = 200 against
    B. A recipe that did not reach 2 mm in most seeds gets the lower bound from the largest
    budget of its seeds: B's seeds ran 1,500, 2,500 and 2,000 steps, so 2,500 / 500 (A) = 5."""
    a = _learn_rows("A", [(6000, {"eps_T": (1000, 5000), "goal": (500, 5500)})] * 3)
    b = _learn_rows(
        "B",
        [
            (1500, {"eps_T": (2000, 3000), "goal": (None, None)}),
            (2500, {"eps_T": (2000, 3000), "goal": (None, None)}),
            (2000, {"eps_T": (2000, 3000), "goal": (1800, 1800)}),
        ],
    )
    ppo = {
        "method": "PPO", "task": "b1", "kind": "rl", "seeds": [0], "true_plant_steps": [10**6],
        "thresholds": {"eps_T": {"first_median": 4e5, "stable_median": 6e5},
                       "goal": {"first_median": None, "stable_median": None}},
    }  # fmt: skip
    eff = compare_rows.sample_efficiency([*a, *b, ppo])["b1"]
    e = eff["PPO"]["eps_T"]
    assert e["reference_first"] == "A" and e["ratio_first"] == pytest.approx(400.0, rel=1e-12)
    assert e["reference_stable"] == "B" and e["ratio_stable"] == pytest.approx(200.0, rel=1e-12)
    assert eff["B"]["budget"] == 2500
    g = eff["B"]["goal"]
    assert g["first"] is None and g["bound_first"] == "lower"
    assert g["reference_first"] == "A" and g["ratio_first"] == pytest.approx(5.0, rel=1e-12)
    assert eff["A"]["eps_T"]["ratio_stable"] == pytest.approx(5000 / 3000, rel=1e-12)


def _baseline_record(seed: int, curve: list[dict], diverged: int | None = None) -> dict:
    last = curve[-1]
    return {
        "kind": "baseline", "method": "SAC", "task": "brachiation1", "agent": {"model": "true"},
        "config": {"seed": seed, "timesteps": 90}, "timesteps": int(last["env_steps"]),
        "true_plant_steps": int(last["env_steps"]), "pretraining": None,
        "first_success": None, "best_train_distance_m": None, "wall_time_s": 1.0,
        "final": {"success_rate": 0.0, "final_distance_m": last["final_distance_m"],
                  "min_distance_m": last["final_distance_m"], "J": 10.0},
        "curve": curve, "diverged": None if diverged is None else {"at_step": diverged},
    }  # fmt: skip


def test_compare_budget_check_per_seed():
    """``compare``'s budget table: per-third medians in mm and the verdict, per seed."""
    falling = [_point(s, d, False) for s, d in ((0, 0.9), (30, 0.3), (60, 0.1), (90, 0.05))]
    flat = [_point(s, d, False) for s, d in ((0, 0.9), (30, 0.3), (60, 0.1), (90, 0.11))]
    short = [_point(s, d, False) for s, d in ((0, 0.9), (30, 0.3), (45, 0.2))]
    recs = [_baseline_record(0, falling), _baseline_record(1, flat), _baseline_record(2, short, 47)]
    (row,) = compare_rows.baseline_rows(recs)
    assert row["budget"] == 90 and row["last_third"] == ["falling", "flat", None]
    assert row["thirds_m"][0] == pytest.approx((0.3, 0.1, 0.05))  # one evaluation per third
    table = compare_report.budget_table([row]).splitlines()
    assert "| brachiation1 | SAC | 0 | 90 | 300.0 | 100.0 | 50.0 | falling |" in table
    assert "| brachiation1 | SAC | 1 | 90 | 300.0 | 100.0 | 110.0 | flat |" in table
    assert "| brachiation1 | SAC | 2 | 90 | 300.0 | 200.0 | — | — (diverged at 47) |" in table
    assert compare_report.budget_table([]) == ""


def test_learn_first_success_counts_a_miss_of_exactly_eps_t():
    """A grasp succeeds *within* ε_T, i.e. at a miss ``<= 0.04`` m, as the env's own test
    (``dist <= grasp_tolerance``, brachiation_env/env.py): an iLQG-LD episode ending exactly
    40 mm from the bar is the first success. Two 300-step episodes at 50 and 40 mm, by hand:
    first success after episode 2, at 600 true-plant steps."""
    eps = [
        {"kind": "ilqg-ld", "phase": 1, "env_steps": 300, "final_distance_m": {"1": d}}
        for d in (0.05, compare_rows.EPS_T)
    ]
    rec = {"config": {"task": "brachiation-1", "seed": 0}, "phases": [{"phase": 1}],
           "episodes": eps, "final_distance_m": compare_rows.EPS_T}  # fmt: skip
    row = compare_rows.learn_row(rec)
    assert row["steps_to_first_success"] == 600.0 and row["first_success_episodes"] == [2]
    assert row["success"] == [True]
    assert row["thresholds"]["eps_T"]["first"] == [600.0]


def test_learn_threshold_includes_its_edge():
    """Within the 2-mm goal means a miss ``<= 0.002`` m, for the episodes and for the final
    rollout: episodes of 100 steps at 3 mm then exactly 2 mm, final rollout exactly 2 mm, so by
    hand first and stable success are both at the end of episode 2, 200 steps."""
    eps = [
        {"kind": "ilqg-ld", "env_steps": 100, "final_distance_m": d, "phase": 1}
        for d in (0.003, compare_rows.GOAL_M)
    ]
    assert compare_rows._learn_threshold(eps, [1], compare_rows.GOAL_M, compare_rows.GOAL_M) == (
        200.0,
        200.0,
    )


def _efficiency_text(il_steps, rl_rows):
    """The efficiency table of one iLQG-LD seed (steps to first / stable success per threshold,
    ``{name: (first, stable)}``) beside RL rows ``(method, budget, {name: (first, stable)})``."""
    learn = {"method": "iLQG-LD", "task": "b1", "kind": "learn", "seeds": [0],
             "true_plant_steps": [2000],
             "thresholds": {n: {"first": [f], "stable": [st]} for n, (f, st) in il_steps.items()}}  # fmt: skip
    rows = [learn] + [
        {"method": m, "task": "b1", "kind": "rl", "seeds": [0], "true_plant_steps": [budget],
         "thresholds": {n: {"first_median": f, "stable_median": st} for n, (f, st) in t.items()}}
        for m, budget, t in rl_rows
    ]  # fmt: skip
    return compare_report.efficiency_table(compare_rows.sample_efficiency(rows))


def test_efficiency_table_writes_a_ratio_of_exactly_1000_with_separators():
    """Ratios from 1,000 on are written as integers with separators (the comment in
    ``_fmt_eff``): PPO's first success within ε_T at 1,000,000 steps over iLQG-LD's 1,000 is,
    by hand, exactly 1,000×, written "1,000×" (three significant digits would give "1e+03")."""
    both = {"eps_T": (1000, 1000), "goal": (1000, 1000)}
    text = _efficiency_text(both, [("PPO", 10**7, {"eps_T": (1e6, 2e6), "goal": (1e6, 2e6)})])
    assert "| b1 | PPO | 1 | 10,000,000 | 1,000,000 (1,000×) | 2,000,000 (2,000×) |" in text


def test_markdown_table_line_by_hand():
    """One RL row of three seeds and a method that was not run, as the table writes them:
    final distance 12.3 ± 1.0 mm from (0.0123, 0.001) m; first training success at 1,000, never
    and 3,000 steps, censored median 3,000 (sorted 1,000, 3,000, +∞), episodes 2, never, 6 ->
    6; one successful evaluation of three (500, never, never) -> median +∞ -> "> budget"."""
    ppo = {
        "method": "PPO", "task": "b1", "kind": "rl", "seeds": [0, 1, 2],
        "success": [True, False, True], "true_plant_steps": [50_000] * 3, "nominal_steps": [0] * 3,
        "final_distance_m": (0.0123, 0.001), "J": (5.0, 0.0), "wall_time_s": (10.0, 0.0),
        "first_success_steps": [1000, None, 3000], "first_success_episodes": [2, None, 6],
        "first_eval_success_steps": [500, None, None], "diverged_at": [None] * 3,
    }  # fmt: skip
    missing = compare_rows.missing_row("SAC", "b1", "not run")
    lines = compare_report.markdown_table([missing, ppo], {}).splitlines()
    assert lines[2:] == [
        "| PPO | b1 | 50,000 | 2/3 seeds | 12.3 ± 1.0 | 5.0 "
        "| 3,000 (median of 3 seeds: 1,000, —, 3,000) | 6 | > 50,000 (500, —, —) | 10 |",
        "| SAC | b1 |" + " missing |" * 8,
    ]


def test_efficiency_takes_the_fewest_rl_steps_and_the_largest_budget():
    """``efficiency``: the best RL row is the one with the *fewest* median steps to its first
    success (A: 100, 200 -> 150; B: 400, 600 -> 500), so 150 / iLQG-LD's 50 = 3. With no RL row
    succeeding (budgets 20,000 and 1,000,000), the lower bound uses the *largest* budget:
    1,000,000 / 50 = 20,000."""

    def rl(method, firsts, budget):
        return {"method": method, "task": "b1", "kind": "rl", "first_success_steps": firsts,
                "steps_to_first_success": compare_rows.censored_median(firsts),
                "true_plant_steps": [budget] * len(firsts)}  # fmt: skip

    learn = {"method": "iLQG-LD", "task": "b1", "kind": "learn", "steps_to_first_success": 50.0}
    rows = [rl("B", [400, 600], 10_000), rl("A", [100, 200], 10_000), learn]
    e = compare_rows.efficiency(rows)["b1"]
    assert e["rl_best"] == {"method": "A", "steps": 150.0, "seeds": "2/2"} and e["ratio"] == 3.0
    never = [rl("C", [None, None], 20_000), rl("D", [None], 1_000_000), learn]
    e = compare_rows.efficiency(never)["b1"]
    assert e["ratio"] == 20_000.0 and e["bound"] == "lower"
    assert e["rl_best"]["no_success_within"] == 1_000_000


def test_efficiency_table_rounds_a_ratio_just_below_1000_to_1000():
    """A ratio that rounds to 1,000 at three significant digits is written like 1,000 itself:
    999,900 / 1,000 = 999.9 by hand, "1,000×" (it was "1e+03×": the choice of format was made
    on the unrounded 999.9 < 1,000, the rounding then gave 1e+03)."""
    both = {"eps_T": (1000, 1000), "goal": (1000, 1000)}
    near = {"eps_T": (999_900, 999_400), "goal": (999_900, 999_400)}
    text = _efficiency_text(both, [("PPO", 10**7, near)])
    assert "| 999,900 (1,000×) | 999,400 (999×) |" in text


def test_a_lower_bound_ratio_is_rounded_down_so_it_stays_true():
    """A method that never reached a threshold gets budget ÷ iLQG-LD's steps as a lower bound,
    written "> …" at three significant digits rounded *down*: 303,104 / 440 = 688.87 by hand is
    "> 688×" (rounding to nearest gave "> 689×", a bound the data do not support), while a
    measured ratio keeps ordinary rounding (303,104 / 440 as a median: "689×"). 10,002,432 /
    1,200 = 8,335.4 is "> 8,330×"; an exact 3-digit bound (10,000 / 10 = 1,000) stays as it is."""
    never = {"eps_T": (None, None), "goal": (None, None)}
    text = _efficiency_text(
        {"eps_T": (440, 1200), "goal": (10, 10)},
        [("PPO", 303_104, never), ("SAC", 10_002_432, never),
         ("TD3", 10_000, {"eps_T": (303_104, None), "goal": (None, None)})],
    )  # fmt: skip
    assert "| > 303,104 (> 688×) | > 303,104 (> 252×) |" in text  # 303,104 / 1,200 = 252.59
    assert "| > 10,002,432 (> 22,700×) | > 10,002,432 (> 8,330×) |" in text
    assert "| 303,104 (689×) | > 10,000 (> 8.33×) | > 10,000 (> 1,000×) |" in text
